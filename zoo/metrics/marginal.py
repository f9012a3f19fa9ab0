r"""The Hellinger distance between the average predicted density and the residuals' histogram."""

__all__ = [
    "marginal_hellinger",
]

from typing import Any

import numpy as np

from zoo.metrics.calibration import _sampled
from zoo.metrics.sampled import DEFAULT_SAMPLES, SampleFn


def marginal_hellinger(
    sample_fn: SampleFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    calibration_bins: int | None = None,
    rows: int | None = None,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
) -> dict[str, Any] | None:
    r"""Returns the Hellinger distance between the average predicted density and the histogram of
    the observed residuals, which needs no truth (the paper's H of its TRN table).

    Over the rows whose residual lies within the bounds, among the first :py:`rows`, each row's
    predicted bin probabilities (the fractions of its samples, as in :func:`calibration`) are
    averaged and compared with the histogram of the same rows' residuals on that grid. Using the
    same rows pairs the two, so the variation between conditions cancels and only the sampling
    noise of one residual per row remains. That noise keeps even a perfect model above zero:
    :py:`floor` is the mean distance when each residual is replaced by a further draw of the
    model (20 repetitions, seeded), the value a perfect model would score on as many rows. The
    marginal loses the conditional structure, which is why it is paired with the NLL.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)

    Arguments:
        sample_fn: The model's sampler.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        calibration_bins: The histogram's bins per dimension, by default 32, 16 and 8 for
            :math:`K = 1, 2, 3`.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        samples: The draws per row behind its bin probabilities.
        seed: The seed of the draws.

    Returns:
        A dictionary with :py:`value`, :py:`floor`, :py:`rows` (within the bounds) and
        :py:`bins`; :py:`None` for :math:`K > 3`.
    """

    parts = _sampled(
        sample_fn, condition, residual, bounds, calibration_bins, rows, samples, None, seed
    )

    return None if parts is None else parts["marginal_hellinger"]
