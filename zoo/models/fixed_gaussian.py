r"""One Gaussian, optionally plus a uniform background, fitted to all training residuals."""

__all__ = ["FixedGaussian"]

import math
from typing import Any, ClassVar

import numpy as np
import torch
from scipy.linalg import solve_triangular
from scipy.special import logsumexp
from torch import Tensor

from zoo.models.base import DataSpec
from zoo.models.gmm import LDLMixture
from zoo.models.ldl import ldl_scale

MAX_ITERATIONS = 1000
TOLERANCE = 1e-9
r"""EM stops when the mean log-likelihood per residual improves by less than this."""


class FixedGaussian(LDLMixture):
    r"""A density that ignores the condition: :math:`\mathcal{N}(\epsilon; \mu, \Sigma)`, or
    with a background :math:`(1 - w) \, \mathcal{N}(\epsilon; \mu, \Sigma) + w \, U(b^-, b^+)`.

    This is the current practice the paper's terrain-relative navigation benchmark compares
    against. It is not trained but fitted in closed form by :meth:`fit`; its buffers ``mean``,
    ``lower_raw`` and ``log_d`` hold the LDL Gaussian in raw units (a standard normal until
    fitted), so that the fit does not depend on the residual normalisation.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        spec: The dataset's shape.
        background: Whether to add the uniform background over the residual bounds.
    """

    family = "fixed-gaussian"
    trainable: ClassVar[bool] = False

    def __init__(self, spec: DataSpec, background: bool = False) -> None:
        super().__init__(spec, encoder=False, background=background)
        self.register_buffer("mean", torch.zeros(self.K))
        self.register_buffer("lower_raw", torch.zeros(self.K * (self.K - 1) // 2))
        self.register_buffer("log_d", torch.zeros(self.K))
        if background:
            self.register_buffer("background_weight", torch.tensor(0.5))
        self.fit_summary: dict[str, Any] = {}
        self.features = 1

    def hyperparameters(self) -> dict[str, Any]:
        return {"background": self.background}

    def encode(self, x: Tensor) -> Tensor:
        r"""One zero feature per condition :math:`(B, 1)`: the density ignores the condition."""
        return self.residual_mean.new_zeros(x.shape[0], 1)

    def encoded_mixture(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        lower_raw, log_d = ldl_scale(self.lower_raw, self.log_d, 1 / self.residual_std)
        if self.background:
            w = self.background_weight
            log_weight = torch.stack([torch.log1p(-w), torch.log(w)])
        else:
            log_weight = torch.zeros_like(self.log_d[:1])
        batch = h.shape[0]
        return (
            log_weight.expand(batch, -1),
            self.standardise(self.mean).expand(batch, 1, -1),
            lower_raw.expand(batch, 1, -1),
            log_d.expand(batch, 1, -1),
        )

    def fit(self, residual: np.ndarray) -> None:
        r"""Fits the density to raw residuals :math:`(N, K)` by maximum likelihood.

        Without a background, the sample mean and (biased) covariance. With one, EM for the
        two-component mixture, from the sample moments and :math:`w = 1/2`; residuals outside
        the bounds belong to the Gaussian alone. EM stops once the mean log-likelihood improves
        by less than :data:`TOLERANCE`, or after :data:`MAX_ITERATIONS`. Sets
        :attr:`fit_summary` to the ``iterations``, the mean ``log_likelihood`` of the fitted
        parameters (nats per residual, raw units) and whether EM ``converged``.

        Raises:
            ValueError: Residuals of the wrong shape, or a singular covariance.
        """
        residual = np.asarray(residual, dtype=np.float64)
        if residual.ndim != 2 or residual.shape[1] != self.K or len(residual) <= self.K:
            raise ValueError(
                f"fitting needs more than K = {self.K} residuals of shape (N, {self.K}), "
                f"got {residual.shape}"
            )
        if not np.isfinite(residual).all():
            raise ValueError("fitting needs finite residuals")
        if self.background:
            inside = np.all((residual >= self.spec.lower) & (residual <= self.spec.upper), -1)
            log_volume = np.log(np.subtract(self.spec.upper, self.spec.lower)).sum()
            w, mean, cholesky, self.fit_summary = _em(
                residual, np.where(inside, -log_volume, -np.inf)
            )
            with torch.no_grad():
                self.background_weight.fill_(w)
        else:
            mean, cholesky = _moments(residual, np.ones(len(residual)))
            log_likelihood = _log_normal(residual, mean, cholesky).mean()
            self.fit_summary = {
                "iterations": 0,
                "log_likelihood": float(log_likelihood),
                "converged": True,
            }
        diagonal = np.diag(cholesky)
        with torch.no_grad():
            self.mean.copy_(torch.as_tensor(mean))
            lower = cholesky / diagonal
            self.lower_raw.copy_(torch.as_tensor(lower[np.tril_indices(self.K, -1)]))
            self.log_d.copy_(torch.as_tensor(2 * np.log(diagonal)))


def _em(
    residual: np.ndarray, log_uniform: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, dict[str, Any]]:
    r"""EM for :math:`(1 - w) \, \mathcal{N}(\mu, \Sigma) + w \, U` from the sample moments
    and :math:`w = 1/2`, given the uniform's log density at each residual. Returns :math:`w`,
    :math:`\mu`, the Cholesky factor of :math:`\Sigma` and the fit summary."""
    w, previous = 0.5, -np.inf
    mean, cholesky = _moments(residual, np.ones(len(residual)))
    for iterations in range(MAX_ITERATIONS + 1):
        terms = np.stack([_log_normal(residual, mean, cholesky), log_uniform])
        # A weight of exactly 0 or 1 is a valid end point of EM: log 0 = -inf.
        with np.errstate(divide="ignore"):
            terms += np.log([[1 - w], [w]])
        log_likelihood = logsumexp(terms, 0)
        current = log_likelihood.mean()
        converged = current - previous < TOLERANCE
        if converged or iterations == MAX_ITERATIONS:
            break
        previous = current
        responsibility = np.exp(terms[0] - log_likelihood)
        w = 1 - responsibility.mean()
        mean, cholesky = _moments(residual, responsibility)
    summary = {
        "iterations": iterations,
        "log_likelihood": float(current),
        "converged": bool(converged),
    }
    return float(w), mean, cholesky, summary


def _moments(residual: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The weighted mean and the Cholesky factor of the weighted (biased) covariance."""
    total = weight.sum()
    mean = weight @ residual / total
    centred = residual - mean
    covariance = (weight[:, None] * centred).T @ centred / total
    try:
        return mean, np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        raise ValueError(f"the residuals' covariance is singular:\n{covariance}") from None


def _log_normal(residual: np.ndarray, mean: np.ndarray, cholesky: np.ndarray) -> np.ndarray:
    K = len(mean)
    white = solve_triangular(cholesky, (residual - mean).T, lower=True)
    log_det = 2 * np.log(np.diag(cholesky)).sum()
    return -0.5 * ((white**2).sum(0) + log_det + K * math.log(2 * math.pi))
