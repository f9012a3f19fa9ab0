r"""Conditional monotone rational-quadratic splines with identity tails."""

__all__ = [
    "ConditionalSpline",
    "spline_forward",
    "spline_inverse",
]

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Floors on a bin's share of the interval and on a knot's slope: no bin collapses and the map
# stays strictly increasing, so its inverse and log-derivative stay finite.
_MIN_BIN = 1e-3
_MIN_DERIVATIVE = 1e-3
# Shifts the softplus so that a raw derivative of zero is a slope of exactly one.
_UNIT_SLOPE = math.log(math.expm1(1 - _MIN_DERIVATIVE))


def _knots(
    widths: Tensor, heights: Tensor, derivatives: Tensor, bound: float, shape: torch.Size
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Knot abscissae, ordinates and slopes, each :math:`(*, N + 1)` broadcast to ``shape``."""

    def positions(raw: Tensor) -> Tensor:
        share = _MIN_BIN + (1 - _MIN_BIN * raw.shape[-1]) * torch.softmax(raw, dim=-1)
        inner = bound * (2 * torch.cumsum(share, dim=-1)[..., :-1] - 1)
        edge = torch.full_like(inner[..., :1], bound)
        return torch.cat([-edge, inner, edge], dim=-1)

    # The end slopes are one, so the spline joins its identity tails with a continuous slope.
    slopes = _MIN_DERIVATIVE + F.softplus(derivatives + _UNIT_SLOPE)
    one = torch.ones_like(slopes[..., :1])
    slopes = torch.cat([one, slopes, one], dim=-1)
    size = (*shape, widths.shape[-1] + 1)
    return positions(widths).expand(size), positions(heights).expand(size), slopes.expand(size)


def _bin(value: Tensor, knots: Tensor) -> tuple[Tensor, Tensor]:
    r"""Indices :math:`(*, 1)` of the bin holding each value and of its right knot, counting the
    inner knots at or below the value (no ``searchsorted``, which does not export)."""
    index = (value[..., None] >= knots[..., 1:-1]).sum(dim=-1, keepdim=True)
    return index, index + 1


def _segment(value: Tensor, knots: Tensor, *tables: Tensor) -> tuple[Tensor, ...]:
    r"""Left and right entries of every table at the bin of ``value`` along ``knots``."""
    left, right = _bin(value, knots)
    return tuple(t.gather(-1, i).squeeze(-1) for t in tables for i in (left, right))


def _log_slope(xi: Tensor, s: Tensor, d0: Tensor, d1: Tensor) -> Tensor:
    r"""Log-derivative of the rational-quadratic segment at relative position ``xi``."""
    mix = xi * (1 - xi)
    numerator = s**2 * (d1 * xi**2 + 2 * s * mix + d0 * (1 - xi) ** 2)
    return torch.log(numerator) - 2 * torch.log(s + (d0 + d1 - 2 * s) * mix)


def spline_forward(
    x: Tensor, widths: Tensor, heights: Tensor, derivatives: Tensor, bound: float
) -> tuple[Tensor, Tensor]:
    r"""Applies an element-wise monotone rational-quadratic spline on :math:`[-B, B]`, the
    identity outside it.

    Arguments:
        x: The inputs, with shape :math:`(*)`.
        widths: The unconstrained bin widths, :math:`(*, N)` or broadcastable to it.
        heights: The unconstrained bin heights, likewise :math:`(*, N)`.
        derivatives: The unconstrained inner knot slopes, likewise :math:`(*, N - 1)`.
        bound: The interval's half-width :math:`B`.

    Returns:
        The outputs :math:`y` and :math:`\log |dy / dx|`, both with shape :math:`(*)`.

    References:
        | Neural Spline Flows (Durkan et al., 2019)
        | https://arxiv.org/abs/1906.04032
    """
    knots_x, knots_y, slopes = _knots(widths, heights, derivatives, bound, x.shape)
    inside = (x >= -bound) & (x <= bound)
    # Clamped so that the branch torch.where discards stays finite, and so do its gradients.
    value = x.clamp(-bound, bound)
    x0, x1, y0, y1, d0, d1 = _segment(value, knots_x, knots_x, knots_y, slopes)
    w, h = x1 - x0, y1 - y0
    s = h / w
    xi = (value - x0) / w
    mix = xi * (1 - xi)
    y = y0 + h * (s * xi**2 + d0 * mix) / (s + (d0 + d1 - 2 * s) * mix)
    log_slope = _log_slope(xi, s, d0, d1)
    return torch.where(inside, y, x), torch.where(inside, log_slope, torch.zeros_like(x))


def spline_inverse(
    y: Tensor, widths: Tensor, heights: Tensor, derivatives: Tensor, bound: float
) -> tuple[Tensor, Tensor]:
    r"""Inverts :func:`spline_forward` in closed form: in its bin, the relative position is the
    stable root of a quadratic.

    Arguments:
        y: The outputs of the spline, with shape :math:`(*)`.
        widths: As in :func:`spline_forward`.
        heights: As in :func:`spline_forward`.
        derivatives: As in :func:`spline_forward`.
        bound: As in :func:`spline_forward`.

    Returns:
        The inputs :math:`x` and :math:`\log |dx / dy|`, both with shape :math:`(*)`.

    References:
        | Neural Spline Flows (Durkan et al., 2019)
        | https://arxiv.org/abs/1906.04032
    """
    knots_x, knots_y, slopes = _knots(widths, heights, derivatives, bound, y.shape)
    inside = (y >= -bound) & (y <= bound)
    value = y.clamp(-bound, bound)
    y0, y1, x0, x1, d0, d1 = _segment(value, knots_y, knots_y, knots_x, slopes)
    w, h = x1 - x0, y1 - y0
    s = h / w
    rise = value - y0
    curvature = d0 + d1 - 2 * s
    a = h * (s - d0) + rise * curvature
    b = h * d0 - rise * curvature
    c = -s * rise
    # This form of the root avoids the cancellation of -b + sqrt(b^2 - 4ac) when a is small.
    xi = 2 * c / (-b - torch.sqrt((b**2 - 4 * a * c).clamp(min=0)))
    xi = xi.clamp(0, 1)
    x = x0 + xi * w
    log_slope = -_log_slope(xi, s, d0, d1)
    return torch.where(inside, x, y), torch.where(inside, log_slope, torch.zeros_like(y))


class ConditionalSpline(nn.Module):
    r"""An element-wise monotone rational-quadratic spline whose knots are a linear function of
    the encoded condition.

    The head starts at zero, which is the identity map: equal bins and unit slopes.

    Arguments:
        features: The width of the encoded condition.
        K: The number of dimensions, each with its own spline.
        bins: The number of bins :math:`N` on :math:`[-B, B]`.
        bound: The interval's half-width :math:`B`.

    References:
        | Neural Spline Flows (Durkan et al., 2019)
        | https://arxiv.org/abs/1906.04032
    """

    def __init__(self, features: int, K: int, bins: int, bound: float) -> None:
        super().__init__()
        self.K, self.bins, self.bound = K, bins, bound
        self.head = nn.Linear(features, K * (3 * bins - 1))
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _knots(self, h: Tensor) -> list[Tensor]:
        raw = self.head(h).unflatten(-1, (self.K, 3 * self.bins - 1))
        return list(raw.split([self.bins, self.bins, self.bins - 1], dim=-1))

    def forward(self, z: Tensor, h: Tensor) -> Tensor:
        r"""Maps :math:`z` :math:`(*, K)` towards the data given features ``h`` :math:`(*, F)`
        (broadcastable, e.g. :math:`(B, 1, F)` against :math:`(B, n, K)`)."""
        return spline_forward(z, *self._knots(h), self.bound)[0]

    def inverse(self, y: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        r"""Maps :math:`y` :math:`(*, K)` towards the latent; returns it and
        :math:`\log |\det dz / dy|` :math:`(*)`."""
        z, log_slope = spline_inverse(y, *self._knots(h), self.bound)
        return z, log_slope.sum(dim=-1)
