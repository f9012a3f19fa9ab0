r"""Conditional mixture of multivariate skewed generalised error distributions (MV-SGEDs)."""

__all__ = ["KURTOSIS_BOUNDS", "SKEW_BOUND", "SGEDMixture", "givens_rotation"]

import math
from itertools import combinations
from typing import Any

import numpy as np
import torch
from scipy.special import logit
from torch import Tensor

from zoo.models.background import BackgroundMixture, mixture_head
from zoo.models.base import DataSpec
from zoo.models.ldl import log_diagonal
from zoo.models.special import log_gamma

KURTOSIS_BOUNDS = (0.5, 10.0)
r"""The range of each component's shape :math:`p`, a choice rather than a limit of the
density: it holds the simulator's :math:`[1, 8]` with room on both sides, tails heavier than
Laplace's below 1 included, and keeps a component from degenerating into a box
(:math:`p \to \infty`) or into tails too heavy to train on (:math:`p \to 0`)."""
SKEW_BOUND = 0.95
r"""The bound on each skew :math:`|\lambda_k|`: at :math:`\pm 1` one half-axis has zero
scale and the density is singular."""
_SQUARED_NORM_FLOOR = 1e-30
r"""Keeps :math:`\|u\|^p` differentiable at the location, where :math:`\|u\| = 0`."""
_LOG_POWER_CEILING = 80.0
r"""Caps :math:`\log \|u\|^p`: far from a narrow component of large :math:`p`, :math:`\|u\|^p`
overflows float32 (:math:`10^{40}` at :math:`\|u\| = 10^4`, :math:`p = 10`), and the infinite
term, of weight zero in the mixture, makes its gradient NaN. At the cap the component's density
is :math:`e^{-e^{80}}`, zero in any precision."""


def givens_rotation(angles: Tensor, K: int) -> Tensor:
    r"""The rotation :math:`R = \prod_{i < j} G_{ij}(\theta_{ij}) \in SO(K)` of
    :math:`K(K-1)/2` angles :math:`(..., K(K-1)/2)`, pairs in lexicographic order; returns
    :math:`(..., K, K)`.

    Each Givens factor mixes two columns, so the product is plain arithmetic on columns,
    with no matrix exponential or inverse to export. Every rotation is reached; the skews'
    signs supply the reflections.
    """
    batch = angles.shape[:-1]
    identity = torch.eye(K, dtype=angles.dtype, device=angles.device)
    columns = [identity[:, k].expand(*batch, K) for k in range(K)]
    for index, (i, j) in enumerate(combinations(range(K), 2)):
        angle = angles[..., index : index + 1]
        cos, sin = torch.cos(angle), torch.sin(angle)
        columns[i], columns[j] = (
            cos * columns[i] + sin * columns[j],
            cos * columns[j] - sin * columns[i],
        )
    return torch.stack(columns, -1)


