r"""How far conditions lie outside the training data: summary features and their range.

A density is learned where the training conditions were; beyond them it is a guess, and a
condition far outside (``1e30``, an image of another scale) can turn into a confident density
or :math:`-\infty` without a word. An export records the range of the training conditions'
summary features, and :class:`ConditionRange` scores new conditions against it:

- vector conditions :math:`(B, C)`: each feature itself;
- images :math:`(B, H, W)`: each image's mean, standard deviation, minimum and maximum over
  its pixels, which a change of scale, offset or contrast moves.

The score of a condition is how far its farthest feature lies beyond the training range, in
widths of that feature's training range (0 inside the range); it is flagged beyond
:data:`MARGIN`. Widths rather than standard deviations: a held-out condition of the training
distribution passes a sample's extremes now and then, by a small fraction of the range but by
a good part of a deviation where a feature's extremes are rare (an image's maximum). numpy
only: the runtime imports it.
"""

__all__ = ["IMAGE_FEATURES", "MARGIN", "ConditionRange", "summary_features"]

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

IMAGE_FEATURES = ("mean", "std", "min", "max")
r"""The summary features of an image condition, over its pixels."""

_UNIT_ROUNDOFF = 2.0**-24
r"""float32's unit roundoff."""
_FEW = 64
r"""Up to this many values, vector conditions are compared on Python floats."""

MARGIN = 0.25
r"""Widths of a feature's training range beyond it before a condition is flagged: held-out
conditions of the training distribution fall just outside a sample's extremes now and then,
and should not be flagged for it."""


def summary_features(x: np.ndarray, image: bool) -> np.ndarray:
    r"""The summary features :math:`(B, F)` float64 of conditions :math:`(B, *C)`: the
    conditions flattened, or per image :data:`IMAGE_FEATURES`."""
    x = np.asarray(x)
    if not x.size:
        return np.zeros((len(x), len(IMAGE_FEATURES) if image else int(np.prod(x.shape[1:]))))
    if not image:
        return x.reshape(len(x), -1).astype(np.float64)
    # In float64, whose squares of float32 pixels cannot overflow.
    pixels = x.reshape(len(x), -1).astype(np.float64)
    # Sums as dot products, into a preallocated array: a batch-1 call in an estimator's loop
    # pays microseconds for them, against tens for numpy's reductions along an axis.
    ones = np.ones(pixels.shape[1], dtype=pixels.dtype)
    features = np.empty((len(pixels), len(IMAGE_FEATURES)))
    features[:, 0] = pixels @ ones
    features[:, 1] = (pixels * pixels) @ ones
    features[:, :2] /= pixels.shape[1]
    features[:, 1] = np.sqrt(np.maximum(features[:, 1] - features[:, 0] ** 2, 0.0))
    features[:, 2], features[:, 3] = pixels.min(1), pixels.max(1)
    return features


