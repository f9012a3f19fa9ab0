r"""Image-conditioned simulator: a 2-D MV-SGED whose condition is an image of its density."""

__all__ = [
    "IMAGE_RANGES",
    "ImageConditioned",
]

import math
from collections.abc import Mapping

import numpy as np
from scipy.special import gammaln

from .parameter import ParameterConditioned
from .ranges import DEFAULT_BOUNDS, SGEDRanges
from .source import Draw

IMAGE_RANGES = SGEDRanges(scale=(0.25, 0.8))
r"""The default ranges of :class:`ImageConditioned`: :data:`DEFAULT_RANGES` with scales
of at least a pixel (0.25 at 32 pixels over :data:`DEFAULT_BOUNDS`), so that each mode, of width
:math:`2 s_k` along its principal axes, spans two pixels or more."""

# Pixels below this fraction of their image's peak are set to 0: no model can see them, and the
# exact zeros make gzip of the images 1.3x faster (denormals compress worst of all).
PIXEL_FLOOR = 1e-12

# Images rendered at a time: three float32 buffers of 32 images of 32 x 32 pixels (128 KiB
# each) stay in L2.
_CHUNK = 32


class ImageConditioned:
    r"""Creates the image-conditioned simulator of the paper.

    Each row draws a unimodal 2-D MV-SGED as :class:`ParameterConditioned` does; its condition is
    the float32 image of that density at the pixel centres of :py:`bounds` in both dimensions:
    pixel :math:`(i, j)` holds :math:`f(c_i, c_j)` with
    :math:`c_i = b^- + (i + 1/2)(b^+ - b^-) / N`, so the row index follows the first residual
    dimension and the column index the second. Pixels below :data:`PIXEL_FLOOR` times the
    image's peak hold 0.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        ranges: The parameter ranges.
        bounds: The residual bounds :math:`(b^-, b^+)` that the image spans.
        image_size: The number :math:`N` of pixels along each side.
        K: The residual dimension, which must be 2.
    """

    def __init__(
        self,
        ranges: SGEDRanges = IMAGE_RANGES,
        bounds: tuple[float, float] = DEFAULT_BOUNDS,
        image_size: int = 32,
        K: int = 2,
    ) -> None:
        if K != 2:
            raise ValueError(f"the image source is 2-D only: K must be 2, got {K}")
        if not bounds[0] < bounds[1]:
            raise ValueError(f"bounds must satisfy low < high, got {tuple(bounds)}")
        if image_size < 1:
            raise ValueError(f"image_size must be at least 1, got {image_size}")

        self.K = 2
        self.condition_shape = (image_size, image_size)
        self.ranges = ranges
        self.bounds = (float(bounds[0]), float(bounds[1]))
        self._parameters = ParameterConditioned(2, ranges)

    def draw(self, rng: np.random.Generator, n: int) -> Draw:
        r"""Draws :math:`n` rows: an image of a density and one residual from it.

        Arguments:
            rng: The random generator.
            n: The number of rows.
        """

        draw = self._parameters.draw(rng, n)
        draw.condition = self._render(draw.truth)

        return draw

    def _render(self, truth: Mapping[str, np.ndarray]) -> np.ndarray:
        r"""Evaluates the unimodal densities of :py:`truth` at the pixel centres, in float32."""

        low, high = self.bounds
        N = self.condition_shape[0]
        centres = low + (np.arange(N) + 0.5) * (high - low) / N

        loc, scale, skew, p, R = (
            np.asarray(truth[k][:, 0], dtype=np.float64)
            for k in ("loc", "scale", "skew", "kurtosis", "rotation")
        )

        # y = R^T (c - mu) is an outer sum: y_k[i, j] = R_0k (c_i - mu_0) + R_1k (c_j - mu_1).
        rows = R[:, 0, :, None] * (centres - loc[:, :1])[:, None, :]
        cols = R[:, 1, :, None] * (centres - loc[:, 1:])[:, None, :]

        # u_k = m_k y_k + h_k |y_k| divides y_k by s_k (1 + lambda_k) or s_k (1 - lambda_k).
        plus, minus = 1 / (scale * (1 + skew)), 1 / (scale * (1 - skew))
        m, h = (plus + minus) / 2, (plus - minus) / 2

        log_norm = np.log(p / 2) - math.log(math.pi) - np.sum(np.log(scale), axis=-1)
        log_norm -= gammaln(2 / p)

        rows, cols, m, h = (x.astype(np.float32) for x in (rows, cols, m, h))
        half_p, log_norm = (p / 2).astype(np.float32), log_norm.astype(np.float32)

        image = np.empty((len(p), N, N), dtype=np.float32)
        y, t, q = (np.empty((_CHUNK, N, N), dtype=np.float32) for _ in range(3))

        with np.errstate(divide="ignore", over="ignore"):
            for start in range(0, len(p), _CHUNK):
                c = slice(start, start + _CHUNK)
                b = len(p[c])
                yb, tb, qb = y[:b], t[:b], q[:b]

                for k in range(2):
                    np.add(rows[c, k, :, None], cols[c, k, None, :], out=yb)
                    np.abs(yb, out=tb)
                    tb *= h[c, k, None, None]
                    yb *= m[c, k, None, None]
                    yb += tb
                    if k == 0:
                        np.square(yb, out=qb)
                    else:
                        yb *= yb
                        qb += yb

                # exp(log c - |u|^p) with |u|^p = exp(p / 2 log |u|^2)
                np.log(qb, out=qb)
                qb *= half_p[c, None, None]
                np.exp(qb, out=qb)
                np.subtract(log_norm[c, None, None], qb, out=qb)
                np.exp(qb, out=image[c])
                tile = image[c]
                tile[tile < PIXEL_FLOOR * tile.max(axis=(1, 2), keepdims=True)] = 0

        return image
