r"""Figures of a flight, as a navigation engineer looks at one: tracks, errors, their CDFs."""

__all__ = ["plot_flight"]

import os
from pathlib import Path
from typing import Any

import numpy as np

from zoo.core.files import partial_path

# The figure's background needs no more than about this many map pixels a side.
_MAP_PIXELS = 1024


def _save(figure: Any, path: Path) -> None:
    r"""Saves a figure as a PNG through a temporary file and an atomic rename."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(figure)
    partial = partial_path(path)
    figure.savefig(partial, format="png", dpi=110)
    os.replace(partial, path)


def _tracks(flight: Any, results: dict[str, Any], path: Path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 8), layout="constrained")
    axes = figure.add_subplot()
    height, width = flight.map.reference.shape
    stride = max(1, max(height, width) // _MAP_PIXELS)
    image = flight.map.reference[::stride, ::stride]
    axes.imshow(image, cmap="gray", extent=(0, width, height, 0), vmin=0, vmax=1)
    truth = np.asarray(results["truth"])
    dead = np.asarray(results["dead_reckoning_track"])
    # Positions are (row, column): x is the column, y the row.
    axes.plot(truth[:, 1], truth[:, 0], color="white", lw=2.5, label="truth")
    axes.plot(dead[:, 1], dead[:, 0], color="tab:red", lw=1.2, ls="--", label="dead reckoning")
    for name, model in results["models"].items():
        track = np.asarray(model["series"]["filter_estimate"])
        axes.plot(track[:, 1], track[:, 0], lw=1.2, label=f"{name} filter")
    axes.plot(truth[0, 1], truth[0, 0], "o", color="white", ms=6)
    axes.set_title(f"{results['flight']}: {results['frames']} frames")
    axes.set_xlabel("map column (px)")
    axes.set_ylabel("map row (px)")
    axes.legend(loc="best", fontsize=8, framealpha=0.8)
    _save(figure, path)


def _errors(results: dict[str, Any], path: Path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 6), layout="constrained")
    fix_axes, filter_axes = figure.subplots(2, 1, sharex=True)
    frames = np.arange(results["frames"])
    filter_axes.plot(
        frames, results["dead_reckoning"]["series"], "k--", lw=1, label="dead reckoning"
    )
    for name, model in results["models"].items():
        (line,) = filter_axes.plot(frames, model["series"]["filter_error"], lw=1, label=name)
        fix_axes.plot(frames, model["series"]["fix_error"], lw=0.8, color=line.get_color())
    for axes, what in ((fix_axes, "per-frame fix"), (filter_axes, "particle filter")):
        axes.set_yscale("log")
        axes.axhline(results["lost_radius_px"], color="grey", lw=0.8, ls=":")
        axes.set_ylabel(f"{what} error (px)")
    filter_axes.set_xlabel("frame")
    filter_axes.legend(loc="upper left", fontsize=8, ncol=2)
    fix_axes.set_title("radial position error; dotted: the search radius (lost track beyond)")
    _save(figure, path)


def _cdf(results: dict[str, Any], path: Path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 4.5), layout="constrained")
    panels = figure.subplots(1, 2, sharey=True)
    for axes, key, title in zip(
        panels, ("fix_error", "filter_error"), ("fix", "filter"), strict=True
    ):
        for name, model in results["models"].items():
            errors = np.sort(model["series"][key])
            axes.step(
                errors, np.arange(1, len(errors) + 1) / len(errors), where="post", label=name
            )
        axes.set_xscale("log")
        axes.axhline(0.5, color="grey", lw=0.6, ls=":")
        axes.set_xlabel(f"{title} error (px)")
        axes.set_title(f"CDF of per-frame {title} errors")
    panels[0].set_ylabel("fraction of frames")
    panels[1].legend(loc="lower right", fontsize=8)
    _save(figure, path)


def plot_flight(flight: Any, results: dict[str, Any], folder: Path) -> list[Path]:
    r"""Draws ``tracks.png`` (the map with the true, dead-reckoned and filtered tracks),
    ``errors.png`` (fix and filter errors against time) and ``cdf.png`` (their CDFs).

    Arguments:
        flight: The :class:`~zoo.estimators.Flight` flown.
        results: What :func:`~zoo.estimators.fly` returns.
        folder: Where to write the PNGs.

    Returns:
        The files written.
    """
    paths = [folder / name for name in ("tracks.png", "errors.png", "cdf.png")]
    _tracks(flight, results, paths[0])
    _errors(results, paths[1])
    _cdf(results, paths[2])
    return paths