@dataclass(frozen=True)
class ConditionRange:
    r"""The range of the training conditions' summary features.

    Arguments:
        image: Whether the conditions are images (summarised per image).
        names: The features' names.
        lower: Their training minima.
        upper: Their training maxima.
        std: Their training standard deviations.
        rows: The training conditions summarised.
    """

    image: bool
    names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    std: tuple[float, ...]
    rows: int

    @classmethod
    def from_batches(cls, batches: Iterable[np.ndarray], image: bool) -> "ConditionRange":
        r"""The range of conditions given batch by batch, holding one batch at a time.

        Raises:
            ValueError: No conditions.
        """
        rows, total, squares = 0, 0.0, 0.0
        lower = upper = None
        for batch in batches:
            features = summary_features(batch, image)
            if not len(features):
                continue
            rows += len(features)
            total = total + features.sum(0)
            squares = squares + (features**2).sum(0)
            low, high = features.min(0), features.max(0)
            lower = low if lower is None else np.minimum(lower, low)
            upper = high if upper is None else np.maximum(upper, high)
        if lower is None or upper is None:
            raise ValueError("no conditions to take the range of")
        mean = total / rows
        std = np.sqrt(np.maximum(squares / rows - mean**2, 0.0))
        names = IMAGE_FEATURES if image else tuple(f"x{i}" for i in range(len(lower)))
        return cls(image, names, *(tuple(map(float, v)) for v in (lower, upper, std)), rows)

    @classmethod
    def from_json(cls, value: dict[str, Any]) -> "ConditionRange":
        r"""The range as :meth:`to_json` wrote it."""
        return cls(
            bool(value["image"]),
            tuple(value["names"]),
            *(tuple(float(v) for v in value[key]) for key in ("lower", "upper", "std")),
            int(value["rows"]),
        )

    def to_json(self) -> dict[str, Any]:
        r"""The range as a JSON object."""
        return {**asdict(self), "margin": MARGIN}

    def excess(self, x: np.ndarray) -> np.ndarray:
        r"""How far each condition :math:`(B, *C)` lies outside the range :math:`(B,)`: the
        largest excess of a feature beyond it, in widths of that feature's training range
        (in units of its value's size where it never varied); 0 inside,
        :math:`+\infty` for a condition with a non-finite feature."""
        features = summary_features(x, self.image)
        beyond = np.maximum(self._lower - features, features - self._upper) / self._scale
        # NaN features (of an infinite pixel, say) compare false with everything.
        beyond[~np.isfinite(features)] = np.inf
        return np.maximum(beyond.max(axis=1), 0.0)

    def surely_inside(self, x: np.ndarray) -> bool:
        r"""Whether every condition of ``x`` :math:`(B, *C)`, float32, is certainly not
        flagged: a conservative test at a fraction of :meth:`excess`'s cost, for the
        estimator's loop. It is never true where :meth:`excess` exceeds :data:`MARGIN` or a
        value is not finite; where it is false, :meth:`excess` decides.

        Vector conditions are compared with their flagging bounds, rounded inwards to float32.
        An image's mean and mean square are float32 dot products, whose rounding error is at
        most :math:`n u \max |x|` (and :math:`n u \max x^2`) for :math:`n` pixels and unit
        roundoff :math:`u`: its features pass only if they lie inside by that much.
        """
        if not self.image:
            if x.size <= _FEW:
                # On Python floats: a numpy call between two runs of a session slows the next.
                values = x.reshape(len(x), -1).tolist()
                lower, upper = self._inside_bounds
                return all(
                    low <= value <= high
                    for row in values
                    for low, value, high in zip(lower, row, upper, strict=True)
                )
            return bool((x >= self._inside_lower).all() and (x <= self._inside_upper).all())
        pixels = x.reshape(len(x), -1)
        if len(pixels) != 1:
            return self._images_surely_inside(pixels)
        flat = pixels[0]
        low, high = float(flat.min()), float(flat.max())
        lower, upper = self._inside_lower, self._inside_upper
        # The exact features first; comparisons of NaN are false: a NaN pixel fails them. Past
        # them the pixels are bounded, and their sums cannot overflow.
        if not (lower[2] <= low <= upper[2] and lower[3] <= high <= upper[3]):
            return False
        size = flat.size
        bound = max(-low, high)
        mean = float(flat @ self._ones(size)) / size
        square = float(flat @ flat) / size
        # Rounding bounds of the sums, and what they allow the variance.
        mean_error = size * _UNIT_ROUNDOFF * bound
        variance_error = 3 * size * _UNIT_ROUNDOFF * bound * bound
        variance = square - mean * mean
        std_low = np.sqrt(max(variance - variance_error, 0.0))
        std_high = np.sqrt(max(variance + variance_error, 0.0))
        return bool(
            lower[0] <= mean - mean_error
            and mean + mean_error <= upper[0]
            and lower[1] <= std_low
            and std_high <= upper[1]
        )

    def _images_surely_inside(self, pixels: np.ndarray) -> bool:
        r""":meth:`surely_inside` for a batch of images :math:`(B, n)`, float32: the same
        bounds, row by row, in numpy's vectorised operations."""
        low, high = pixels.min(axis=1).astype(np.float64), pixels.max(axis=1).astype(np.float64)
        lower, upper = self._inside_lower, self._inside_upper
        exact = (lower[2] <= low) & (low <= upper[2]) & (lower[3] <= high) & (high <= upper[3])
        if not exact.all():
            return False
        size = pixels.shape[1]
        bound = np.maximum(-low, high)
        mean = (pixels @ self._ones(size)).astype(np.float64) / size
        square = np.einsum("ij,ij->i", pixels, pixels).astype(np.float64) / size
        mean_error = size * _UNIT_ROUNDOFF * bound
        variance_error = 3 * size * _UNIT_ROUNDOFF * bound * bound
        variance = square - mean * mean
        std_low = np.sqrt(np.maximum(variance - variance_error, 0.0))
        std_high = np.sqrt(np.maximum(variance + variance_error, 0.0))
        return bool(
            (
                (lower[0] <= mean - mean_error)
                & (mean + mean_error <= upper[0])
                & (lower[1] <= std_low)
                & (std_high <= upper[1])
            ).all()
        )

    def _ones(self, size: int) -> np.ndarray:
        ones = self._cache.get(size)
        if ones is None:
            ones = self._cache[size] = np.ones(size, dtype=np.float32)
        return ones

    def __post_init__(self) -> None:
        lower, upper = np.asarray(self.lower, np.float64), np.asarray(self.upper, np.float64)
        # A feature that never varied is scaled by the size of its value instead.
        scale = np.where(upper > lower, upper - lower, np.maximum(np.abs(upper), 1.0))
        # The flagging bounds, a little inside (so that float64 rounding of the excess cannot
        # flag what this passes), in float32 rounded towards the inside.
        slack = MARGIN * scale * (1 - 1e-9)
        inside_lower = (lower - slack).astype(np.float32)
        inside_upper = (upper + slack).astype(np.float32)
        inside_lower = np.where(
            inside_lower < lower - slack,
            np.nextafter(inside_lower, np.float32(np.inf)),
            inside_lower,
        )
        inside_upper = np.where(
            inside_upper > upper + slack,
            np.nextafter(inside_upper, np.float32(-np.inf)),
            inside_upper,
        )
        for name, value in (
            ("_lower", lower),
            ("_upper", upper),
            ("_scale", scale),
            ("_inside_lower", inside_lower if not self.image else lower - slack),
            ("_inside_upper", inside_upper if not self.image else upper + slack),
            ("_inside_bounds", (inside_lower.tolist(), inside_upper.tolist())),
            ("_cache", {}),
        ):
            object.__setattr__(self, name, value)
