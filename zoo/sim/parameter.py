r"""Parameter-conditioned simulator: a unimodal MV-SGED whose parameters are the condition."""

__all__ = [
    "ParameterConditioned",
    "condition_names",
]

import numpy as np

from .mixture import MMSGED
from .ranges import DEFAULT_RANGES, SGEDRanges
from .rotation import generator_size, rotation_from_generator
from .source import Draw, draw_in_blocks


def condition_names(K: int) -> list[str]:
    r"""Returns the names of the entries of a parameter condition.

    Arguments:
        K: The residual dimension :math:`K`.

    Returns:
        :py:`["loc_0", ..., "scale_0", ..., "skew_0", ..., "kurtosis", "rotation_01", ...]`,
        where :py:`rotation_ij` is the generator entry :math:`A_{ij}`, :math:`i < j`.
    """

    i, j = np.triu_indices(K, 1)

    return [
        *(f"{name}_{k}" for name in ("loc", "scale", "skew") for k in range(K)),
        "kurtosis",
        *(f"rotation_{a}{b}" for a, b in zip(i, j, strict=True)),
    ]


class ParameterConditioned:
    r"""Creates the parameter-conditioned simulator of the paper.

    Each row draws a unimodal MV-SGED: locations uniformly, scales log-uniformly, skews
    uniformly, the kurtosis log-uniformly and the rotation generator uniformly over their
    ranges. The condition is the float32 parameter vector
    :math:`(\mu, s, \lambda, p, g)` of size :math:`3K + 1 + K(K - 1) / 2`, laid out as
    :func:`condition_names`; these exact values define the row's density.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        K: The residual dimension :math:`K`.
        ranges: The parameter ranges.
    """

    def __init__(
        self,
        K: int,
        ranges: SGEDRanges = DEFAULT_RANGES,
    ) -> None:
        self.K = K
        self.ranges = ranges
        self.condition_shape = (3 * K + 1 + generator_size(K),)

    def draw(self, rng: np.random.Generator, n: int) -> Draw:
        r"""Draws :math:`n` rows: parameters and one residual from their density.

        Arguments:
            rng: The random generator.
            n: The number of rows.
        """

        return draw_in_blocks(self._draw, rng, n)

    def _draw(self, rng: np.random.Generator, n: int) -> Draw:
        K, r = self.K, self.ranges

        condition = np.concatenate(
            [
                rng.uniform(*r.loc, (n, K)),
                np.exp(rng.uniform(*np.log(r.scale), (n, K))),
                rng.uniform(*r.skew, (n, K)),
                np.exp(rng.uniform(*np.log(r.kurtosis), (n, 1))),
                rng.uniform(*r.rotation, (n, generator_size(K))),
            ],
            axis=1,
        ).astype(np.float32)

        loc, scale, skew, kurtosis, generator = np.split(
            condition.astype(np.float64), [K, 2 * K, 3 * K, 3 * K + 1], axis=1
        )

        density = MMSGED.from_truth(
            {
                "weight": np.ones((n, 1)),
                "loc": loc[:, None],
                "scale": scale[:, None],
                "skew": skew[:, None],
                "kurtosis": kurtosis,
                "rotation": rotation_from_generator(generator, K)[:, None].astype(np.float32),
            }
        )

        return Draw.sample(rng, condition, density)
