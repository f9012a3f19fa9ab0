r"""Scalar-conditioned simulator: an MM-SGED varying smoothly with :math:`x \in [-1, 1]`."""

__all__ = [
    "ScalarConditioned",
]

import math

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.special import softmax

from .mixture import MMSGED
from .ranges import DEFAULT_RANGES, SGEDRanges
from .rotation import generator_size, rotation_from_generator
from .source import Draw, draw_in_blocks


class ScalarConditioned:
    r"""Creates the scalar-conditioned simulator of the paper.

    MM-SGED parameters are drawn at :py:`knots` evenly spaced points of :math:`[-1, 1]` in an
    unconstrained form (location, log-scale, :math:`\operatorname{atanh}` skew, log-kurtosis,
    weight logits, rotation generator), each uniformly over its transformed range, and joined
    by a piecewise cubic Hermite spline (PCHIP). PCHIP does not overshoot, so every parameter at
    every :math:`x` stays within its range and the density varies smoothly with :math:`x`.

    The condition of a row is :math:`x \sim \mathcal{U}(-1, 1)`, with shape :math:`(1,)`.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        K: The residual dimension :math:`K`.
        seed: The seed of the knot parameters, which fixes the conditional density.
        modes: The number of modes :math:`M`.
        knots: The number of knots, at least 2.
        ranges: The parameter ranges.
    """

    condition_shape: tuple[int, ...] = (1,)

    def __init__(
        self,
        K: int,
        seed: np.random.SeedSequence | int,
        modes: int = 3,
        knots: int = 8,
        ranges: SGEDRanges = DEFAULT_RANGES,
    ) -> None:
        if modes < 1:
            raise ValueError(f"modes must be at least 1, got {modes}")
        if knots < 2:
            raise ValueError(f"knots must be at least 2, got {knots}")

        self.K, self.M = K, modes
        self.ranges = r = ranges

        # (shape, low, high) of each unconstrained parameter
        self._fields = {
            "loc": ((modes, K), *r.loc),
            "scale": ((modes, K), *np.log(r.scale)),
            "skew": ((modes, K), *np.arctanh(r.skew)),
            "kurtosis": ((modes,), *np.log(r.kurtosis)),
            "weight": ((modes,), *r.weight_logit),
            "rotation": ((modes, generator_size(K)), *r.rotation),
        }

        rng = np.random.default_rng(seed)
        values = [
            rng.uniform(low, high, (knots, math.prod(shape)))
            for shape, low, high in self._fields.values()
        ]

        self._spline = PchipInterpolator(
            np.linspace(-1, 1, knots), np.concatenate(values, axis=1), axis=0
        )

    def params_at(self, x: np.ndarray) -> MMSGED:
        r"""Returns the true density at conditions :math:`x`.

        Its parameters are rounded to float32, as a shard stores them, so this is exactly the
        density of a drawn row whose condition is :math:`x`.

        Arguments:
            x: The conditions, with shape :math:`(*)`, in :math:`[-1, 1]`.

        Returns:
            The MM-SGEDs, with batch shape :math:`(*)`.
        """

        x = np.asarray(x, dtype=np.float64)
        if not np.all(np.abs(x) <= 1):
            raise ValueError(f"x must lie in [-1, 1], got {x[~(np.abs(x) <= 1)].flat[0]:.6g}")

        values = self._spline(x)
        sizes = [math.prod(shape) for shape, _, _ in self._fields.values()]
        split = np.split(values, np.cumsum(sizes)[:-1], axis=-1)
        v = {
            name: z.reshape(*x.shape, *shape)
            for (name, (shape, _, _)), z in zip(self._fields.items(), split, strict=True)
        }

        params = {
            "weight": softmax(v["weight"], axis=-1),
            "loc": v["loc"],
            "scale": np.exp(v["scale"]),
            "skew": np.tanh(v["skew"]),
            "kurtosis": np.exp(v["kurtosis"]),
            "rotation": rotation_from_generator(v["rotation"], self.K),
        }

        return MMSGED.from_truth({k: z.astype(np.float32) for k, z in params.items()})

    def draw(self, rng: np.random.Generator, n: int) -> Draw:
        r"""Draws :math:`n` rows: a condition :math:`x \sim \mathcal{U}(-1, 1)` and one residual
        from the density at :math:`x`.

        Arguments:
            rng: The random generator.
            n: The number of rows.
        """

        return draw_in_blocks(self._draw, rng, n)

    def _draw(self, rng: np.random.Generator, n: int) -> Draw:
        x = rng.uniform(-1, 1, n).astype(np.float32)

        return Draw.sample(rng, x[:, None], self.params_at(x))
