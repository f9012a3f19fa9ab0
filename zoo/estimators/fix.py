r"""The per-frame fix: the camera position that maximises a frame's landmark likelihood.

The TRN system's own per-frame output, independent of any filter: over candidate positions
within the search range of the predicted position, the maximiser of
:math:`\sum_l \log p(\epsilon_l(h) \mid x_l)` (:class:`~zoo.estimators.FrameLikelihood`),
found coarse to fine. The coarse stage scores a one-pixel grid over the search range together
with every landmark's own position fix :math:`m_l - z_l` (where its residual is zero), so a
likelihood sharper than the grid still has a candidate on its peak; each fine stage scores a
grid about the best candidate so far.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V: a TRN system's per-frame position from its landmark matches)
"""

__all__ = ["Fix", "FixSearch", "frame_fix"]

from dataclasses import dataclass

import numpy as np

from zoo.estimators.likelihood import FrameLikelihood
from zoo.trn import TRNConfig


@dataclass(frozen=True)
class FixSearch:
    r"""Where and how finely :func:`frame_fix` looks.

    Arguments:
        radius: Half side of the coarse square about the predicted position, in pixels: the
            search range of the matcher's window, beyond which no match can be right.
        step: Spacing of the coarse grid, in pixels.
        refinements: Fine stages; each scores a grid of ``fine_points`` per axis spanning one
            step of the stage before about the best candidate, and so shrinks the step by a
            factor ``(fine_points - 1) / 2``.
        fine_points: Points per axis of a fine stage's grid (odd, so that the best candidate
            so far is on it).
    """

    radius: float = 16.0
    step: float = 2.0
    refinements: int = 5
    fine_points: int = 9

    @classmethod
    def for_matcher(cls, config: TRNConfig) -> "FixSearch":
        r"""The search over a matcher's search range: beyond half its placements per axis no
        placement of the template is the landmark's."""
        return cls(radius=float(config.surface_size // 2))

    def __post_init__(self) -> None:
        if not (self.radius > 0 and self.step > 0 and self.step <= self.radius):
            raise ValueError(f"need 0 < step <= radius, got {self.step} and {self.radius}")
        if self.refinements < 0 or self.fine_points < 3 or self.fine_points % 2 == 0:
            raise ValueError("refinements must be ≥ 0 and fine_points odd and ≥ 3")


@dataclass(frozen=True)
class Fix:
    r"""A per-frame fix: the position, its log likelihood and how many hypotheses it scored."""

    position: np.ndarray
    log_likelihood: float
    hypotheses: int


def _square(centre: np.ndarray, half: float, points: int) -> np.ndarray:
    axis = np.linspace(-half, half, points)
    return centre + np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)


def frame_fix(
    likelihood: FrameLikelihood, predicted: np.ndarray, search: FixSearch | None = None
) -> Fix:
    r"""The position within the search range that maximises the frame's likelihood.

    Arguments:
        likelihood: The frame's likelihood (:meth:`~zoo.estimators.LandmarkLikelihood.frame`).
        predicted: The predicted camera position :math:`(2,)` the search is centred on.
        search: The search; :class:`FixSearch` defaults.

    Returns:
        The fix. Where every candidate has zero likelihood the fix is the predicted position,
        with log likelihood :math:`-\infty`.
    """
    search = FixSearch() if search is None else search
    predicted = np.asarray(predicted, dtype=np.float64)
    points = 2 * int(search.radius // search.step) + 1
    coarse = _square(predicted, search.step * (points // 2), points)
    own = np.asarray(likelihood.landmarks, np.float64) - np.asarray(likelihood.matches, np.float64)
    own = own[np.abs(own - predicted).max(axis=1) <= search.radius]
    candidates = np.concatenate([coarse, own])
    scored = 0
    best, best_value, step = predicted, -np.inf, search.step
    for stage in range(search.refinements + 1):
        if stage > 0:
            candidates = _square(best, step, search.fine_points)
            step /= (search.fine_points - 1) / 2
        values = likelihood(candidates)
        scored += len(candidates)
        index = int(np.argmax(values))
        if values[index] > best_value:
            best, best_value = candidates[index], float(values[index])
    return Fix(np.array(best), best_value, scored)
