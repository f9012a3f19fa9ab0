r"""Conditional Gaussian mixture with LDL covariances and an optional uniform background."""

__all__ = ["MONOMIAL_MAX_K", "GaussianMixture", "LDLMixture"]

from typing import Any

import torch
from torch import Tensor

from zoo.models.background import BackgroundMixture, mixture_head
from zoo.models.base import LOG_TWO_PI, DataSpec
from zoo.models.ldl import (
    ldl_covariance,
    ldl_log_prob,
    ldl_quadratic,
    ldl_sample,
    ldl_scale,
    log_diagonal,
    quadratic_features,
    unit_lower,
)

MONOMIAL_MAX_K = 2
r"""The largest :math:`K` at which residual sets are scored as a product of monomials."""


class LDLMixture(BackgroundMixture):
    r"""A mixture of :math:`N` LDL Gaussians :math:`f_n = \mathcal{N}(\epsilon; \mu_n(x),
    \Sigma_n(x))`, optionally with the uniform background of
    :class:`~zoo.models.background.BackgroundMixture`. Subclasses provide
    :meth:`encoded_mixture`, the parameters in standard residual units; this class turns them
    into densities, samples and raw-unit parameters.
    """

    def encoded_mixture(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        r"""The log-weights :math:`(B, M)` of the :math:`N` Gaussians then the background, if
        any, and the Gaussians' means :math:`(B, N, K)`, ``lower_raw`` :math:`(B, N, K(K-1)/2)`
        and ``log_d`` :math:`(B, N, K)` in standard units, from encoded conditions
        :math:`(B, F)`."""
        raise NotImplementedError

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        r"""Each Gaussian's log density is linear in the monomials of the standardised
        residual (:func:`~zoo.models.ldl.ldl_quadratic`), so a condition's :math:`G` residuals
        under its :math:`N` Gaussians are one matrix product :math:`(G, F) \times (F, N)`. It
        is taken in float64: near a narrow Gaussian far from the origin of the standard units
        the terms cancel, and a 5-epoch gmm on ``trn-tiny`` was 1 nat off at a log density of
        -130 in float32 (onnxruntime and torch alike, by their order of summation). In float64
        a TRN frame (50 surfaces of 1,024 residuals) costs 2% more.

        Beyond :data:`MONOMIAL_MAX_K` the residual is whitened per Gaussian instead: the
        monomials' terms cancel, and their float32 error grows with their number (at
        :math:`K = 6`, 28 monomials, an exported graph was 30 times less accurate than the
        whitened form on residuals far from the mixture)."""
        if self.K > MONOMIAL_MAX_K:
            parameters = (t.unsqueeze(1) for t in self.encoded_mixture(h))
            return self._log_density(*parameters, eps)
        log_weight, mean, lower_raw, log_d = self.encoded_mixture(h)
        N = mean.shape[-2]
        double = (t.double() for t in (mean, lower_raw, log_d))
        coefficients = -0.5 * ldl_quadratic(*double)
        bias = log_weight[:, :N] - 0.5 * (log_d.sum(-1) + self.K * LOG_TWO_PI)
        features = quadratic_features(self.standardise(eps).double())
        quadratic = (features @ coefficients.mT).to(h.dtype)
        terms = quadratic + (bias + self.log_jacobian()).unsqueeze(1)
        return self._mix(terms, log_weight.unsqueeze(1), eps)

    def _log_density(
        self, log_weight: Tensor, mean: Tensor, lower_raw: Tensor, log_d: Tensor, eps: Tensor
    ) -> Tensor:
        r"""The mixture density at raw residuals ``eps`` :math:`(..., K)`, broadcasting against
        the parameters' leading axes."""
        N = mean.shape[-2]
        z = self.standardise(eps).unsqueeze(-2)
        terms = log_weight[..., :N] + ldl_log_prob(z, mean, lower_raw, log_d) + self.log_jacobian()
        return self._mix(terms, log_weight, eps)

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""Uniform ``u`` :math:`(B, n)` choosing the component, standard normal ``z``
        :math:`(B, n, K)` for a Gaussian draw and uniform ``v`` :math:`(B, n, K)` for a
        background draw."""
        return (("u", "uniform", 0), ("z", "normal", self.K), ("v", "uniform", self.K))

    def sample_from_noise(self, x: Tensor, u: Tensor, z: Tensor, v: Tensor) -> Tensor:
        log_weight, mean, lower_raw, log_d = self.mixture(x)
        N, M = mean.shape[1], log_weight.shape[1]
        cdf = torch.cumsum(torch.exp(log_weight), -1).unsqueeze(1)
        # Rounding can leave the last cumulative weight just below u.
        index = (u.unsqueeze(-1) > cdf).sum(-1).clamp(max=M - 1)
        # A one-hot product picks the chosen Gaussian's parameters: no gather, no masks.
        chosen = (index.unsqueeze(-1) == torch.arange(N, device=u.device)).to(z.dtype)
        mean, lower_raw, log_d = (
            (chosen.unsqueeze(-1) * p.unsqueeze(1)).sum(-2) for p in (mean, lower_raw, log_d)
        )
        sample = self.unstandardise(ldl_sample(mean, lower_raw, log_d, z))
        if self.background:
            sample = torch.where(index.unsqueeze(-1) == N, self._uniform(v), sample)
        return sample

    def params(self, x: Tensor) -> dict[str, Tensor]:
        r"""The mixture in raw units: Gaussian ``weight`` :math:`(B, N)`, ``mean``
        :math:`(B, N, K)`, ``covariance``, ``lower`` (:math:`L`) :math:`(B, N, K, K)`,
        ``diagonal`` (:math:`d`) :math:`(B, N, K)` and the ``background`` weight :math:`(B,)`
        (zeros without a background). The Gaussian weights sum to one minus the background."""
        log_weight, mean, lower_raw, log_d = self.mixture(x)
        weight = torch.exp(log_weight)
        N = mean.shape[1]
        lower_raw, log_d = ldl_scale(lower_raw, log_d, self.residual_std)
        return {
            "weight": weight[:, :N],
            "mean": self.unstandardise(mean),
            "covariance": ldl_covariance(lower_raw, log_d),
            "lower": unit_lower(lower_raw, self.K),
            "diagonal": torch.exp(log_d),
            "background": weight[:, N] if self.background else torch.zeros_like(weight[:, 0]),
        }


class GaussianMixture(LDLMixture):
    r"""A conditional Gaussian mixture density network.

    A linear head on the condition features predicts, for each of the :math:`N` components, the
    mean, the strictly-lower entries of :math:`L` and :math:`\log D` in standard residual units,
    and the softmax logits of the :math:`N` weights (plus one with a background):
    :math:`N (K(K+3)/2 + 1)` outputs. The components' mean biases start at normal quantiles of
    a Halton sequence, spread over the standardised data, so that they do not start alike and
    collapse into one.

    References:
        | Mixture Density Networks (Bishop, 1994)
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
        components: The number of Gaussians :math:`N`.
        background: Whether to add a predicted uniform background over the residual bounds.
    """

    family = "gmm"

    def __init__(
        self,
        spec: DataSpec,
        width: int = 128,
        depth: int = 3,
        components: int = 5,
        background: bool = False,
    ) -> None:
        super().__init__(spec, width, depth, background=background)
        self.components = components
        self.sizes = (self.K, self.K * (self.K - 1) // 2, self.K)
        self.head = mixture_head(self.features, self.K, components, self.sizes, background)

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **super().hyperparameters(),
            "components": self.components,
            "background": self.background,
        }

    def encoded_mixture(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        h = self.head(h)
        size = self.components * sum(self.sizes)
        gaussians = h[:, :size].unflatten(-1, (self.components, sum(self.sizes)))
        mean, lower_raw, log_d = gaussians.split(self.sizes, -1)
        return torch.log_softmax(h[:, size:], -1), mean, lower_raw, log_diagonal(log_d)
