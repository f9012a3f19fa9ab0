r"""Generative family: a conditional normalising flow from a standard normal to the residuals."""

__all__ = [
    "COUPLINGS",
    "AffineCoupling",
    "ConditionalAffine",
    "Flow",
    "SplineCoupling",
    "coupling_mask",
]

from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from zoo.models.base import LOG_TWO_PI, DataSpec, DensityModel
from zoo.models.spline import ConditionalSpline, spline_forward, spline_inverse

# Log-scale bounds: one coupling rescales by at most e^3 (several compose); the location-scale
# layer by at most e^5 around the dataset's standard deviation, ample for heteroscedasticity.
COUPLING_BOUND = 3.0
AFFINE_BOUND = 5.0
# Half-width of the splines' interval in latent units: a standard normal leaves it with
# probability 6e-7, so the identity tails carry only the extreme tails.
SPLINE_BOUND = 5.0


def _soft_clamp(raw: Tensor, bound: float) -> Tensor:
    return bound * torch.tanh(raw / bound)


def coupling_mask(K: int, index: int) -> Tensor:
    r"""The float mask of coupling ``index`` of a stack over :math:`K \geq 2` dimensions: one
    on the dimensions it keeps, zero on those it transforms.

    Coupling :math:`i` splits the dimensions by bit :math:`\lfloor i / 2 \rfloor \bmod
    \lceil \log_2 K \rceil` of their index, keeping the zeros when :math:`i` is even and the
    ones when it is odd. Every pair of dimensions differs in some bit, so
    :math:`2 \lceil \log_2 K \rceil` couplings condition each dimension on every other, and
    each consecutive pair transforms every dimension once.
    """
    bit = index // 2 % max(1, (K - 1).bit_length())
    return torch.tensor([float((k >> bit) & 1 == index % 2) for k in range(K)])


class ConditionalAffine(nn.Module):
    r"""An element-wise :math:`y = \mu(h) + \exp(s(h)) \, z` with :math:`|s| < 5`, so that the
    flow models a heteroscedastic location and scale directly; it starts as the identity.

    Arguments:
        features: The width of the encoded condition :math:`h`.
        K: The number of dimensions.
    """

    def __init__(self, features: int, K: int) -> None:
        super().__init__()
        self.head = nn.Linear(features, 2 * K)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _shift_log_scale(self, h: Tensor) -> tuple[Tensor, Tensor]:
        shift, raw = self.head(h).chunk(2, dim=-1)
        return shift, _soft_clamp(raw, AFFINE_BOUND)

    def forward(self, z: Tensor, h: Tensor) -> Tensor:
        r"""Maps :math:`z` :math:`(*, K)` towards the data given features ``h``
        (broadcastable)."""
        shift, log_scale = self._shift_log_scale(h)
        return shift + torch.exp(log_scale) * z

    def inverse(self, y: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        r"""Maps :math:`y` towards the latent; returns it and :math:`\log |\det dz / dy|`."""
        shift, log_scale = self._shift_log_scale(h)
        log_inverse_scale = -log_scale
        return (y - shift) * torch.exp(log_inverse_scale), log_inverse_scale.sum(dim=-1)


class _Coupling(nn.Module):
    r"""The part every coupling shares: its float mask and the MLP of the kept dimensions and
    the encoded condition that gives the transform's parameters, whose last layer starts at
    zero.

    Arguments:
        mask: The mask, with shape :math:`(K,)`; see :func:`coupling_mask`.
        features: The width of the encoded condition.
        hidden: The width of the MLP's two hidden layers.
        outputs: The number of parameters the MLP gives.
    """

    def __init__(self, mask: Tensor, features: int, hidden: int, outputs: int) -> None:
        super().__init__()
        self.register_buffer("mask", mask, persistent=False)
        # The MLP's first layer on [mask * y, h], split so that h broadcasts over samples.
        self.value = nn.Linear(mask.numel(), hidden)
        self.condition = nn.Linear(features, hidden, bias=False)
        self.hyper = nn.Sequential(
            nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, outputs)
        )
        nn.init.zeros_(self.hyper[-1].weight)
        nn.init.zeros_(self.hyper[-1].bias)

    def hidden_features(self, y: Tensor, h: Tensor) -> Tensor:
        r"""The MLP's last hidden layer from the kept dimensions of ``y`` and features ``h``."""
        # The mask multiplies the weight's columns rather than y: the same products, and in an
        # exported graph a constant rather than one more operation on every call.
        x = nn.functional.linear(y, self.value.weight * self.mask, self.value.bias)
        x = x + self.condition(h)
        for index in range(len(self.hyper) - 1):
            x = self.hyper[index](x)
        return x

    def conditioner(self, y: Tensor, h: Tensor) -> Tensor:
        r"""The transform's parameters from the kept dimensions of ``y`` and features ``h``."""
        return self.hyper[-1](self.hidden_features(y, h))


