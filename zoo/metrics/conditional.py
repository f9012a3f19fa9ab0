r"""The Hellinger distance between the predicted and the true conditional densities."""

__all__ = [
    "conditional_hellinger",
]

from collections.abc import Mapping
from typing import Any

import numpy as np

from zoo.metrics.grid import _DEFAULTS, MAX_ROWS, Grid, GridLogProbFn, LogProbFn
from zoo.metrics.sweep import _dimension, _grid_pass, _on_grid, _rows


def conditional_hellinger(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    truth: Mapping[str, np.ndarray],
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    rows: int | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the Hellinger distance between the predicted and the true density, averaged over
    test conditions.

    For each of the first :py:`rows` conditions, both densities are evaluated at the midpoints of
    a regular grid over the bounds, times the bin volume, and each set of bin probabilities is
    renormalised to sum to one over the grid. Renormalising makes both distributions proper, so
    :math:`H \in [0, 1]`; it compares the two densities conditioned on the bounds, so mass that
    either puts outside them (for which the NLL accounts) does not count; and it cancels the
    midpoint rule's error on the total mass, so the truth scored against itself gives exactly
    zero. The grid masses before renormalising are returned as a check that the grid resolves the
    densities: far from one, the grid is too coarse or the bounds too narrow.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        truth: The true MM-SGED of every row, as :meth:`zoo.sim.MMSGED.from_truth` takes it.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The bins per dimension, by default 512, 64 and 32 for :math:`K = 1, 2, 3`.
        rows: The number of conditions, the first ones, by default 500 (100 for :math:`K = 3`).
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with :py:`mean`, its standard error :py:`se`, :py:`median` and :py:`max`
        of the distances, :py:`rows`, :py:`bins`, and the mean grid masses
        :py:`model_grid_mass` and :py:`true_grid_mass`; :py:`None` for :math:`K > 3`.
    """

    K = _dimension(bounds)
    if K not in _DEFAULTS:
        return None

    grid = Grid.over(bounds, bins or _DEFAULTS[K][0])
    n = _rows(rows, _DEFAULTS[K][2], len(condition))
    parts = _grid_pass(
        _on_grid(log_prob_fn, grid_fn, grid, max_rows),
        condition,
        grid=grid,
        truth=truth,
        hellinger_rows=n,
        max_rows=max_rows,
    )

    return parts["hellinger"]