class SGEDMixture(BackgroundMixture):
    r"""A conditional mixture of :math:`N` MV-SGEDs, optionally with a uniform background.

    Component :math:`n` is the corrected MV-SGED of :class:`zoo.sim.MVSGED`,

    .. math:: f_n(\epsilon) = \frac{p \, \Gamma(K / 2)}{2 \pi^{K / 2} \prod_k s_k \,
        \Gamma(K / p)} \exp(-\|u\|^p), \quad u_k = \frac{y_k}{s_k (1 + \lambda_k
        \operatorname{sgn} y_k)}, \quad y = R^\top (\epsilon - \mu),

    each with its own location :math:`\mu`, scales :math:`s`, rotation :math:`R` (Givens
    angles, :func:`givens_rotation`), skews :math:`\lambda \in (-\Lambda, \Lambda)`,
    :math:`\Lambda =` :data:`SKEW_BOUND`, and shape :math:`p` in :data:`KURTOSIS_BOUNDS`
    (:math:`p = 2` Gaussian, :math:`p = 1` Laplace, :math:`p < 1` heavier tails and a sharper
    peak). A linear head on the condition features predicts them all and the softmax logits of
    the weights. The normalising constant's :math:`\log \Gamma(K / p)` is
    :func:`~zoo.models.special.log_gamma`, which exports to ONNX.

    The residuals are standardised by one scale shared by every axis, so that a rotation in
    standard units is one in raw units and :meth:`params` are MV-SGED parameters a
    :class:`zoo.sim.MMSGED` takes as they are. Sampling needs Gamma variates whose shape
    :math:`K / p` depends on the condition, which an exported graph cannot take as noise: the
    family has no ``sample`` graph, and :mod:`zoo.runtime` samples it from ``params``.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | A Practical Guide to Heavy Tails (Adler et al., 1998), the generalised error
        |   distribution
        | Mixture Density Networks (Bishop, 1994)

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
        components: The number of MV-SGEDs :math:`N`.
        background: Whether to add a predicted uniform background over the residual bounds.
    """

    family = "sged-mixture"

    def __init__(
        self,
        spec: DataSpec,
        width: int = 128,
        depth: int = 3,
        components: int = 3,
        background: bool = False,
    ) -> None:
        super().__init__(spec, width, depth, background=background)
        K = self.K
        self.components = components
        # Location, log-scale, rotation angles, skew, shape.
        self.sizes = (K, K, K * (K - 1) // 2, K, 1)
        self.head = mixture_head(self.features, K, components, self.sizes, background)
        lower, upper = KURTOSIS_BOUNDS
        with torch.no_grad():
            bias = self.head.bias[: components * sum(self.sizes)].view(components, -1)
            # Every component starts Gaussian.
            bias[:, -1] = float(logit((2.0 - lower) / (upper - lower)))

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **super().hyperparameters(),
            "components": self.components,
            "background": self.background,
        }

    def set_standardisation(
        self,
        condition_mean: np.ndarray,
        condition_std: np.ndarray,
        residual_mean: np.ndarray,
        residual_std: np.ndarray,
    ) -> None:
        r"""As :meth:`DensityModel.set_standardisation`, with one residual scale for every axis:
        the root mean square of the per-axis deviations. A scale per axis would turn a rotation
        of standard units into a shear of raw units."""
        super().set_standardisation(condition_mean, condition_std, residual_mean, residual_std)
        self.residual_std.fill_(float(self.residual_std.square().mean().sqrt()))

    def encoded_mixture(self, h: Tensor) -> tuple[Tensor, ...]:
        r"""The log-weights :math:`(B, M)` of the :math:`N` components then the background, if
        any, and in standard units the components' locations :math:`(B, N, K)`, log-scales
        :math:`(B, N, K)`, rotations :math:`(B, N, K, K)`, skews :math:`(B, N, K)` and shapes
        :math:`(B, N)`, from encoded conditions :math:`(B, F)`."""
        h = self.head(h)
        size = self.components * sum(self.sizes)
        outputs = h[:, :size].unflatten(-1, (self.components, sum(self.sizes)))
        loc, log_scale, angles, skew, shape = outputs.split(self.sizes, -1)
        lower, upper = KURTOSIS_BOUNDS
        return (
            torch.log_softmax(h[:, size:], -1),
            loc,
            0.5 * log_diagonal(2 * log_scale),
            givens_rotation(angles, self.K),
            SKEW_BOUND * torch.tanh(skew),
            lower + (upper - lower) * torch.sigmoid(shape.squeeze(-1)),
        )

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return self._log_density(*self.mixture(x), eps.unsqueeze(1)).squeeze(1)

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return self._log_density(*self.mixture(x), eps)

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        return self._log_density(*self.encoded_mixture(h), eps)

    def _log_normaliser(self, log_scale: Tensor, kurtosis: Tensor) -> Tensor:
        r"""The log of each component's constant, :math:`(...)`. The log-gamma is evaluated in
        float64, where its series does not cancel to float32's error, and rounded back."""
        K = self.K
        log_gamma_ratio = log_gamma(K / kurtosis.double()).to(kurtosis.dtype)
        return (
            torch.log(kurtosis / 2)
            + (math.lgamma(K / 2) - K / 2 * math.log(math.pi))
            - log_scale.sum(-1)
            - log_gamma_ratio
        )

    def _log_density(
        self,
        log_weight: Tensor,
        loc: Tensor,
        log_scale: Tensor,
        rotation: Tensor,
        skew: Tensor,
        kurtosis: Tensor,
        eps: Tensor,
    ) -> Tensor:
        r"""The mixture density :math:`(B, G)` at raw residuals ``eps``, each condition's own
        :math:`(B, G, K)` or a grid :math:`(G, K)` shared by all, given the :math:`B`
        conditions' parameters.

        A component's :math:`y = R^\top (z - \mu)` is linear in the standardised residual
        :math:`z`, so every component's is one product of the residuals with the rotations
        side by side, :math:`(B, K, N K)`, less :math:`R^\top \mu`; the squared norms of the
        scaled :math:`u` are a second product, with a constant 0/1 matrix :math:`(N K, N)`.
        onnxruntime runs the two products far faster than the broadcast
        :math:`(B, G, N, K, K)` product and reductions they replace.
        """
        B, N, K = loc.shape
        stacked = rotation.transpose(1, 2).reshape(B, K, N * K)
        centre = (loc.unsqueeze(-1) * rotation).sum(-2).reshape(B, 1, N * K)
        y = self.standardise(eps) @ stacked - centre
        inverse_scale = torch.exp(-log_scale).reshape(B, 1, N * K)
        skew = skew.reshape(B, 1, N * K)
        # The half-axis scales: exp(s) (1 + lambda) where y >= 0, exp(s) (1 - lambda) below.
        u = y * torch.where(y >= 0, inverse_scale / (1 + skew), inverse_scale / (1 - skew))
        # From numpy at every call, so that tracing for export sees a constant.
        sums = torch.as_tensor(np.kron(np.eye(N), np.ones((K, 1))), dtype=u.dtype)
        squared_norm = ((u * u) @ sums).clamp_min(_SQUARED_NORM_FLOOR)
        kurtosis = kurtosis.unsqueeze(1)
        log_power = 0.5 * kurtosis * torch.log(squared_norm)
        power = torch.exp(log_power.clamp(max=_LOG_POWER_CEILING))
        log_weight = log_weight.unsqueeze(1)
        terms = (
            log_weight[..., :N]
            + self._log_normaliser(log_scale, kurtosis.squeeze(1)).unsqueeze(1)
            - power
            + self.log_jacobian()
        )
        return self._mix(terms, log_weight, eps)

    @torch.no_grad()
    def sample(self, x: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        r"""``n`` raw residual samples per condition :math:`(B, n, K)` by the simulator's exact
        sampler: a component by weight; the radius :math:`\|u\| = G^{1/p}`,
        :math:`G \sim \Gamma(K / p, 1)`, with a direction uniform on the sphere; each axis'
        sign :math:`+1` with probability :math:`(1 + \lambda_k) / 2`."""
        log_weight, loc, log_scale, rotation, skew, kurtosis = self.mixture(x)
        B, N, K = loc.shape
        like = {"dtype": loc.dtype, "device": loc.device}
        u = torch.rand(B, n, 1, generator=generator, **like)
        cdf = torch.cumsum(torch.exp(log_weight), -1).unsqueeze(1)
        # Rounding can leave the last cumulative weight just below u.
        index = (u > cdf).sum(-1).clamp(max=log_weight.shape[-1] - 1)
        rows = torch.arange(B, device=loc.device).unsqueeze(1)
        chosen = index.clamp(max=N - 1)
        loc, log_scale, rotation, skew, kurtosis = (
            t[rows, chosen] for t in (loc, log_scale, rotation, skew, kurtosis)
        )
        gamma = torch._standard_gamma(K / kurtosis, generator=generator)
        radius = gamma ** (1 / kurtosis)
        z = torch.randn(B, n, K, generator=generator, **like)
        a = z.abs() * (radius / torch.linalg.vector_norm(z, dim=-1)).unsqueeze(-1)
        positive = torch.rand(B, n, K, generator=generator, **like) < (1 + skew) / 2
        sign = torch.where(positive, 1.0, -1.0).to(loc.dtype)
        y = torch.exp(log_scale) * (1 + skew * sign) * sign * a
        sample = self.unstandardise(loc + (rotation @ y.unsqueeze(-1)).squeeze(-1))
        if self.background:
            uniform = self._uniform(torch.rand(B, n, K, generator=generator, **like))
            sample = torch.where(index.unsqueeze(-1) == N, uniform, sample)
        return sample

    def params(self, x: Tensor) -> dict[str, Tensor]:
        r"""The mixture in raw units, as :class:`zoo.sim.MMSGED` takes it: component
        ``weight`` :math:`(B, N)`, ``loc`` :math:`(B, N, K)`, ``scale`` :math:`(B, N, K)`,
        ``skew`` :math:`(B, N, K)`, ``kurtosis`` (the shape :math:`p`) :math:`(B, N)`,
        ``rotation`` :math:`(B, N, K, K)` and the ``background`` weight :math:`(B,)` (zeros
        without a background). The component weights sum to one minus the background."""
        log_weight, loc, log_scale, rotation, skew, kurtosis = self.mixture(x)
        weight = torch.exp(log_weight)
        N = loc.shape[1]
        return {
            "weight": weight[:, :N],
            "loc": self.unstandardise(loc),
            "scale": torch.exp(log_scale) * self.residual_std,
            "skew": skew,
            "kurtosis": kurtosis,
            "rotation": rotation,
            "background": weight[:, N] if self.background else torch.zeros_like(weight[:, 0]),
        }
