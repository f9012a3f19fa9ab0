r"""The probability calibration of predicted bin probabilities against observed residuals."""

__all__ = [
    "calibration",
]

from collections.abc import Sequence
from typing import Any

import numpy as np

from zoo.metrics.grid import _DEFAULTS, MAX_ROWS, Grid, GridLogProbFn, LogProbFn
from zoo.metrics.sweep import _check_rows, _grid_pass, _on_grid, _rows


def calibration(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    calibration_bins: int | None = None,
    rows: int | None = None,
    edges: Sequence[float] | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the probability calibration of the predicted bin probabilities (paper, Fig. 6).

    Every row whose residual lies within the bounds, among the first :py:`rows`, contributes one
    pair per bin of a coarse calibration grid: the bin's predicted probability (renormalised as
    in :func:`conditional_hellinger` on the fine grid, where the midpoint rule is accurate, then
    summed into the coarse bins) and whether the residual fell in it. Pairs are grouped into
    buckets of predicted probability, :math:`[0, 10^{-6})` then two per decade up to 1 by
    default; a calibrated model's observed frequency in each bucket equals its mean predicted
    probability. The coarse grid gives every bucket enough hits to estimate a frequency; the
    fine grid must resolve the densities within each coarse bin, or the midpoint rule's error
    shows up as miscalibration of the truth itself (at :math:`K = 2`, 64 evaluation bins per 16
    calibration bins leave the truth at its noise floor, 32 per 16 do not).

    The summary :py:`ece` is the count-weighted calibration error relative to the hits,

    .. math:: \mathrm{ECE} = \frac{1}{2 n} \sum_b n_b |\bar{p}_b - f_b|
        = \frac{1}{2 n} \sum_b \Big| \sum_{(r, i) \in b} p_{ri} - \sum_{(r, i) \in b}
        \mathbb{1}[\epsilon_r \in i] \Big|

    over buckets :math:`b` of :math:`n_b` pairs, :math:`n` rows. As each row's probabilities and
    hits both sum to one, it is the fraction of probability mass that the buckets misplace, in
    :math:`[0, 1]`; the usual normalisation by the number of pairs would shrink it by the number
    of bins, towards zero for any model. Finite rows keep it above zero even for a calibrated
    model: :py:`ece_floor` is its mean for residuals drawn from the predicted densities
    themselves (20 draws, seeded).

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The evaluation bins per dimension, by default 512, 64 and 32 for
            :math:`K = 1, 2, 3`.
        calibration_bins: The calibration bins per dimension, dividing :py:`bins`, by default
            32, 16 and 8.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        edges: The increasing bucket edges, from 0 to 1.
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with, per non-empty bucket, the lists :py:`lower` and :py:`upper` (its
        edges), :py:`predicted` (mean predicted probability), :py:`observed` (frequency of
        hits), :py:`count` (pairs) and :py:`hits`; and :py:`ece`, :py:`ece_floor`, :py:`rows`
        (within the bounds), :py:`rows_outside_bounds` and :py:`bins`; :py:`None` for
        :math:`K > 3`.
    """

    parts = _calibration_pass(
        log_prob_fn,
        grid_fn,
        condition,
        residual,
        bounds,
        bins,
        calibration_bins,
        rows,
        edges,
        max_rows,
    )

    return None if parts is None else parts["calibration"]


def _calibration_pass(
    log_prob_fn: LogProbFn,
    grid_fn: GridLogProbFn | None,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None,
    calibration_bins: int | None,
    rows: int | None,
    edges: Sequence[float] | None,
    max_rows: int,
) -> dict[str, Any] | None:
    r"""Runs the grid pass of the metrics that need no truth, with their defaults."""

    condition, residual = _check_rows(condition, residual, bounds)
    K = residual.shape[1]
    if K not in _DEFAULTS:
        return None

    fine, coarse, _, c_rows = _DEFAULTS[K]
    grid = Grid.over(bounds, bins or fine)
    n = _rows(rows, c_rows, len(residual))

    return _grid_pass(
        _on_grid(log_prob_fn, grid_fn, grid, max_rows),
        condition,
        residual=residual,
        grid=grid,
        coarse=grid.coarsen(calibration_bins or coarse),
        calibration_rows=n,
        max_rows=max_rows,
        edges=edges,
    )
