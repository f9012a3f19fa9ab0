r"""The probability calibration of predicted bin probabilities against observed residuals."""

__all__ = [
    "calibration",
]

from collections.abc import Sequence
from typing import Any

import numpy as np

from zoo.metrics.grid import _DEFAULTS, Grid
from zoo.metrics.sampled import DEFAULT_SAMPLES, SampleFn, sampled_pass
from zoo.metrics.sweep import _check_rows, _rows


def calibration(
    sample_fn: SampleFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    calibration_bins: int | None = None,
    rows: int | None = None,
    samples: int = DEFAULT_SAMPLES,
    edges: Sequence[float] | None = None,
    seed: int = 0,
) -> dict[str, Any] | None:
    r"""Returns the probability calibration of the predicted bin probabilities (paper, Fig. 7).

    Every row whose residual lies within the bounds, among the first :py:`rows`, contributes one
    pair per bin of a calibration grid: the bin's predicted probability and whether the residual
    fell in it. The probability is the fraction of :py:`samples` draws of the model for that
    row that fall in the bin, among those within the bounds (as the scored residuals are), so it
    is right however sharp the density is; probabilities below :math:`1 / \text{samples}` are
    estimated as zero. Pairs are grouped into buckets of predicted probability,
    :math:`[0, 10^{-6})` then two per decade up to 1 by default; a calibrated model's observed
    frequency in each bucket equals its mean predicted probability.

    The summary :py:`ece` is the count-weighted calibration error relative to the hits,

    .. math:: \mathrm{ECE} = \frac{1}{2 n} \sum_b n_b |\bar{p}_b - f_b|
        = \frac{1}{2 n} \sum_b \Big| \sum_{(r, i) \in b} p_{ri} - \sum_{(r, i) \in b}
        \mathbb{1}[\epsilon_r \in i] \Big|

    over buckets :math:`b` of :math:`n_b` pairs, :math:`n` rows. As each row's probabilities and
    hits both sum to one, it is the fraction of probability mass that the buckets misplace, in
    :math:`[0, 1]`; the usual normalisation by the number of pairs would shrink it by the number
    of bins, towards zero for any model. Finite rows and finite samples keep it above zero even
    for a calibrated model: :py:`ece_floor` is its mean when each row's residual is replaced by
    a further, independent draw of the model (20 repetitions, seeded), which is what the model's
    own ECE is if its samples are right.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        sample_fn: The model's sampler.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        calibration_bins: The calibration bins per dimension, by default 32, 16 and 8 for
            :math:`K = 1, 2, 3`.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        samples: The draws per row behind its bin probabilities.
        edges: The increasing bucket edges, from 0 to 1.
        seed: The seed of the draws.

    Returns:
        A dictionary with, per non-empty bucket, the lists :py:`lower` and :py:`upper` (its
        edges), :py:`predicted` (mean predicted probability), :py:`observed` (frequency of
        hits), :py:`count` (pairs) and :py:`hits`; and :py:`ece`, :py:`ece_floor`, :py:`rows`
        (within the bounds), :py:`rows_outside_bounds` and :py:`bins`; :py:`None` for
        :math:`K > 3`.
    """

    parts = _sampled(
        sample_fn, condition, residual, bounds, calibration_bins, rows, samples, edges, seed
    )

    return None if parts is None else parts["calibration"]


def _sampled(
    sample_fn: SampleFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    calibration_bins: int | None,
    rows: int | None,
    samples: int,
    edges: Sequence[float] | None,
    seed: int,
) -> dict[str, Any] | None:
    r"""Runs the sampled pass of the metrics that need no truth, with their defaults."""

    condition, residual = _check_rows(condition, residual, bounds)
    K = residual.shape[1]
    if K not in _DEFAULTS:
        return None
    _, coarse, _, c_rows = _DEFAULTS[K]
    return sampled_pass(
        sample_fn,
        condition,
        residual,
        Grid.over(bounds, calibration_bins or coarse),
        _rows(rows, c_rows, len(residual)),
        samples,
        edges,
        seed,
    )
