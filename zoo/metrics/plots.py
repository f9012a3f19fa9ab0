r"""Figures of an evaluation: reliability diagrams and predicted against true densities."""

__all__ = [
    "plot_calibration",
    "plot_calibration_curves",
    "plot_densities",
]

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from zoo.metrics import (
    Grid,
    GridLogProbFn,
    LogProbFn,
    grid_log_prob,
    grid_true_log_prob,
    hellinger,
)
from zoo.metrics.grid import MAX_ROWS

# Bins per dimension of a density figure: fine enough for smooth curves and images, cheap for a
# few rows.
_FIGURE_BINS = {1: 512, 2: 128}


def plot_calibration(calibration: Mapping[str, Any], path: Path) -> None:
    r"""Draws a reliability diagram (paper, Fig. 6) and saves it as a PNG.

    The upper panel shows each bucket's observed frequency against its mean predicted
    probability on log-log axes, with binomial standard errors, around the diagonal of perfect
    calibration. A bucket without hits cannot sit on a log axis: it is drawn as a downward
    triangle at :math:`3 / n_b`, the 95% upper bound of its frequency. A bucket whose mean
    prediction falls left of the axis (the one holding probability zero) is drawn at the left
    edge as a leftward triangle. The lower panel shows the number of pairs and of hits per
    bucket.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        calibration: The result of :func:`zoo.metrics.calibration` (or the :py:`calibration`
            entry of :func:`zoo.metrics.evaluate`).
        path: The PNG file to write.
    """

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lower = np.asarray(calibration["lower"], dtype=np.float64)
    upper = np.asarray(calibration["upper"], dtype=np.float64)
    predicted = np.asarray(calibration["predicted"], dtype=np.float64)
    observed = np.asarray(calibration["observed"], dtype=np.float64)
    count = np.asarray(calibration["count"], dtype=np.float64)
    hits = np.asarray(calibration["hits"], dtype=np.float64)
    if len(count) == 0:
        raise ValueError("calibration has no buckets to draw")

    positive = lower[lower > 0]
    left = (positive.min() if len(positive) else max(predicted.min(), 1e-9)) / 10
    x = np.maximum(predicted, left)
    clipped = predicted < left
    seen = hits > 0

    fig = Figure(figsize=(6, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))

    top.plot(
        [left / 2, 1.5], [left / 2, 1.5], color="0.5", linestyle="--", label="perfect calibration"
    )
    se = np.sqrt(observed * (1 - observed) / count)
    # A log axis cannot show an error bar reaching zero; stop it just above.
    below = np.minimum(se, 0.99 * observed)
    shown = (
        (seen & ~clipped, "o", "observed ± 1 s.e."),
        (seen & clipped, "<", "mean prediction left of the axis"),
    )
    for mask, marker, label in shown:
        if mask.any():
            top.errorbar(
                x[mask],
                observed[mask],
                yerr=(below[mask], se[mask]),
                fmt=marker,
                color="tab:cyan",
                markeredgecolor="tab:blue",
                ecolor="tab:blue",
                capsize=2,
                label=label,
            )
    if (~seen).any():
        top.plot(x[~seen], 3 / count[~seen], "v", color="tab:red", label="no hits (95% bound)")
    top.set(xscale="log", yscale="log", ylabel="observed frequency", xlim=(left / 2, 1.5))
    top.set_ylim(bottom=min(left, (3 / count).min()) / 2, top=1.5)
    top.legend(loc="upper left")
    top.grid(True, which="major", alpha=0.3)

    start = np.maximum(lower, left)
    bottom.bar(start, count, width=upper - start, align="edge", alpha=0.4, label="all pairs")
    bottom.bar(start, hits, width=upper - start, align="edge", alpha=0.6, label="hits")
    bottom.set(xscale="log", yscale="log", xlabel="predicted bin probability", ylabel="pairs")
    bottom.legend(loc="upper right")

    bins = "×".join(map(str, calibration.get("bins", [])))
    title = f"Probability calibration: ECE {calibration['ece']:.3f}"
    if calibration.get("ece_floor") is not None:
        title += f" (floor {calibration['ece_floor']:.3f})"
    if "rows" in calibration:
        title += f"\n{calibration['rows']} rows, {bins} bins"
    top.set_title(title)

    fig.savefig(path, format="png", dpi=100)


