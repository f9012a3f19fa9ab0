r"""What every model family shares: the data it models, raw-unit inputs and the interface.

A family is a :class:`DensityModel`: it takes conditions and residuals in the units the dataset
stores, standardises them with statistics that are part of the model (so callers never
normalise), encodes the condition with the shared encoder, and exposes the interface of
:mod:`torch.distributions`: :meth:`~DensityModel.log_prob` and :meth:`~DensityModel.sample`.
Sampling is split into :meth:`~DensityModel.noise` and :meth:`~DensityModel.sample_from_noise`
so that the randomness can be an input of an exported graph.
"""

__all__ = ["DataSpec", "DensityModel"]

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from zoo.models.encoders import make_encoder


@dataclass(frozen=True)
class DataSpec:
    r"""The shape of a dataset as a model needs it.

    Arguments:
        K: Residual dimension.
        condition_shape: Shape of one condition: ``(F,)`` for a vector, ``(H, W)`` for an image.
        lower: Lower residual bound per dimension.
        upper: Upper residual bound per dimension.
    """

    K: int
    condition_shape: tuple[int, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> "DataSpec":
        r"""The spec of a built dataset."""
        bounds = manifest["bounds"]
        return cls(
            K=manifest["K"],
            condition_shape=tuple(manifest["condition_shape"]),
            lower=tuple(bounds["lower"]),
            upper=tuple(bounds["upper"]),
        )

    @property
    def is_image(self) -> bool:
        r"""Whether conditions are images (two axes) rather than vectors."""
        return len(self.condition_shape) == 2


BLOCK_VALUES = 1 << 22
r"""Values of a block of rows that statistics of a split convert to float64 at a time (32 MB)."""


def block_rows(array: np.ndarray) -> int:
    r"""The rows of ``array`` in a block of :data:`BLOCK_VALUES` values (at least one)."""
    return max(1, BLOCK_VALUES // max(1, int(np.prod(array.shape[1:]))))


def mean_std(array: np.ndarray, pooled: bool) -> tuple[np.ndarray, np.ndarray]:
    r"""The mean and (population) standard deviation of rows ``array`` :math:`(N, ...)` per
    column, or of all its values if ``pooled``, as float64 arrays of at least one value: two
    passes in float64, a block of rows at a time."""
    step = block_rows(array)
    axes = tuple(range(array.ndim)) if pooled else 0
    count = array.size if pooled else len(array)

    def blocks() -> Iterator[np.ndarray]:
        for start in range(0, len(array), step):
            yield np.asarray(array[start : start + step], dtype=np.float64)

    mean = sum(block.sum(axis=axes) for block in blocks()) / count
    squares = sum(np.square(block - mean).sum(axis=axes) for block in blocks())
    return np.atleast_1d(mean), np.atleast_1d(np.sqrt(squares / count))


class DensityModel(nn.Module):
    r"""A conditional density :math:`p(\epsilon \mid x)` over :math:`\mathbb{R}^K`.

    Subclasses set :attr:`family`, build their head on ``self.encoder`` (``self.features``
    wide) and implement :meth:`log_prob`, :attr:`noise_layout` and :meth:`sample_from_noise`.

    Arguments:
        spec: The dataset's shape.
        width: Width of the condition encoder's output and hidden layers.
        depth: Hidden layers of the vector encoder (blocks of the image encoder).
        encoder: Whether the family encodes the condition at all (the fixed Gaussian does not).
    """

    family: ClassVar[str]
    trainable: ClassVar[bool] = True
    r"""Whether the family is fitted by gradient descent (the fixed Gaussian is fit directly)."""
    bounded: ClassVar[bool] = False
    r"""Whether the density lives on the residual bounds only: rows outside them are left out of
    training and score :math:`-\infty`."""

    def __init__(
        self, spec: DataSpec, width: int = 128, depth: int = 3, encoder: bool = True
    ) -> None:
        super().__init__()
        self.spec = spec
        self.K = spec.K
        self.width, self.depth = width, depth
        statistic_shape = (1,) if spec.is_image else spec.condition_shape
        self.register_buffer("condition_mean", torch.zeros(statistic_shape))
        self.register_buffer("condition_std", torch.ones(statistic_shape))
        self.register_buffer("residual_mean", torch.zeros(spec.K))
        self.register_buffer("residual_std", torch.ones(spec.K))
        self.encoder = make_encoder(spec.condition_shape, width, depth) if encoder else None
        self.features = width

    def hyperparameters(self) -> dict[str, Any]:
        r"""The constructor's keyword arguments other than ``spec``, for ``config.json``."""
        return {"width": self.width, "depth": self.depth}

    def set_normalisation(self, condition: np.ndarray, residual: np.ndarray) -> None:
        r"""Sets the standardisation statistics from training data (raw units), in float64
        block by block (:func:`mean_std`), never holding a float64 copy of the split."""
        self.set_standardisation(
            *mean_std(condition, pooled=self.spec.is_image), *mean_std(residual, pooled=False)
        )

    def set_standardisation(
        self,
        condition_mean: np.ndarray,
        condition_std: np.ndarray,
        residual_mean: np.ndarray,
        residual_std: np.ndarray,
    ) -> None:
        r"""Sets the standardisation from the training data's moments (raw units): per
        condition feature, or one pair for image pixels, and per residual axis. A zero
        standard deviation counts as one."""
        self.condition_mean.copy_(torch.as_tensor(condition_mean, dtype=torch.float32))
        self.condition_std.copy_(
            torch.as_tensor(np.where(condition_std > 0, condition_std, 1.0), dtype=torch.float32)
        )
        self.residual_mean.copy_(torch.as_tensor(residual_mean, dtype=torch.float32))
        self.residual_std.copy_(
            torch.as_tensor(np.where(residual_std > 0, residual_std, 1.0), dtype=torch.float32)
        )

    def encode(self, x: Tensor) -> Tensor:
        r"""Standardises raw conditions :math:`(B, *C)` and encodes them to :math:`(B, F)`."""
        return self.encoder((x - self.condition_mean) / self.condition_std)

    def standardise(self, eps: Tensor) -> Tensor:
        r"""Raw residuals :math:`(..., K)` to standard units."""
        return (eps - self.residual_mean) / self.residual_std

    def unstandardise(self, z: Tensor) -> Tensor:
        r"""Standard units back to raw residuals."""
        return z * self.residual_std + self.residual_mean

    def log_jacobian(self) -> Tensor:
        r""":math:`\log |d z / d \epsilon|` of :meth:`standardise`, to add to a standard-unit
        log density."""
        return -torch.log(self.residual_std).sum()

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        r"""Log density of raw residuals ``eps`` :math:`(B, K)` given conditions
        ``x`` :math:`(B, *C)`; returns :math:`(B,)`."""
        raise NotImplementedError

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        r"""Log density of every residual of a grid :math:`(G, K)` under every condition
        :math:`(C, *C_x)`; returns :math:`(C, G)`. Each condition is encoded once, which is what
        makes grid metrics affordable with an image encoder."""
        raise NotImplementedError

    def set_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        r"""Log density of each condition's own set of residuals: conditions :math:`(C, *C_x)`,
        residuals :math:`(C, G, K)`, returns :math:`(C, G)`. Each condition is encoded once:
        the landmarks of a frame, each against every position hypothesis of a filter."""
        return self.encoded_set_log_prob(self.encode(x), eps)

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        r""":meth:`set_log_prob` from encoded conditions :math:`(C, F)` (:meth:`encode`), so that
        an estimator that scores the same conditions several times encodes them once."""
        raise NotImplementedError

    def forward(self, x: Tensor, eps: Tensor) -> Tensor:
        r""":meth:`log_prob`, so that wrappers such as DistributedDataParallel can call it."""
        return self.log_prob(x, eps)

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""The random inputs of :meth:`sample_from_noise` in order: name, ``uniform`` on
        :math:`[0, 1)` or standard ``normal``, and columns (0 for one draw per sample,
        :math:`(B, n)`; else :math:`(B, n, \text{columns})`). Empty for a family that does not
        sample from noise."""
        return ()

    def noise(
        self, batch: int, n: int, generator: torch.Generator | None = None
    ) -> tuple[Tensor, ...]:
        r"""The random inputs that :meth:`sample_from_noise` turns into ``n`` samples per row,
        drawn in the order and shapes of :attr:`noise_layout`."""
        like = {"dtype": self.residual_std.dtype, "device": self.residual_std.device}
        draws = []
        for _, distribution, columns in self.noise_layout:
            shape = (batch, n, columns) if columns else (batch, n)
            draw = torch.rand if distribution == "uniform" else torch.randn
            draws.append(draw(*shape, generator=generator, **like))
        return tuple(draws)

    def sample_from_noise(self, x: Tensor, *noise: Tensor) -> Tensor:
        r"""Deterministic samples :math:`(B, n, K)` from conditions and :meth:`noise`."""
        raise NotImplementedError

    @torch.no_grad()
    def sample(self, x: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        r"""``n`` raw residual samples per condition, :math:`(B, n, K)`."""
        return self.sample_from_noise(x, *self.noise(len(x), n, generator))


LOG_TWO_PI = math.log(2 * math.pi)
