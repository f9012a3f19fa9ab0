r"""One pass of a model over the grid of the first rows, feeding every grid metric."""

__all__ = []

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from zoo.metrics.grid import (
    _TRUTH,
    Grid,
    GridLogProbFn,
    LogProbFn,
    _blocks,
    grid_log_prob,
    grid_true_log_prob,
)
from zoo.metrics.hellinger import hellinger
from zoo.metrics.nll import _mean_se

# Calibration buckets: [0, 1e-6), then two per decade up to 1. Most bin probabilities are tiny,
# so linear buckets would put almost every pair in the first one.
_EDGES = np.concatenate([[0.0], np.logspace(-6, 0, 13)])

# Repetitions of the simulated perfectly calibrated model behind the noise floors.
_REPEATS = 20


def _on_grid(
    log_prob_fn: LogProbFn, grid_fn: GridLogProbFn | None, grid: Grid, max_rows: int
) -> Callable[[np.ndarray], np.ndarray]:
    r"""Returns the model's log-density on the grid as a function of a block of conditions."""

    return lambda condition: grid_log_prob(log_prob_fn, condition, grid, max_rows, grid_fn)


def _grid_pass(
    on_grid: Callable[[np.ndarray], np.ndarray],
    condition: np.ndarray,
    *,
    grid: Grid,
    max_rows: int,
    residual: np.ndarray | None = None,
    coarse: Grid | None = None,
    truth: Mapping[str, np.ndarray] | None = None,
    hellinger_rows: int = 0,
    calibration_rows: int = 0,
    edges: Sequence[float] | None = None,
) -> dict[str, Any]:
    r"""Evaluates the model once on the grid of the first rows and feeds every grid metric.

    Conditions are taken in blocks small enough that a block's grid fits :py:`max_rows`, so
    memory stays bounded whatever the number of rows.
    """

    if truth is not None and hellinger_rows:
        if "weight" not in truth:
            raise ValueError("truth lacks 'weight'")
        if len(truth["weight"]) != len(condition):
            raise ValueError(
                f"truth has {len(truth['weight'])} rows, condition has {len(condition)}"
            )

    n = max(hellinger_rows, calibration_rows)
    block = max(1, max_rows // grid.size)

    to_truth = _Hellinger(grid) if hellinger_rows else None
    to_data = _Calibration(grid, coarse, edges) if calibration_rows and coarse else None

    for rows in _blocks(n, block):
        start = rows.start
        log_f = on_grid(condition[rows])
        probs, mass = _normalise(log_f, grid.volume)

        if to_truth is not None and start < hellinger_rows:
            h = slice(start, min(rows.stop, hellinger_rows))
            part = {key: np.asarray(truth[key])[h] for key in _TRUTH}
            true_log_f = grid_true_log_prob(part, grid)
            true_probs, true_mass = _normalise(true_log_f, grid.volume)
            to_truth.add(probs[: h.stop - start], mass[: h.stop - start], true_probs, true_mass)

        if to_data is not None and start < calibration_rows:
            c = slice(start, min(rows.stop, calibration_rows))
            to_data.add(probs[: c.stop - start], residual[c])

    return {
        "hellinger": None if to_truth is None else to_truth.result(),
        **(
            {"marginal_hellinger": None, "calibration": None}
            if to_data is None
            else to_data.result()
        ),
    }


class _Hellinger:
    r"""Accumulates the Hellinger distances between predicted and true bin probabilities."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.values: list[np.ndarray] = []
        self.mass: list[np.ndarray] = []
        self.true_mass: list[np.ndarray] = []

    def add(
        self, probs: np.ndarray, mass: np.ndarray, true_probs: np.ndarray, true_mass: np.ndarray
    ) -> None:
        self.values.append(hellinger(probs, true_probs))
        self.mass.append(mass)
        self.true_mass.append(true_mass)

    def result(self) -> dict[str, Any]:
        values = np.concatenate(self.values)
        summary = _mean_se("mean", values)

        return {
            "mean": summary["mean"],
            "se": summary["mean_se"],
            "median": float(np.median(values)),
            "max": float(values.max()),
            "rows": len(values),
            "bins": list(self.grid.bins),
            "model_grid_mass": float(np.concatenate(self.mass).mean()),
            "true_grid_mass": float(np.concatenate(self.true_mass).mean()),
        }


class _Calibration:
    r"""Accumulates, on the coarse grid, the calibration buckets and the marginal densities of the
    rows within the bounds, with draws of a perfectly calibrated model for the noise floors."""

    def __init__(self, grid: Grid, coarse: Grid, edges: Sequence[float] | None) -> None:
        edges = _EDGES if edges is None else np.asarray(edges, dtype=np.float64)
        if edges.ndim != 1 or len(edges) < 2 or edges[0] != 0 or edges[-1] != 1:
            raise ValueError("edges must be a sequence of at least two numbers from 0 to 1")
        if np.any(np.diff(edges) <= 0):
            raise ValueError("edges must increase")

        self.grid, self.coarse, self.edges = grid, coarse, edges
        self.rng = np.random.default_rng(0)
        buckets = len(edges) - 1
        self.predicted = np.zeros(buckets)
        self.count = np.zeros(buckets, dtype=np.int64)
        self.hits = np.zeros(buckets, dtype=np.int64)
        self.drawn_hits = np.zeros((_REPEATS, buckets), dtype=np.int64)
        self.average = np.zeros(coarse.size)
        self.histogram = np.zeros(coarse.size, dtype=np.int64)
        self.drawn_histogram = np.zeros((_REPEATS, coarse.size), dtype=np.int64)
        self.outside = 0

    def add(self, probs: np.ndarray, residual: np.ndarray) -> None:
        hit = self.coarse.locate(residual)
        inside = hit >= 0
        self.outside += int((~inside).sum())
        probs, hit = self.grid.pool(probs[inside], self.coarse), hit[inside]

        # Searching the inner edges puts p = 1 in the last bucket and p = 0 in the first.
        bucket = np.searchsorted(self.edges[1:-1], probs, side="right")
        rows = np.arange(len(hit))
        buckets = len(self.edges) - 1
        self.predicted += np.bincount(bucket.ravel(), probs.ravel(), buckets)
        self.count += np.bincount(bucket.ravel(), minlength=buckets)
        self.hits += np.bincount(bucket[rows, hit], minlength=buckets)
        self.average += probs.sum(axis=0)
        self.histogram += np.bincount(hit, minlength=self.coarse.size)

        # A row with no mass on the grid predicts nothing to draw from.
        live = probs.sum(axis=1) > 0
        cdf = np.cumsum(probs[live], axis=1)
        u = self.rng.random((int(live.sum()), _REPEATS, 1)) * cdf[:, None, -1:]
        drawn = np.minimum((u >= cdf[:, None, :]).sum(axis=-1), self.coarse.size - 1)
        drawn_bucket = np.take_along_axis(bucket[live], drawn, axis=1)
        for r in range(_REPEATS):
            self.drawn_hits[r] += np.bincount(drawn_bucket[:, r], minlength=buckets)
            self.drawn_histogram[r] += np.bincount(drawn[:, r], minlength=self.coarse.size)

    def result(self) -> dict[str, Any]:
        n = int(self.histogram.sum())
        keep = self.count > 0

        average = self.average / max(self.average.sum(), np.finfo(float).tiny)
        marginal = float(hellinger(average, self.histogram / max(n, 1)))
        floor = hellinger(average, self.drawn_histogram / max(n, 1)).mean()

        error = np.abs(self.predicted - self.hits).sum() / max(2 * n, 1)
        error_floor = np.abs(self.predicted - self.drawn_hits).sum(axis=1).mean() / max(2 * n, 1)

        return {
            "marginal_hellinger": {
                "value": marginal if n else math.nan,
                "floor": float(floor) if n else math.nan,
                "rows": n,
                "bins": list(self.coarse.bins),
            },
            "calibration": {
                "lower": self.edges[:-1][keep],
                "upper": self.edges[1:][keep],
                "predicted": self.predicted[keep] / self.count[keep],
                "observed": self.hits[keep] / self.count[keep],
                "count": self.count[keep],
                "hits": self.hits[keep],
                "ece": float(error) if n else math.nan,
                "ece_floor": float(error_floor) if n else math.nan,
                "rows": n,
                "rows_outside_bounds": self.outside,
                "bins": list(self.coarse.bins),
            },
        }


def _normalise(log_f: np.ndarray, volume: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Turns log-densities on a grid, :math:`(c, B)`, into bin probabilities renormalised over
    the grid and the grid masses before renormalising, :math:`(c)`; a row with no mass gets
    zeros."""

    # Shifting by the row's largest value keeps sharp densities from overflowing and wide
    # ones from underflowing to nothing.
    top = np.max(log_f, axis=1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    f = np.exp(log_f - top)
    total = f.sum(axis=1, keepdims=True)
    probs = f / np.where(total > 0, total, 1.0)
    with np.errstate(divide="ignore"):
        mass = np.exp(np.log(total[:, 0]) + top[:, 0] + math.log(volume))

    return probs, mass


def _check_rows(
    condition: np.ndarray, residual: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    r"""Checks that conditions, residuals and bounds agree."""

    condition, residual = np.asarray(condition), np.asarray(residual)
    if residual.ndim != 2:
        raise ValueError(f"residual must have shape (N, K), got {residual.shape}")
    if len(condition) != len(residual):
        raise ValueError(
            f"condition and residual must have as many rows, got {len(condition)} and "
            f"{len(residual)}"
        )
    if _dimension(bounds) != residual.shape[1]:
        raise ValueError(
            f"bounds are for K = {_dimension(bounds)}, residuals have K = {residual.shape[1]}"
        )

    return condition, residual


def _dimension(bounds: tuple[np.ndarray, np.ndarray]) -> int:
    r"""Returns :math:`K` of a pair of bounds."""

    lower, upper = (np.asarray(b).reshape(-1) for b in bounds)
    if lower.shape != upper.shape:
        raise ValueError(f"lower and upper bounds differ in shape: {lower.shape}, {upper.shape}")

    return len(lower)


def _rows(rows: int | None, default: int, available: int) -> int:
    r"""Returns the number of leading rows to use."""

    if rows is not None and rows < 1:
        raise ValueError(f"rows must be positive, got {rows}")

    return min(default if rows is None else rows, available)