def plot_calibration_curves(
    curves: Mapping[str, Mapping[str, Any]], path: Path, title: str = ""
) -> None:
    r"""Draws the reliability curves of several models on one log-log diagram (paper, Fig. 7)
    and saves it as a PNG: each model's observed frequency against its mean predicted
    probability per bucket with a hit, with binomial standard errors, around the diagonal.

    Arguments:
        curves: Per model name, its :func:`zoo.metrics.calibration` result.
        path: The PNG file to write.
        title: The figure's title.
    """

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots()
    lowest = 1.0
    for name, curve in curves.items():
        predicted = np.asarray(curve["predicted"], dtype=np.float64)
        observed = np.asarray(curve["observed"], dtype=np.float64)
        count = np.asarray(curve["count"], dtype=np.float64)
        shown = (observed > 0) & (predicted > 0)
        if not shown.any():
            continue
        se = np.sqrt(observed * (1 - observed) / count)[shown]
        axes.errorbar(
            predicted[shown],
            observed[shown],
            yerr=(np.minimum(se, 0.99 * observed[shown]), se),
            fmt="o-",
            markersize=4,
            capsize=2,
            label=f"{name} (ECE {curve['ece']:.3f}, floor {curve['ece_floor']:.3f})",
        )
        lowest = min(lowest, predicted[shown].min(), observed[shown].min())
    axes.plot(
        [lowest / 2, 1.5], [lowest / 2, 1.5], color="0.5", linestyle="--", label="calibrated"
    )
    axes.set(
        xscale="log",
        yscale="log",
        xlabel="predicted bin probability",
        ylabel="observed frequency",
        xlim=(lowest / 2, 1.5),
        ylim=(lowest / 2, 1.5),
        title=title,
    )
    axes.grid(True, which="major", alpha=0.3)
    axes.legend(loc="upper left", fontsize=8)
    fig.savefig(path, format="png", dpi=100)


def plot_densities(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    path: Path,
    truth: Mapping[str, np.ndarray] | None = None,
    rows: int = 4,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> None:
    r"""Draws the predicted density of the first test conditions, beside the true one when known,
    and saves it as a PNG.

    At :math:`K = 1`, one panel per condition holds both curves; at :math:`K = 2`, one row of
    images per condition, predicted and true side by side on a shared colour scale. With the
    truth, each title gives the Hellinger distance on the figure's grid. Figures cover
    :math:`K \leq 2`: beyond, even a two-dimensional marginal needs an integral over the other
    dimensions at every pixel.

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        path: The PNG file to write.
        truth: The true MM-SGED of every row, as :meth:`zoo.sim.MMSGED.from_truth` takes it.
        rows: The number of conditions, the first ones.
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, called instead of :py:`log_prob_fn`.

    Raises:
        ValueError: :math:`K > 2`.
    """

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    K = len(np.asarray(bounds[0]).reshape(-1))
    if K not in _FIGURE_BINS:
        raise ValueError(f"density figures cover K = 1 and K = 2, not K = {K}")
    n = min(rows, len(condition))
    if n < 1:
        raise ValueError("there are no conditions to draw")

    grid = Grid.over(bounds, _FIGURE_BINS[K])
    density = np.exp(grid_log_prob(log_prob_fn, condition[:n], grid, max_rows, grid_fn))
    true = None
    if truth is not None:
        true = np.exp(grid_true_log_prob({k: np.asarray(v)[:n] for k, v in truth.items()}, grid))

    def label(i: int) -> str:
        x = np.asarray(condition[i]).reshape(-1)
        return f"row {i}, x = {x[0]:.3g}" if len(x) == 1 else f"row {i}"

    def distance(i: int) -> str:
        if true is None:
            return ""
        if density[i].sum() == 0:
            return " (H = 1: no mass on the grid)"
        p, q = density[i] / density[i].sum(), true[i] / true[i].sum()
        return f" (H = {float(hellinger(p, q)):.3f})"

    if K == 1:
        (eps,) = grid.axes()
        columns = min(n, 2)
        fig = Figure(figsize=(5 * columns, 3 * -(-n // columns)), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(-(-n // columns), columns, squeeze=False).ravel()
        for i, ax in enumerate(axes[:n]):
            ax.plot(eps, density[i], color="tab:blue", label="predicted")
            if true is not None:
                ax.plot(eps, true[i], color="black", linestyle="--", label="true")
            ax.set(xlabel="residual ε", ylabel="density", title=label(i) + distance(i))
            ax.set_xlim(grid.lower[0], grid.upper[0])
            ax.legend(loc="upper right")
        for ax in axes[n:]:
            ax.set_axis_off()
    else:
        columns = 1 if true is None else 2
        fig = Figure(figsize=(4.2 * columns + 0.8, 3.6 * n), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(n, columns, squeeze=False)
        extent = (grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1])
        for i in range(n):
            images = [("predicted" + distance(i), density[i])]
            if true is not None:
                images.append(("true", true[i]))
            top = max(image.max() for _, image in images)
            for ax, (name, image) in zip(axes[i], images, strict=True):
                # Bins are numbered with ε₁ first; imshow wants rows along ε₂, drawn upwards.
                shown = ax.imshow(
                    image.reshape(grid.bins).T,
                    origin="lower",
                    extent=extent,
                    vmin=0,
                    vmax=top,
                    cmap="viridis",
                    interpolation="nearest",
                )
                ax.set(xlabel="residual ε₁", ylabel="residual ε₂", title=f"{label(i)}: {name}")
            fig.colorbar(shown, ax=axes[i].tolist(), label="density", shrink=0.9)

    fig.savefig(path, format="png", dpi=100)
