r"""Navigation error as navigation engineers report it: CEP, percentiles, RMSE, lost track, NEES.

References:
    | Estimation with Applications to Tracking and Navigation (Bar-Shalom, Li & Kirubarajan,
    | 2001), Section 5.4: the normalised estimation error squared and its chi-square test
"""

__all__ = [
    "CHI2_95",
    "consistency",
    "error_summary",
    "lost_episodes",
    "radial_errors",
    "reacquisition",
    "textureless_stretches",
]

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


def textureless_stretches(
    inliers: np.ndarray, min_inliers: int = 2, min_frames: int = 3
) -> list[tuple[int, int]]:
    r"""The stretches of frames that saw too little texture to fix the position: runs of at
    least ``min_frames`` consecutive frames with fewer than ``min_inliers`` inlier matches.

    Arguments:
        inliers: Inlier matches per frame :math:`(F,)`.
        min_inliers: The fewest inliers of a frame with texture.
        min_frames: The shortest run that counts as a stretch.

    Returns:
        ``(start, stop)`` per stretch: its first frame and the first frame after it (``F``
        for a stretch that lasts to the end).
    """
    poor = np.concatenate([[False], np.asarray(inliers) < min_inliers, [False]])
    edges = np.flatnonzero(poor[1:] != poor[:-1])
    return [
        (int(start), int(stop))
        for start, stop in zip(edges[::2], edges[1::2], strict=True)
        if stop - start >= min_frames
    ]


def reacquisition(
    errors: np.ndarray, stretches: list[tuple[int, int]], radius: float = 1.0
) -> list[dict[str, Any]]:
    r"""How long a filter takes to re-acquire after each textureless stretch.

    Arguments:
        errors: The filter's radial errors per frame :math:`(F,)`, in pixels.
        stretches: ``(start, stop)`` per stretch, from :func:`textureless_stretches`.
        radius: The error within which the filter has re-acquired, in pixels.

    Returns:
        Per stretch: ``start``, ``stop``, the largest error during it (``drift``, pixels) and
        ``frames``, the frames from ``stop`` until the first frame within ``radius`` (0 if
        ``stop`` is one), ``None`` if none is before the flight ends.
    """
    errors = np.asarray(errors, dtype=np.float64)
    events = []
    for start, stop in stretches:
        within = np.flatnonzero(errors[stop:] <= radius)
        events.append(
            {
                "start": start,
                "stop": stop,
                "drift": float(errors[start : stop + 1].max()),
                "frames": int(within[0]) if within.size else None,
            }
        )
    return events
