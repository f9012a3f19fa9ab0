r"""Ranges of the simulated MM-SGED parameters."""

__all__ = [
    "DEFAULT_BOUNDS",
    "DEFAULT_RANGES",
    "SGEDRanges",
]

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

DEFAULT_BOUNDS: tuple[float, float] = (-4.0, 4.0)
r"""The default residual bounds :math:`[b^-, b^+]` of every dimension."""


@dataclass(frozen=True)
class SGEDRanges:
    r"""Ranges :math:`(low, high)` from which the simulator draws MM-SGED parameters.

    The defaults exercise every property the paper varies: heteroscedasticity (scales over a
    factor eight), skew, kurtosis from Laplace tails (:math:`p = 1`) to a nearly flat top
    (:math:`p = 8`), correlation (generators over a full turn) and multimodality with offset
    modes. Kurtosis stops at :math:`p = 1` because below it the marginals widen quickly with
    :math:`K`: with :math:`p \geq 0.8`, 3% of the parameter-conditioned source's 6-D residuals
    fall outside :data:`DEFAULT_BOUNDS`; with :math:`p \geq 1`, 0.6%.

    Each source draws a parameter uniformly over its range, or over the range of its
    unconstrained transform (log-scale, log-kurtosis and, in the scalar source, atanh skew).

    Arguments:
        loc: The range of each location :math:`\mu_k`.
        scale: The range of each scale :math:`s_k > 0`.
        skew: The range of each skew :math:`\lambda_k \in (-1, 1)`.
        kurtosis: The range of the kurtosis :math:`p > 0`.
        rotation: The range of each rotation generator entry.
        weight_logit: The range of each mode's weight logit.
    """

    loc: tuple[float, float] = (-2.0, 2.0)
    scale: tuple[float, float] = (0.1, 0.8)
    skew: tuple[float, float] = (-0.7, 0.7)
    kurtosis: tuple[float, float] = (1.0, 8.0)
    rotation: tuple[float, float] = (-math.pi, math.pi)
    weight_logit: tuple[float, float] = (-2.0, 2.0)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            try:
                low, high = map(float, value)
            except (TypeError, ValueError):
                raise ValueError(
                    f"{field.name} must be a pair (low, high) of numbers, got {value!r}"
                ) from None
            if not (math.isfinite(low) and math.isfinite(high)) or low > high:
                raise ValueError(f"{field.name} must satisfy low <= high, got ({low}, {high})")
            # A recipe gives lists; store a hashable pair of floats.
            object.__setattr__(self, field.name, (low, high))

        if self.scale[0] <= 0:
            raise ValueError(f"scale must be positive, got low = {self.scale[0]}")
        if not (-1 < self.skew[0] and self.skew[1] < 1):
            raise ValueError(f"skew must lie in (-1, 1), got {self.skew}")
        if self.kurtosis[0] <= 0:
            raise ValueError(f"kurtosis must be positive, got low = {self.kurtosis[0]}")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], base: "SGEDRanges | None" = None) -> "SGEDRanges":
        r"""Creates ranges from a mapping, such as a recipe's table.

        Arguments:
            d: A mapping from field names to :math:`(low, high)` pairs.
            base: The ranges of the fields that :py:`d` leaves out, such as a source's defaults
                (:data:`IMAGE_RANGES` for the image source). If :py:`None`, :data:`DEFAULT_RANGES`.
        """

        names = [field.name for field in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(
                f"unknown simulator field {', '.join(map(repr, unknown))} "
                f"(expected one of {', '.join(names)})"
            )

        return dataclasses.replace(DEFAULT_RANGES if base is None else base, **d)


DEFAULT_RANGES = SGEDRanges()
r"""The default ranges of the scalar- and parameter-conditioned sources."""