class AffineCoupling(_Coupling):
    r"""A conditional affine coupling: the dimensions where the mask is one pass unchanged,
    the others are scaled by :math:`\exp(s)`, :math:`|s| < 3`, and shifted, where :math:`s`
    and the shift are an MLP of the kept dimensions and the encoded condition.

    The split multiplies the MLP's weights by the float mask (no indexing): the columns of its
    first layer, so that it sees only the kept dimensions, and the rows of its last, so that it
    moves only the others. That layer starts at zero, so the coupling starts as the identity.

    Arguments:
        mask: The mask, with shape :math:`(K,)`; see :func:`coupling_mask`.
        features: The width of the encoded condition.
        hidden: The width of the MLP's two hidden layers.

    References:
        | Density estimation using Real NVP (Dinh et al., 2017)
        | https://arxiv.org/abs/1605.08803
    """

    def __init__(self, mask: Tensor, features: int, hidden: int) -> None:
        super().__init__(mask, features, hidden, 2 * mask.numel())
        # The last layer's rows are scaled by the mask's complement, and those of the raw
        # log-scale r by 1 / 3 as well: the kept dimensions' outputs are exactly zero, so no
        # product with the mask follows, and the soft clamp's division is part of the weights.
        row_scale = torch.cat([1 - mask, (1 - mask) / COUPLING_BOUND])
        self.register_buffer("row_scale", row_scale, persistent=False)

    def _shift_squashed(self, y: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        r"""The shift and :math:`\tanh(r / 3)`, both zero on the kept dimensions."""
        last = self.hyper[-1]
        out = nn.functional.linear(
            self.hidden_features(y, h),
            last.weight * self.row_scale[:, None],
            last.bias * self.row_scale,
        )
        shift, raw = out.chunk(2, dim=-1)
        return shift, torch.tanh(raw)

    def forward(self, z: Tensor, h: Tensor) -> Tensor:
        r"""Maps :math:`z` :math:`(*, K)` towards the data given features ``h``
        (broadcastable)."""
        shift, squashed = self._shift_squashed(z, h)
        return z * torch.exp(COUPLING_BOUND * squashed) + shift

    def inverse(self, y: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        r"""Maps :math:`y` towards the latent; returns it and :math:`\log |\det dz / dy|`."""
        shift, squashed = self._shift_squashed(y, h)
        log_inverse_scale = -COUPLING_BOUND * squashed
        return (y - shift) * torch.exp(log_inverse_scale), log_inverse_scale.sum(dim=-1)


class SplineCoupling(_Coupling):
    r"""A conditional rational-quadratic coupling: the dimensions where the mask is one pass
    unchanged, the others go through monotone rational-quadratic splines on :math:`[-5, 5]`
    with identity tails, whose knots are an MLP of the kept dimensions and the encoded
    condition.

    A spline can put a sharp edge or a flat top in one step, which stacked affine couplings
    approximate only slowly, so it suits box-shaped (high-kurtosis) and multimodal residuals.
    Its MLP is :class:`AffineCoupling`'s; its last layer starts at zero: the identity.

    Arguments:
        mask: The mask, with shape :math:`(K,)`; see :func:`coupling_mask`.
        features: The width of the encoded condition.
        hidden: The width of the MLP's two hidden layers.
        bins: The number of bins of each spline.

    References:
        | Neural Spline Flows (Durkan et al., 2019)
        | https://arxiv.org/abs/1906.04032
    """

    def __init__(self, mask: Tensor, features: int, hidden: int, bins: int) -> None:
        super().__init__(mask, features, hidden, mask.numel() * (3 * bins - 1))
        self.bins = bins

    def _knots(self, y: Tensor, h: Tensor) -> list[Tensor]:
        raw = self.conditioner(y, h).unflatten(-1, (self.mask.numel(), 3 * self.bins - 1))
        return list(raw.split([self.bins, self.bins, self.bins - 1], dim=-1))

    def forward(self, z: Tensor, h: Tensor) -> Tensor:
        r"""Maps :math:`z` :math:`(*, K)` towards the data given features ``h``
        (broadcastable)."""
        y = spline_forward(z, *self._knots(z, h), SPLINE_BOUND)[0]
        return self.mask * z + (1 - self.mask) * y

    def inverse(self, y: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        r"""Maps :math:`y` towards the latent; returns it and :math:`\log |\det dz / dy|`."""
        z, log_slope = spline_inverse(y, *self._knots(y, h), SPLINE_BOUND)
        free = 1 - self.mask
        return self.mask * y + free * z, (free * log_slope).sum(dim=-1)


COUPLINGS = ("affine", "spline")
r"""The coupling layers of a flow on :math:`K \geq 2`: RealNVP's affine, or rational-quadratic."""


class Flow(DensityModel):
    r"""A conditional normalising flow on standardised residuals with a standard normal base.

    Sampling maps :math:`z \sim \mathcal{N}(0, I)` through ``transforms`` layers and then a
    :class:`ConditionalAffine`, all conditioned on the encoded condition :math:`h`:

    * :math:`K \geq 2`: coupling layers with the masks of :func:`coupling_mask`,
      :class:`AffineCoupling` (conditional RealNVP, the paper's flow) or
      :class:`SplineCoupling` (a neural spline flow);
    * :math:`K = 1`: a coupling has nothing to split, and stacked affine layers collapse to a
      conditional Gaussian, so the layers are element-wise :class:`ConditionalSpline` on
      :math:`[-5, 5]` with identity tails.

    Every layer starts as the identity, so the untrained flow is the standard normal in
    standard units. The log density is
    :math:`\log \mathcal{N}(z; 0, I) + \log |\det dz / d\epsilon|`.

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
        transforms: The number of couplings (:math:`K \geq 2`) or splines (:math:`K = 1`).
        hidden: The hidden width of each coupling's MLP (:math:`K \geq 2`).
        bins: The number of bins of each spline.
        coupling: ``"affine"`` or ``"spline"`` couplings (:math:`K \geq 2`); see
            :data:`COUPLINGS`.

    Raises:
        ValueError: An unknown coupling.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

        | Density estimation using Real NVP (Dinh et al., 2017)
        | https://arxiv.org/abs/1605.08803

        | Neural Spline Flows (Durkan et al., 2019)
        | https://arxiv.org/abs/1906.04032
    """

    family = "flow"
    trainable: ClassVar[bool] = True

    def __init__(
        self,
        spec: DataSpec,
        width: int = 128,
        depth: int = 3,
        transforms: int = 6,
        hidden: int = 128,
        bins: int = 16,
        coupling: str = "affine",
    ) -> None:
        if coupling not in COUPLINGS:
            raise ValueError(f"coupling must be one of {', '.join(COUPLINGS)}, got {coupling!r}")
        super().__init__(spec, width, depth)
        self.transforms, self.hidden, self.bins = transforms, hidden, bins
        self.coupling = coupling
        layers: list[nn.Module]
        if self.K == 1:
            layers = [
                ConditionalSpline(self.features, 1, bins, SPLINE_BOUND) for _ in range(transforms)
            ]
        elif coupling == "spline":
            layers = [
                SplineCoupling(coupling_mask(self.K, index), self.features, hidden, bins)
                for index in range(transforms)
            ]
        else:
            layers = [
                AffineCoupling(coupling_mask(self.K, index), self.features, hidden)
                for index in range(transforms)
            ]
        self.layers = nn.ModuleList([*layers, ConditionalAffine(self.features, self.K)])

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **super().hyperparameters(),
            "transforms": self.transforms,
            "hidden": self.hidden,
            "bins": self.bins,
            "coupling": self.coupling,
        }

    def latent(self, x: Tensor, eps: Tensor) -> tuple[Tensor, Tensor]:
        r"""The latent :math:`z` :math:`(B, K)` of raw residuals ``eps`` :math:`(B, K)` given
        conditions ``x`` and :math:`\log |\det dz / d\epsilon|` :math:`(B,)`."""
        return self._latent(self.encode(x), self.standardise(eps))

    def _latent(self, h: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        log_det = self.log_jacobian()
        for layer in reversed(self.layers):
            z, step = layer.inverse(z, h)
            log_det = log_det + step
        return z, log_det

    def _base_log_prob(self, z: Tensor, log_det: Tensor) -> Tensor:
        return log_det - 0.5 * (z**2).sum(dim=-1) - 0.5 * self.K * LOG_TWO_PI

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return self._base_log_prob(*self.latent(x, eps))

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        # (C, 1, F) features broadcast over the G shared residuals, as in sampling; x.shape[0]
        # rather than len(x), which would fix the number of conditions of an exported graph.
        h = self.encode(x).unsqueeze(1)
        z = self.standardise(eps).expand(x.shape[0], *eps.shape)
        return self._base_log_prob(*self._latent(h, z))

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        # (C, 1, F) features broadcast over each condition's own G residuals.
        return self._base_log_prob(*self._latent(h.unsqueeze(1), self.standardise(eps)))

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""Standard normal latents ``z`` :math:`(B, n, K)`."""
        return (("z", "normal", self.K),)

    def sample_from_noise(self, x: Tensor, z: Tensor) -> Tensor:
        r"""Raw residuals :math:`(B, n, K)` from conditions :math:`(B, *C)` and latents
        :math:`(B, n, K)`."""
        # (B, 1, F) features broadcast over each row's n samples in every layer.
        h = self.encode(x).unsqueeze(1)
        for layer in self.layers:
            z = layer(z, h)
        return self.unstandardise(z)
