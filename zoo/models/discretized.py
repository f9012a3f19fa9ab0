r"""Discretized family: a categorical distribution over a grid of bins on the bounded domain."""

__all__ = [
    "DEFAULT_BINS",
    "Discretized",
    "UpsamplingDecoder",
]

import math
from itertools import pairwise
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from zoo.models.base import DataSpec, DensityModel

DEFAULT_BINS = {1: 128, 2: 64, 3: 24}
r"""Bins per dimension by :math:`K`: narrow bins where they are cheap, and at most about
:math:`10^4` bins in all (4,096 at :math:`K = 2`, 13,824 at :math:`K = 3`), since every bin is
a logit and the decoder's last activations grow with their number."""

# Channels of the grid just below full resolution, doubling towards the coarse grid up to the
# maximum; the last sub-pixel convolution gives one channel, the logits.
_FINE_CHANNELS = 8
_COARSE_CHANNELS = 64


def pixel_shuffle(x: Tensor, K: int) -> Tensor:
    r"""Rearranges :math:`(B, C 2^K, S_1, \dots, S_K)` into :math:`(B, C, 2 S_1, \dots, 2 S_K)`:
    the :math:`K`-dimensional form of :class:`torch.nn.PixelShuffle` with factor 2."""
    if K == 2:
        # The same rearrangement; it exports as one ONNX DepthToSpace, which onnxruntime runs
        # faster than the reshape-permute-reshape below.
        return nn.functional.pixel_shuffle(x, 2)
    batch, channels, *size = x.shape
    x = x.reshape(batch, channels // 2**K, *(2,) * K, *size)
    order = [0, 1, *(axis for k in range(K) for axis in (2 + K + k, 2 + k))]
    return x.permute(*order).reshape(batch, channels // 2**K, *(2 * s for s in size))


class UpsamplingDecoder(nn.Module):
    r"""A decoder from features :math:`(B, F)` to logits :math:`(B, N, \dots, N)` on a
    :math:`K`-dimensional grid, :math:`K \leq 3`.

    A linear layer fills a coarse grid of :math:`\lceil N / 2^m \rceil` cells per dimension,
    where :math:`m = \max(0, \lfloor \log_2 (N / 4) \rfloor)`; :math:`m` sub-pixel
    convolutions (a size-3 convolution to :math:`2^K` times the channels, then
    :func:`pixel_shuffle`) each double the resolution, the last one to a single channel of
    logits, cropped to :math:`N` cells per dimension. The convolutions give the density the
    smoothness prior the paper relies on; convolving below full resolution and shuffling up is
    about 7x faster on a CPU than nearest upsampling followed by convolution.

    Arguments:
        features: The width of the encoded condition.
        K: The number of grid dimensions, 1 to 3.
        bins: The number of bins :math:`N` per dimension.

    References:
        | Real-Time Single Image and Video Super-Resolution Using an Efficient Sub-Pixel
        | Convolutional Neural Network (Shi et al., 2016) https://arxiv.org/abs/1609.05158
    """

    def __init__(self, features: int, K: int, bins: int) -> None:
        super().__init__()
        self.K, self.bins = K, bins
        doublings = max(0, (bins // 4).bit_length() - 1)
        coarse = math.ceil(bins / 2**doublings)
        channels = [
            min(_COARSE_CHANNELS, _FINE_CHANNELS * 2 ** (doublings - 1 - i))
            for i in range(doublings)
        ] + [1]
        conv = (nn.Conv1d, nn.Conv2d, nn.Conv3d)[K - 1]
        self.coarse = (channels[0], *(coarse,) * K)
        self.linear = nn.Linear(features, math.prod(self.coarse))
        self.convolutions = nn.ModuleList(
            conv(c_in, c_out * 2**K, 3, padding=1) for c_in, c_out in pairwise(channels)
        )
        self.last = conv(channels[-1], 1, 3, padding=1) if doublings == 0 else None

    def forward(self, h: Tensor) -> Tensor:
        x = nn.functional.silu(self.linear(h)).unflatten(-1, self.coarse)
        if self.K == 2 and self.training:
            # The same values: the 2-D convolutions train about a third faster on channels-last
            # activations, most of it in their backward pass, but run slower at batch 1.
            x = x.contiguous(memory_format=torch.channels_last)
        for index, convolution in enumerate(self.convolutions):
            x = pixel_shuffle(convolution(x), self.K)
            if index < len(self.convolutions) - 1:
                x = nn.functional.silu(x)
        if self.last is not None:
            x = self.last(x)
        return x[(slice(None), 0, *(slice(0, self.bins),) * self.K)]


class Discretized(DensityModel):
    r"""A categorical distribution :math:`P_m(x)` over the :math:`M = N^K` bins of the
    residual bounds, :math:`K \leq 3`, from an :class:`UpsamplingDecoder`.

    Residuals stay in raw units. Dimension :math:`k` has :math:`N` bins of width
    :math:`w_k = (b^+_k - b^-_k) / N`; a residual inside the bounds falls in bin
    :math:`n_k = \min(\lfloor (\epsilon_k - b^-_k) / w_k \rfloor, N - 1)` (so the upper bound
    belongs to the last bin), and in the row-major bin :math:`m = \sum_k n_k N^{K - 1 - k}`.
    The density is :math:`P_m / \prod_k w_k` inside the bounds and zero outside, so its
    negative log-likelihood compares with the other families'.

    Arguments:
        spec: The dataset's shape; its bounds are the grid's.
        width: Width of the condition encoder.
        depth: Depth of the condition encoder.
        bins: The number of bins per dimension :math:`N`; by default
            :data:`DEFAULT_BINS` of :math:`K`.

    Raises:
        ValueError: :math:`K > 3`, fewer than one bin, or bounds with :math:`b^+ \leq b^-`.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    """

    family = "discretized"
    trainable: ClassVar[bool] = True
    bounded: ClassVar[bool] = True

    def __init__(
        self, spec: DataSpec, width: int = 128, depth: int = 3, bins: int | None = None
    ) -> None:
        if spec.K > 3:
            raise ValueError(
                f"the discretized family supports K ≤ 3 (its N^K bins grow exponentially "
                f"with K), got K = {spec.K}; use the gmm or flow family"
            )
        bins = DEFAULT_BINS[spec.K] if bins is None else bins
        if bins < 1:
            raise ValueError(f"the discretized family needs at least one bin, got {bins}")
        lower = torch.tensor(spec.lower, dtype=torch.float32)
        upper = torch.tensor(spec.upper, dtype=torch.float32)
        if not bool((upper > lower).all()):
            raise ValueError(f"bounds need upper > lower, got {spec.lower} and {spec.upper}")
        super().__init__(spec, width, depth)
        self.bins = bins
        # Derived from the spec, so they are not saved with the weights.
        self.register_buffer("lower", lower, persistent=False)
        self.register_buffer("upper", upper, persistent=False)
        self.register_buffer("bin_width", (upper - lower) / bins, persistent=False)
        strides = torch.tensor([float(bins ** (self.K - 1 - k)) for k in range(self.K)])
        self.register_buffer("strides", strides, persistent=False)
        self.decoder = UpsamplingDecoder(self.features, self.K, bins)
        # What encode gives: every bin's log probability, all the work a condition takes.
        self.features = bins**self.K

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "bins": self.bins}

    def encode(self, x: Tensor) -> Tensor:
        r"""The log bin probabilities :math:`(B, N^K)`, row-major, of conditions
        :math:`(B, *C)`: encoder and decoder, so that scoring residuals is a look-up."""
        return torch.log_softmax(self.decoder(super().encode(x)).flatten(1), dim=-1)

    def bin_probs(self, x: Tensor) -> Tensor:
        r"""The bin probabilities :math:`(B, N, \dots, N)` given conditions :math:`(B, *C)`."""
        logits = self.decoder(super().encode(x))
        return torch.softmax(logits.flatten(1), dim=-1).view_as(logits)

    def bin_index(self, eps: Tensor) -> Tensor:
        r"""The row-major bin :math:`m` :math:`(B,)` of raw residuals :math:`(B, K)`, each
        :math:`n_k` clipped into the grid."""
        # Floor arithmetic on uniform bins: exports exactly, unlike searchsorted or bucketize.
        n = torch.floor((eps - self.lower) / self.bin_width).clamp(0, self.bins - 1)
        return (n * self.strides).sum(dim=-1).long()

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        log_p = self.encode(x).gather(-1, self.bin_index(eps).unsqueeze(-1)).squeeze(-1)
        inside = ((eps >= self.lower) & (eps <= self.upper)).all(dim=-1)
        return torch.where(inside, log_p - torch.log(self.bin_width).sum(), -torch.inf)

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        log_p = self.encode(x)[:, self.bin_index(eps)]
        inside = ((eps >= self.lower) & (eps <= self.upper)).all(dim=-1)
        return torch.where(inside, log_p - torch.log(self.bin_width).sum(), -torch.inf)

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        log_p = h.gather(-1, self.bin_index(eps))
        inside = ((eps >= self.lower) & (eps <= self.upper)).all(dim=-1)
        return torch.where(inside, log_p - torch.log(self.bin_width).sum(), -torch.inf)

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""Uniform ``u`` :math:`(B, n)` choosing the bin and uniform ``v`` :math:`(B, n, K)`
        placing the sample within it."""
        return (("u", "uniform", 0), ("v", "uniform", self.K))

    def sample_from_noise(self, x: Tensor, u: Tensor, v: Tensor) -> Tensor:
        r"""Raw residuals :math:`(B, n, K)`: the bin at which the cumulative probability, in
        row-major order, first reaches ``u``, and the point ``v`` of that bin.

        The bin is found one dimension at a time, by counting the cumulative probabilities of
        the slice chosen so far that ``u`` exceeds: the bin of a flat compare-and-count over
        all :math:`N^K` bins, in :math:`O(K N)` memory per sample instead of :math:`O(N^K)`.
        """
        # Cumulative sums in float64: in float32 over thousands of bins their rounding
        # reaches 1e-4 and differs between runtimes, which then pick neighbouring bins.
        probs, N = self.bin_probs(x).double(), self.bins
        u = u.double()
        prefix = torch.zeros_like(u, dtype=torch.long)  # the row-major bin of n_1 .. n_k
        below = torch.zeros_like(u)  # the probability of all bins before that slice
        picks = []
        for k in range(self.K):
            # Marginal over the dimensions after k, as rows of N for each prefix.
            marginal = probs.reshape(-1, N**k, N, N ** (self.K - 1 - k)).sum(dim=-1)
            row = marginal.gather(1, prefix.unsqueeze(-1).expand(-1, -1, N))
            cdf = below.unsqueeze(-1) + torch.cumsum(row, dim=-1)
            pick = (u.unsqueeze(-1) > cdf).sum(dim=-1).clamp(max=N - 1)
            below = (cdf - row).gather(-1, pick.unsqueeze(-1)).squeeze(-1)
            prefix = prefix * N + pick
            picks.append(pick)
        return self.lower + (torch.stack(picks, dim=-1).to(v.dtype) + v) * self.bin_width
