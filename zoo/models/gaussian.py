r"""Conditional multivariate Gaussian with an LDL covariance."""

__all__ = ["Gaussian"]

import torch
from torch import Tensor, nn

from zoo.models.base import DataSpec, DensityModel
from zoo.models.ldl import (
    ldl_covariance,
    ldl_log_prob,
    ldl_sample,
    ldl_scale,
    log_diagonal,
    unit_lower,
)


class Gaussian(DensityModel):
    r"""A Gaussian :math:`\mathcal{N}(\epsilon; \mu(x), L(x) D(x) L(x)^\top)`.

    A linear head on the condition features predicts, in standard residual units, the mean, the
    strictly-lower entries of :math:`L` and :math:`\log D` (softly bounded by
    :func:`~zoo.models.ldl.log_diagonal`): :math:`K(K+3)/2` outputs.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Multivariate Uncertainty in Deep Learning (Russell & Reale, 2021)
        | https://arxiv.org/abs/1910.14215

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
    """

    family = "gaussian"

    def __init__(self, spec: DataSpec, width: int = 128, depth: int = 3) -> None:
        super().__init__(spec, width, depth)
        self.sizes = (self.K, self.K * (self.K - 1) // 2, self.K)
        self.head = nn.Linear(self.features, sum(self.sizes))

    def gaussian(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r"""The mean :math:`(B, K)`, ``lower_raw`` :math:`(B, K(K-1)/2)` and ``log_d``
        :math:`(B, K)` in standard units."""
        return self._gaussian(self.encode(x))

    def _gaussian(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean, lower_raw, log_d = self.head(h).split(self.sizes, -1)
        return mean, lower_raw, log_diagonal(log_d)

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return ldl_log_prob(self.standardise(eps), *self.gaussian(x)) + self.log_jacobian()

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        parameters = (t.unsqueeze(1) for t in self.gaussian(x))
        return ldl_log_prob(self.standardise(eps), *parameters) + self.log_jacobian()

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        parameters = (t.unsqueeze(1) for t in self._gaussian(h))
        return ldl_log_prob(self.standardise(eps), *parameters) + self.log_jacobian()

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""Standard normal ``z`` :math:`(B, n, K)`."""
        return (("z", "normal", self.K),)

    def sample_from_noise(self, x: Tensor, z: Tensor) -> Tensor:
        mean, lower_raw, log_d = (p.unsqueeze(1) for p in self.gaussian(x))
        return self.unstandardise(ldl_sample(mean, lower_raw, log_d, z))

    def params(self, x: Tensor) -> dict[str, Tensor]:
        r"""The Gaussian in raw units, as a one-component mixture: ``weight`` :math:`(B, 1)`,
        ``mean`` :math:`(B, 1, K)`, ``covariance``, ``lower`` (:math:`L`) :math:`(B, 1, K, K)`,
        ``diagonal`` (:math:`d`) :math:`(B, 1, K)` and ``background`` :math:`(B,)` zeros."""
        mean, lower_raw, log_d = (p.unsqueeze(1) for p in self.gaussian(x))
        lower_raw, log_d = ldl_scale(lower_raw, log_d, self.residual_std)
        return {
            "weight": torch.ones_like(mean[..., 0]),
            "mean": self.unstandardise(mean),
            "covariance": ldl_covariance(lower_raw, log_d),
            "lower": unit_lower(lower_raw, self.K),
            "diagonal": torch.exp(log_d),
            "background": torch.zeros_like(mean[:, 0, 0]),
        }
