r"""Mixture of multivariate skewed generalised error distributions (MM-SGED)."""

__all__ = [
    "MMSGED",
]

from collections.abc import Mapping

import numpy as np
from scipy.special import logsumexp

from .mvsged import MVSGED, _sample

# Stored weights are float32 softmax outputs, which sum to one within about 1e-7.
_WEIGHT_TOLERANCE = 1e-5
_FIELDS = ("weight", "loc", "scale", "skew", "kurtosis", "rotation")


class MMSGED:
    r"""Creates a mixture of :math:`M` MV-SGEDs (MM-SGED).

    .. math:: f(\epsilon) = \sum_{m = 1}^M w_m \, f_m(\epsilon)

    where :math:`f_m` is the :class:`MVSGED` of mode :math:`m`. A mode of weight zero is unused: it
    adds nothing to the density and is never sampled, so mixtures of different :math:`M` can share
    one array layout.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        weight: The weights :math:`w_m \geq 0`, summing to one, with shape :math:`(*, M)`.
        loc: The locations, with shape :math:`(*, M, K)`.
        scale: The scales, with shape :math:`(*, M, K)`.
        skew: The skews, with shape :math:`(*, M, K)`.
        kurtosis: The kurtoses, with shape :math:`(*, M)`.
        rotation: The rotations, with shape :math:`(*, M, K, K)`.
    """

    def __init__(
        self,
        weight: np.ndarray,
        loc: np.ndarray,
        scale: np.ndarray,
        skew: np.ndarray,
        kurtosis: np.ndarray,
        rotation: np.ndarray,
    ) -> None:
        self.component = MVSGED(loc, scale, skew, kurtosis, rotation)

        weight = np.asarray(weight, dtype=np.float64)
        if weight.ndim < 1:
            raise ValueError(f"weight must have shape (..., M), got {weight.shape}")
        ok = np.isfinite(weight) & (weight >= 0)
        if not np.all(ok):
            raise ValueError(f"weight must be finite and non-negative, got {weight[~ok][0]:.6g}")

        try:
            shape = np.broadcast_shapes(weight.shape, self.component.batch_shape)
        except ValueError:
            raise ValueError(
                f"weight of shape {weight.shape} does not broadcast against modes of batch shape "
                f"{self.component.batch_shape}"
            ) from None

        total = np.sum(weight, axis=-1)
        error = np.abs(total - 1).max(initial=0.0)
        if error > _WEIGHT_TOLERANCE:
            raise ValueError(f"weight must sum to 1 along the last axis, sums off by {error:.3g}")

        self.weight = np.broadcast_to(weight, shape)

    @classmethod
    def from_truth(cls, truth: Mapping[str, np.ndarray]) -> "MMSGED":
        r"""Creates the mixture of a shard's ground truth.

        Arguments:
            truth: The arrays :py:`weight`, :py:`loc`, :py:`scale`, :py:`skew`, :py:`kurtosis` and
                :py:`rotation`, as stored (float32); other keys, such as :py:`log_prob`, are
                ignored.
        """

        missing = [name for name in _FIELDS if name not in truth]
        if missing:
            raise ValueError(f"truth lacks {', '.join(map(repr, missing))}")

        return cls(**{name: np.asarray(truth[name], dtype=np.float64) for name in _FIELDS})

    def truth(self) -> dict[str, np.ndarray]:
        r"""Returns the parameters in float32, the layout of a shard's ground truth."""

        shape = self.weight.shape
        c = self.component

        return {
            "weight": self.weight.astype(np.float32),
            "loc": np.broadcast_to(c.loc, (*shape, self.K)).astype(np.float32),
            "scale": np.broadcast_to(c.scale, (*shape, self.K)).astype(np.float32),
            "skew": np.broadcast_to(c.skew, (*shape, self.K)).astype(np.float32),
            "kurtosis": np.broadcast_to(c.kurtosis, shape).astype(np.float32),
            "rotation": np.broadcast_to(c.rotation, (*shape, self.K, self.K)).astype(np.float32),
        }

    @property
    def K(self) -> int:
        r"""The event dimension :math:`K`."""

        return self.component.K

    @property
    def M(self) -> int:
        r"""The number of modes :math:`M`."""

        return self.weight.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        r"""The batch shape :math:`(*)`."""

        return self.weight.shape[:-1]

    def log_prob(self, eps: np.ndarray) -> np.ndarray:
        r"""Returns the log-density :math:`\log f(\epsilon)`.

        Arguments:
            eps: The residuals :math:`\epsilon`, with shape :math:`(*, K)`, broadcasting against
                the batch shape.

        Returns:
            The log-densities in float64, with the broadcast shape :math:`(*)`.
        """

        eps = np.asarray(eps, dtype=np.float64)
        if eps.ndim < 1 or eps.shape[-1] != self.K:
            raise ValueError(f"eps must have shape (..., {self.K}), got {eps.shape}")

        log_f = self.component.log_prob(eps[..., None, :])
        log_f, weight = np.broadcast_arrays(log_f, self.weight)

        return logsumexp(log_f, b=weight, axis=-1)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        r"""Draws one exact sample per batch element: a mode by weight, then a sample of it.

        Arguments:
            rng: The random generator.

        Returns:
            The samples in float64, with shape :math:`(*, K)`.
        """

        cdf = np.cumsum(self.weight, axis=-1)
        # Dividing by the total makes the last cdf exactly one, so rounding can never pick a
        # trailing mode of weight zero.
        cdf = cdf / cdf[..., -1:]
        index = np.sum(cdf <= rng.random(self.batch_shape)[..., None], axis=-1)

        shape, axis, c = self.weight.shape, len(self.batch_shape), self.component

        def pick(x: np.ndarray, event: tuple[int, ...]) -> np.ndarray:
            x = np.broadcast_to(x, (*shape, *event))
            i = np.expand_dims(index, tuple(range(axis, axis + 1 + len(event))))
            return np.take_along_axis(x, i, axis=axis).squeeze(axis)

        return _sample(
            rng,
            pick(c.loc, (self.K,)),
            pick(c.scale, (self.K,)),
            pick(c.skew, (self.K,)),
            pick(c.kurtosis, ()),
            pick(c.rotation, (self.K, self.K)),
        )
