r"""The Hellinger distance between the average predicted density and the residuals' histogram."""

__all__ = [
    "marginal_hellinger",
]

from typing import Any

import numpy as np

from zoo.metrics.calibration import _calibration_pass
from zoo.metrics.grid import MAX_ROWS, GridLogProbFn, LogProbFn


def marginal_hellinger(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    calibration_bins: int | None = None,
    rows: int | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the Hellinger distance between the average predicted density and the histogram of
    the observed residuals, which needs no truth.

    Over the rows whose residual lies within the bounds, among the first :py:`rows`, each row's
    predicted bin probabilities (renormalised as in :func:`conditional_hellinger`, then summed
    into the bins of the coarser calibration grid) are averaged and compared with the histogram
    of the same rows' residuals on that grid. Using the same rows pairs the two, so the variation
    between conditions cancels and only the sampling noise of one residual per row remains.
    That noise keeps even a perfect model above zero: :py:`floor` is the mean distance for
    residuals drawn from the predicted densities themselves (20 draws, seeded), the value a
    perfect model would score on as many rows. The marginal loses the conditional structure,
    which is why it is paired with the NLL.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The evaluation bins per dimension, by default 512, 64 and 32 for
            :math:`K = 1, 2, 3`.
        calibration_bins: The histogram's bins per dimension, dividing :py:`bins`, by default 32,
            16 and 8.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with :py:`value`, :py:`floor`, :py:`rows` (within the bounds) and
        :py:`bins`; :py:`None` for :math:`K > 3`.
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
        None,
        max_rows,
    )

    return None if parts is None else parts["marginal_hellinger"]
