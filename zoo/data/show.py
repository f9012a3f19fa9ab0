r"""``zoo data show``: a grid of a dataset's conditions with their residuals marked, as a PNG."""

__all__ = ["show_dataset"]

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from zoo.core.files import partial_path
from zoo.data.dataset import Dataset
from zoo.errors import InputError

if TYPE_CHECKING:
    from matplotlib.axes import Axes

MAX_ROWS = 100


def show_dataset(
    folder: Path, out: Path | None = None, rows: int = 16, split: str = "test"
) -> Path:
    r"""Draws the first rows of a split, one panel each, and writes them as a PNG.

    An image condition is drawn as an image: for a TRN surface (``trn-surface``) with the
    matched peak (``+``) and the true landmark location (``×``), which lie a residual apart,
    and the match class and terrain in the title; for an image of a density (``sged-image``)
    with the residual at its place on the bounds. With a vector condition the panel is the
    residual's place in its bounds (the first two dimensions; at :math:`K = 1` a line) and the
    condition's values head it.

    Arguments:
        folder: The dataset's folder.
        out: The PNG to write, or a folder for it; by default ``<name>-<version>-<split>.png``
            in the working directory.
        rows: The number of rows drawn, 1 to 100.
        split: ``train``, ``val`` or ``test``.

    Returns:
        The path written.

    Raises:
        InputError: No finished dataset in ``folder``, an unknown split or a bad row count.
    """
    if not 1 <= rows <= MAX_ROWS:
        raise InputError(f"--rows must lie in [1, {MAX_ROWS}], got {rows}")
    data = Dataset(folder, verify=False)
    names = data.label_names
    arrays = _first_rows(data, split, rows, labels=bool(names))
    n = len(arrays["residual"])
    manifest = data.manifest
    default = f"{manifest['name']}-{manifest['version']}-{split}.png"
    path = Path(default) if out is None else out / default if out.is_dir() else out
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise RuntimeError(
            "zoo data show needs matplotlib: pip install 'aleatoric-zoo[train]'"
        ) from None

    columns = min(n, math.ceil(math.sqrt(n)))
    lines = -(-n // columns)
    fig = Figure(figsize=(2.6 * columns, 2.8 * lines), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(lines, columns, squeeze=False).ravel()
    for index, ax in enumerate(axes):
        if index >= n:
            ax.set_axis_off()
            continue
        condition, residual = arrays["condition"][index], arrays["residual"][index]
        if condition.ndim == 2 and manifest.get("geometry"):
            _surface(ax, condition, residual)
            ax.set_title(
                "\n".join(
                    [" · ".join(names[k][arrays[k][index]] for k in names), _format(residual)]
                ),
                fontsize=8,
            )
        elif condition.ndim == 2:
            _density_image(ax, condition, residual, data.bounds)
            ax.set_title(_format(residual), fontsize=8)
        else:
            _residual_plane(ax, residual, data.bounds)
            heading = _condition(condition, manifest.get("condition_names"))
            ax.set_title(f"{heading}\n{_format(residual)}", fontsize=8)
    handles = [h for h in axes[0].get_lines() if not h.get_label().startswith("_")]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8)
    fig.suptitle(f"{data.identifier} {split}: first {n} rows", fontsize=10)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = partial_path(path)
        fig.savefig(partial, format="png", dpi=100)
        os.replace(partial, path)
    except OSError as error:
        raise InputError(f"cannot write {path}: {error.strerror or error}") from None
    return path


def _first_rows(data: Dataset, split: str, rows: int, labels: bool) -> dict[str, np.ndarray]:
    r"""The first ``rows`` rows of a split, read shard by shard until there are enough."""
    parts: list[dict[str, np.ndarray]] = []
    count = 0
    for batch in data.split(split).batches(labels=labels):
        parts.append({key: value[: rows - count] for key, value in batch.items()})
        count += len(parts[-1]["residual"])
        if count >= rows:
            break
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _surface(ax: "Axes", condition: np.ndarray, residual: np.ndarray) -> None:
    r"""A TRN surface re-centred on its peak, with the peak and the true location."""
    from zoo.trn import refine

    c = condition.shape[0] // 2
    peak = c + refine(condition[None])[0]
    truth = peak + residual
    ax.imshow(condition, cmap="magma", vmin=-1, vmax=1, interpolation="nearest")
    ax.plot(peak[1], peak[0], "+", color="cyan", markersize=9, mew=1.5, label="peak")
    ax.plot(truth[1], truth[0], "x", color="lime", markersize=7, mew=1.5, label="true location")
    ax.set_xticks([])
    ax.set_yticks([])


def _density_image(
    ax: "Axes", condition: np.ndarray, residual: np.ndarray, bounds: tuple[np.ndarray, ...]
) -> None:
    r"""An image over the residual bounds (row: first dimension), with the residual on it."""
    lower, upper = bounds
    extent = (lower[1], upper[1], upper[0], lower[0])
    ax.imshow(condition, cmap="magma", extent=extent, interpolation="nearest")
    ax.plot(residual[1], residual[0], "x", color="lime", markersize=7, mew=1.5, label="residual")
    ax.tick_params(labelsize=6)


def _residual_plane(ax: "Axes", residual: np.ndarray, bounds: tuple[np.ndarray, ...]) -> None:
    r"""The residual in its bounds box: dimensions 1 and 2, or a number line at K = 1."""
    lower, upper = bounds
    if len(residual) == 1:
        ax.plot([lower[0], upper[0]], [0, 0], color="grey", linewidth=1)
        ax.plot(residual[0], 0, "x", color="green", ms=8, mew=2, label="residual")
        ax.set_xlim(lower[0], upper[0])
        ax.set_yticks([])
    else:
        ax.plot(residual[1], residual[0], "x", color="green", ms=8, mew=2, label="residual")
        ax.set_xlim(lower[1], upper[1])
        ax.set_ylim(upper[0], lower[0])
        ax.set_aspect("equal")
        ax.grid(linewidth=0.3)
    ax.tick_params(labelsize=6)


def _condition(condition: np.ndarray, names: list[str] | None) -> str:
    r"""A vector condition as text, its first four values named where the dataset names them."""
    flat = condition.ravel()
    names = names if names and len(names) == len(flat) else [f"x{i}" for i in range(len(flat))]
    text = ", ".join(f"{name}={value:.2f}" for name, value in zip(names, flat[:4], strict=False))
    return text + (f", … ({len(flat)})" if len(flat) > 4 else "")


def _format(residual: np.ndarray) -> str:
    return "ε = (" + ", ".join(f"{value:.2f}" for value in residual) + ")"
