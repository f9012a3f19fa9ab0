r"""Mixtures with an optional uniform background over the residual bounds."""

__all__ = ["BackgroundMixture", "mixture_head"]

import math

import torch
from scipy.special import ndtri
from scipy.stats import qmc
from torch import Tensor, nn

from zoo.models.base import DataSpec, DensityModel


class BackgroundMixture(DensityModel):
    r"""A mixture of :math:`N` components, optionally with a uniform background term over
    the residual bounds :math:`[b^-, b^+]`:

    .. math:: p(\epsilon \mid x) = \sum_{n=1}^N w_n(x) \, f_n(\epsilon \mid x)
        + w_{N+1}(x) \frac{[b^- \le \epsilon \le b^+]}{\prod_k (b^+_k - b^-_k)}

    which integrates to one over :math:`\mathbb{R}^K` when every :math:`f_n` does: the
    outlier term of a terrain-relative-navigation likelihood, where a false match lands
    anywhere in the search window.

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
        encoder: Whether the family encodes the condition at all.
        background: Whether to add the uniform background.
    """

    def __init__(
        self,
        spec: DataSpec,
        width: int = 128,
        depth: int = 3,
        encoder: bool = True,
        background: bool = False,
    ) -> None:
        super().__init__(spec, width, depth, encoder)
        self.background = background
        if background:
            self.register_buffer("lower_bound", torch.tensor(spec.lower, dtype=torch.float32))
            self.register_buffer("upper_bound", torch.tensor(spec.upper, dtype=torch.float32))

    def mixture(self, x: Tensor) -> tuple[Tensor, ...]:
        r"""The log-weights :math:`(B, M)` of the :math:`N` components then the background, if
        any, and the components' parameters in standard units (:meth:`encoded_mixture`)."""
        return self.encoded_mixture(self.encode(x))

    def encoded_mixture(self, h: Tensor) -> tuple[Tensor, ...]:
        r""":meth:`mixture` from encoded conditions :math:`(B, F)`."""
        raise NotImplementedError

    def _log_density(self, *parameters: Tensor) -> Tensor:
        r"""The mixture density at raw residuals, the last argument :math:`(..., K)`, from
        :meth:`mixture`'s parameters, broadcasting against their leading axes."""
        raise NotImplementedError

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return self._log_density(*self.mixture(x), eps)

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        parameters = (t.unsqueeze(1) for t in self.mixture(x))
        return self._log_density(*parameters, eps)

    def _mix(self, terms: Tensor, log_weight: Tensor, eps: Tensor) -> Tensor:
        r"""The log of the mixture from the components' weighted log densities ``terms``
        :math:`(..., N)` at residuals ``eps`` :math:`(..., K)`, with the background's."""
        N = terms.shape[-1]
        if self.background:
            inside = ((eps >= self.lower_bound) & (eps <= self.upper_bound)).all(-1)
            # The volume of the very box that decides inside, in the module's precision.
            log_volume = torch.log(self.upper_bound - self.lower_bound).sum()
            uniform = torch.where(inside, -log_volume, -math.inf)
            terms = torch.cat([terms, log_weight[..., N:] + uniform.unsqueeze(-1)], -1)
        return torch.logsumexp(terms, -1)

    def _uniform(self, v: Tensor) -> Tensor:
        r"""Background draws from uniforms ``v`` on :math:`[0, 1)`, same shape."""
        return self.lower_bound + (self.upper_bound - self.lower_bound) * v


def mixture_head(
    features: int, K: int, components: int, sizes: tuple[int, ...], background: bool
) -> nn.Linear:
    r"""The linear head of a mixture density network on ``features`` condition features: for
    each component the outputs of ``sizes``, the first :math:`K` its location, then a softmax
    logit per component and one for the background, if any. The locations' biases start at
    normal quantiles of a Halton sequence, spread over the standardised data, so that the
    components do not start alike and collapse into one.

    Raises:
        ValueError: Fewer than one component.
    """
    if components < 1:
        raise ValueError(f"a mixture needs at least one component, got {components}")
    size = components * sum(sizes)
    head = nn.Linear(features, size + components + background)
    offsets = ndtri(qmc.Halton(d=K, scramble=False).random(components + 1)[1:])
    with torch.no_grad():
        bias = head.bias[:size].view(components, -1)
        bias[:, :K] = torch.as_tensor(offsets, dtype=bias.dtype)
    return head
