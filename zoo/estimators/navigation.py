r"""Navigation error as navigation engineers report it: CEP, percentiles, RMSE, lost track, NEES.

References:
    | Estimation with Applications to Tracking and Navigation (Bar-Shalom, Li & Kirubarajan,
    | 2001), Section 5.4: the normalised estimation error squared and its chi-square test
"""

__all__ = ["CHI2_95", "consistency", "error_summary", "lost_episodes", "radial_errors"]

from typing import Any

import numpy as np

CHI2_95 = 5.991464547107979
r"""The 95% quantile of the chi-square distribution with two degrees of freedom: a 2-D error
lies inside the 95% covariance ellipse when its NEES is at most this."""


def radial_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    r"""Horizontal distances :math:`\|\hat p_t - p_t\|` :math:`(F,)` between estimates and
    truth :math:`(F, 2)`."""
    return np.hypot(*(np.asarray(estimate) - np.asarray(truth)).T)


def lost_episodes(errors: np.ndarray, radius: float) -> int:
    r"""How many times the error rises beyond ``radius``: the number of runs of consecutive
    frames whose error exceeds it."""
    lost = np.concatenate([[False], np.asarray(errors) > radius])
    return int((lost[1:] & ~lost[:-1]).sum())


def error_summary(errors: np.ndarray, reference_median: float | None = None) -> dict[str, Any]:
    r"""The statistics of radial errors :math:`(F,)`.

    Arguments:
        errors: Radial errors, in pixels.
        reference_median: The median error of the best estimator on the same frames, for the
            fraction of frames beyond three times it; ``None`` to leave that out.

    Returns:
        ``cep50`` (the median), ``p90``, ``p95``, ``rmse``, ``max`` and, with a reference,
        ``beyond_3x_best``.
    """
    errors = np.asarray(errors, dtype=np.float64)
    summary: dict[str, Any] = {
        "frames": len(errors),
        "cep50": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "p95": float(np.percentile(errors, 95)),
        "rmse": float(np.sqrt(np.mean(errors**2))),
        "max": float(errors.max()),
    }
    if reference_median is not None:
        summary["beyond_3x_best"] = float(np.mean(errors > 3 * reference_median))
    return summary


def consistency(estimate: np.ndarray, covariance: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    r"""Covariance consistency of 2-D estimates: the NEES
    :math:`e_t^\top P_t^{-1} e_t` with :math:`e_t = \hat p_t - p_t`, whose mean is 2 for a
    consistent estimator, and the fraction of frames whose truth lies inside the 95% ellipse.

    Arguments:
        estimate: Estimates :math:`(F, 2)`.
        covariance: Their covariances :math:`(F, 2, 2)`.
        truth: The true positions :math:`(F, 2)`.
    """
    error = np.asarray(estimate, np.float64) - np.asarray(truth, np.float64)
    nees = np.einsum("fi,fij,fj->f", error, np.linalg.inv(covariance), error)
    return {
        "nees_mean": float(nees.mean()),
        "nees_median": float(np.median(nees)),
        "coverage_95": float(np.mean(nees <= CHI2_95)),
    }
