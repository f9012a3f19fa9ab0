r"""One pass of a model and the truth over the grid of the first rows, and the checks of the
metrics' inputs."""

__all__ = []

import math
from collections.abc import Callable, Mapping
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
    truth: Mapping[str, np.ndarray],
    hellinger_rows: int,
) -> dict[str, Any]:
    r"""Evaluates the model and the truth on the grid of the first rows: the Hellinger distance.

    Conditions are taken in blocks small enough that a block's grid fits :py:`max_rows`, so
    memory stays bounded whatever the number of rows.
    """

    if "weight" not in truth:
        raise ValueError("truth lacks 'weight'")
    if len(truth["weight"]) != len(condition):
        raise ValueError(f"truth has {len(truth['weight'])} rows, condition has {len(condition)}")

    block = max(1, max_rows // grid.size)
    to_truth = _Hellinger(grid)
    for rows in _blocks(hellinger_rows, block):
        probs, mass = _normalise(on_grid(condition[rows]), grid.volume)
        part = {key: np.asarray(truth[key])[rows] for key in _TRUTH}
        true_probs, true_mass = _normalise(grid_true_log_prob(part, grid), grid.volume)
        to_truth.add(probs, mass, true_probs, true_mass)

    return {"hellinger": to_truth.result()}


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
