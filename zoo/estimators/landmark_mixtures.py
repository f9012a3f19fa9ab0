r"""A frame's landmark densities as Gaussian mixtures in the camera position, from ``params``.

Under hypothesis :math:`h` landmark :math:`l`'s residual is :math:`\epsilon_l(h) = a_l - h`,
with anchor :math:`a_l = m_l - z_l` (:mod:`~zoo.estimators.likelihood`), so a Gaussian
component :math:`\mathcal{N}(\epsilon; \mu, \Sigma)` of :math:`p(\epsilon \mid x_l)` is
:math:`\mathcal{N}(h; a_l - \mu, \Sigma)`: a linear measurement of the position, which a
Kalman update takes as it is. The uniform background over the residual bounds
:math:`[b^-, b^+]` is the constant density :math:`w_{bg} / V` on the box
:math:`a_l - b^+ \le h \le a_l - b^-`.

The Gaussian families (gaussian, fixed-gaussian, gmm) and their ensembles give Gaussians
directly. The sged-mixture's components are MV-SGEDs; each one enters through its own Gaussian
moments (:attr:`zoo.sim.mvsged.MVSGED.mean` and ``covariance``): a mixture of as many Gaussians,
of the same weights, whose means and covariances are the components'. Their skew and heavy
tails are lost; the particle filter, which scores the density itself, keeps them.

References:
    | Nonlinear Bayesian estimation using Gaussian sum approximations
    | (Alspach and Sorenson, 1972) https://doi.org/10.1109/TAC.1972.1100034
"""

__all__ = ["PARAMS_FAMILIES", "LandmarkMixtures", "check_params", "landmark_mixtures"]

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import ndtr

from zoo.errors import InputError
from zoo.runtime import DensityModel
from zoo.sim.mvsged import MVSGED

PARAMS_FAMILIES = ("gaussian", "fixed-gaussian", "gmm", "sged-mixture", "their ensembles")
r"""The families whose ``params`` graph gives the mixtures a Gaussian filter takes."""


@dataclass(frozen=True)
class LandmarkMixtures:
    r"""Each landmark's density as a Gaussian mixture in the camera position :math:`h`, plus
    its uniform background.

    Arguments:
        weight: The Gaussians' weights :math:`(L, N)`, summing with ``background`` to one.
        mean: Their means in the position, :math:`a_l - \mu_{ln}` :math:`(L, N, 2)`.
        covariance: Their covariances :math:`\Sigma_{ln}` :math:`(L, N, 2, 2)`.
        background: The background's weight :math:`w_{bg}` :math:`(L,)`.
        volume: The volume :math:`V` of the residual bounds.
        box_lower: The box of positions where the background's density is not zero,
            :math:`a_l - b^+` :math:`(L, 2)`.
        box_upper: Its upper corner, :math:`a_l - b^-` :math:`(L, 2)`.
    """

    weight: np.ndarray
    mean: np.ndarray
    covariance: np.ndarray
    background: np.ndarray
    volume: float
    box_lower: np.ndarray
    box_upper: np.ndarray

    def __len__(self) -> int:
        return len(self.weight)

    def tempered(self, unfamiliar: np.ndarray, power: float) -> "LandmarkMixtures":
        r"""The mixtures with the landmarks ``unfamiliar`` :math:`(L,)` tempered by ``power``
        :math:`\beta \in (0, 1]`: each of their Gaussians' covariances divided by
        :math:`\beta`, as :math:`\mathcal{N}(\cdot; \mu, \Sigma)^\beta \propto
        \mathcal{N}(\cdot; \mu, \Sigma / \beta)` (the particle filter's
        :class:`~zoo.estimators.FrameLikelihood` raises the density itself to
        :math:`\beta`)."""
        if power == 1.0 or not unfamiliar.any():
            return self
        scale = np.where(unfamiliar, 1.0 / power, 1.0)[:, None, None, None]
        return replace(self, covariance=self.covariance * scale)

    def background_density(
        self, landmark: int, means: np.ndarray, covariances: np.ndarray
    ) -> np.ndarray:
        r"""The background's density :math:`c \Pr_i(\text{box})` against each Gaussian
        belief component :math:`(n,)` of means :math:`(n, 2)` and covariances
        :math:`(n, 2, 2)`: its mass in the box is taken per axis, from its marginals (exact for
        a diagonal covariance, and one for a component well inside the box)."""
        std = np.sqrt(covariances[:, [0, 1], [0, 1]])
        inside = ndtr((self.box_upper[landmark] - means) / std) - ndtr(
            (self.box_lower[landmark] - means) / std
        )
        return self.background[landmark] / self.volume * inside.prod(axis=1)


