r"""The interface between a conditional error simulator and the data builder."""

__all__ = [
    "Draw",
    "Source",
    "draw_in_blocks",
]

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .mixture import MMSGED

_BLOCK = 4096


@dataclass
class Draw:
    r"""Rows drawn from a conditional error simulator.

    Arguments:
        condition: The conditions, with shape :math:`(n, *C)`, in float32.
        residual: The residuals, one per condition, with shape :math:`(n, K)`, in float32.
        truth: The ground truth: the float32 MM-SGED parameters :py:`weight` :math:`(n, M)`,
            :py:`loc`, :py:`scale`, :py:`skew` :math:`(n, M, K)`, :py:`kurtosis` :math:`(n, M)`,
            :py:`rotation` :math:`(n, M, K, K)`, and :py:`log_prob` :math:`(n)`, the float64
            log-density of each residual.
    """

    condition: np.ndarray
    residual: np.ndarray
    truth: dict[str, np.ndarray]

    @classmethod
    def sample(cls, rng: np.random.Generator, condition: np.ndarray, density: MMSGED) -> "Draw":
        r"""Samples one residual per row of a density and records its ground truth.

        The residual is rounded to float32 before its log-density is evaluated, so
        :py:`MMSGED.from_truth(truth).log_prob(residual)` reproduces :py:`truth["log_prob"]`
        exactly, as long as the parameters of :py:`density` are float32 numbers.

        Arguments:
            rng: The random generator.
            condition: The conditions, with shape :math:`(n, *C)`.
            density: The true densities, with batch shape :math:`(n)`.
        """

        residual = density.sample(rng).astype(np.float32)
        truth = density.truth()
        truth["log_prob"] = density.log_prob(residual)

        return cls(np.asarray(condition, dtype=np.float32), residual, truth)

    @classmethod
    def concatenate(cls, draws: Sequence["Draw"]) -> "Draw":
        r"""Joins draws row-wise.

        Arguments:
            draws: The draws, with the same condition shape, :math:`K`, :math:`M` and truth keys.
        """

        return cls(
            np.concatenate([d.condition for d in draws]),
            np.concatenate([d.residual for d in draws]),
            {k: np.concatenate([d.truth[k] for d in draws]) for k in draws[0].truth},
        )


class Source(Protocol):
    r"""A conditional error simulator: conditions :math:`x` and residuals
    :math:`\epsilon \sim p(\epsilon | x)` with a known density.

    Attributes:
        K: The residual dimension :math:`K`.
        condition_shape: The shape :math:`C` of one condition.
    """

    K: int
    condition_shape: tuple[int, ...]

    def draw(self, rng: np.random.Generator, n: int) -> Draw:
        r"""Draws :math:`n` independent rows."""
        ...


def draw_in_blocks(
    draw: Callable[[np.random.Generator, int], Draw],
    rng: np.random.Generator,
    n: int,
) -> Draw:
    r"""Draws :math:`n` rows as consecutive blocks of 4096 rows.

    The temporaries of a block stay in cache and are reused, where those of a whole shard are
    mapped and faulted in afresh for every array, which at :math:`K = 6` costs up to half the
    speed.

    Arguments:
        draw: A function drawing a given number of rows.
        rng: The random generator, consumed block after block.
        n: The number of rows.
    """

    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")

    starts = range(0, max(n, 1), _BLOCK)

    return Draw.concatenate([draw(rng, min(_BLOCK, n - i)) for i in starts])