def check_params(model: DensityModel) -> None:
    r"""Checks that a model can drive a Gaussian filter: it has a ``params`` graph of
    Gaussians or MV-SGEDs.

    Raises:
        InputError: It has none (a flow, a discretized model, or an ensemble of them).
    """
    if "params" not in model.graphs:
        raise InputError(
            f"{model.model_id} ({model.family}) has no params graph: the Gaussian-sum filter "
            f"and the EKF take {', '.join(PARAMS_FAMILIES)}"
        )


def landmark_mixtures(
    model: DensityModel, conditions: np.ndarray, landmarks: np.ndarray, matches: np.ndarray
) -> LandmarkMixtures:
    r"""A frame's landmark mixtures, from one ``params`` call on its surfaces.

    Arguments:
        model: An exported density with a ``params`` graph (:func:`check_params`).
        conditions: The matches' surfaces :math:`(L, *C)`.
        landmarks: Map positions :math:`m_l` :math:`(L, 2)`.
        matches: Matched image locations :math:`z_l` :math:`(L, 2)`.

    Raises:
        InputError: A covariance that is not symmetric positive definite, or weights that are
            not finite and non-negative: a corrupted export.
    """
    params = model.params(conditions)
    if "covariance" in params:
        mean = params["mean"].astype(np.float64)
        covariance = params["covariance"].astype(np.float64)
    else:
        with np.errstate(all="ignore"):
            sged = MVSGED(
                params["loc"], params["scale"], params["skew"], params["kurtosis"],
                params["rotation"],
            )  # fmt: skip
        mean, covariance = sged.mean, sged.covariance
    weight = params["weight"].astype(np.float64)
    background = params["background"].astype(np.float64)
    _check(model, weight, background, covariance)
    anchor = np.asarray(landmarks, np.float64) - np.asarray(matches, np.float64)
    lower, upper = model.lower.astype(np.float64), model.upper.astype(np.float64)
    return LandmarkMixtures(
        weight=weight,
        mean=anchor[:, None, :] - mean,
        covariance=covariance,
        background=background,
        volume=float(np.prod(upper - lower)),
        box_lower=anchor - upper,
        box_upper=anchor - lower,
    )


def _check(
    model: DensityModel, weight: np.ndarray, background: np.ndarray, covariance: np.ndarray
) -> None:
    if not (np.isfinite(weight).all() and (weight >= 0).all()):
        raise InputError(f"the params of {model.folder} give weights that are not finite and ≥ 0")
    if not (np.isfinite(background).all() and (background >= 0).all()):
        raise InputError(f"the params of {model.folder} give a background weight not finite, ≥ 0")
    a, b, c, d = (covariance[..., i, j] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    symmetric = np.allclose(b, c, rtol=1e-5, atol=1e-9)
    # A symmetric 2 × 2 matrix is positive definite when its diagonal and determinant are.
    with np.errstate(invalid="ignore"):
        positive = bool(np.isfinite(covariance).all() and np.all((a > 0) & (a * d - b * c > 0)))
    if not (symmetric and positive):
        raise InputError(
            f"the params of {model.folder} give a covariance that is not symmetric positive "
            "definite: a corrupted export; export the run again"
        )
