r"""Regular grids over the residual bounds, and log-densities on their bin midpoints."""

__all__ = [
    "Grid",
    "GridLogProbFn",
    "LogProbFn",
    "default_bins",
    "grid_log_prob",
    "grid_true_log_prob",
]

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from zoo.metrics.nll import _log_probs
from zoo.sim import MMSGED

LogProbFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
r"""A conditional log-density :math:`\log p(\epsilon | x)` in numpy: conditions :math:`(B, *C)`
and residuals :math:`(B, K)`, both in raw units, to log-densities :math:`(B)` (:math:`-\infty`
where the model has no support). A torch model, an ONNX graph or a true density all fit."""

GridLogProbFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
r"""A conditional log-density evaluated on shared residuals: conditions :math:`(c, *C)` and
residuals :math:`(B, K)` to the log-density of every condition at every residual,
:math:`(c, B)`. Grid metrics need exactly this; a model whose density comes from per-condition
outputs (the bin probabilities of the discretized family, the parameters of a mixture) computes
them once per condition, where a :data:`LogProbFn` on repeated conditions recomputes them at
every residual (for the discretized family, a decoder pass per grid point)."""

MAX_ROWS = 65536
r"""The default largest number of rows handed to one call of a :data:`LogProbFn`."""

# Per K: evaluation bins per dimension, calibration bins per dimension (dividing the former),
# conditions for the Hellinger distance to the truth and rows for calibration. Beyond K = 3 a
# grid fine enough to resolve the densities has too many bins (the paper's "n/a").
_DEFAULTS = {
    1: (512, 32, 500, 2000),
    2: (64, 16, 500, 2000),
    3: (32, 8, 100, 200),
}

# The arrays of a true MM-SGED, as shards store them.
_TRUTH = ("weight", "loc", "scale", "skew", "kurtosis", "rotation")


@dataclass(frozen=True)
class Grid:
    r"""A regular grid of :math:`\prod_k N_k` bins over the residual bounds.

    Bins are numbered in row-major order, :math:`m = \sum_k n_k \prod_{j > k} N_j`, as those of
    the discretized family.

    Arguments:
        lower: The lower bound :math:`b^-_k` of every dimension.
        upper: The upper bound :math:`b^+_k` of every dimension.
        bins: The number of bins :math:`N_k` of every dimension.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    bins: tuple[int, ...]

    def __post_init__(self) -> None:
        if not len(self.lower) == len(self.upper) == len(self.bins) >= 1:
            raise ValueError(
                f"lower, upper and bins must have the same length K >= 1, got {len(self.lower)}, "
                f"{len(self.upper)} and {len(self.bins)}"
            )
        if not all(math.isfinite(a) and math.isfinite(b) and a < b for a, b in self.bounds()):
            raise ValueError(f"bounds must be finite with lower < upper, got {self.bounds()}")
        if not all(n >= 1 for n in self.bins):
            raise ValueError(f"bins must be positive, got {self.bins}")

    @classmethod
    def over(cls, bounds: tuple[np.ndarray, np.ndarray], bins: int) -> "Grid":
        r"""Creates a grid of :py:`bins` bins per dimension over :py:`bounds`.

        Arguments:
            bounds: The lower and upper bounds, with shape :math:`(K)` each.
            bins: The number of bins per dimension.
        """

        lower, upper = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)

        return cls(tuple(map(float, lower)), tuple(map(float, upper)), (int(bins),) * len(lower))

    def bounds(self) -> list[tuple[float, float]]:
        r"""The pairs :math:`(b^-_k, b^+_k)`."""

        return list(zip(self.lower, self.upper, strict=True))

    @property
    def K(self) -> int:
        r"""The residual dimension :math:`K`."""

        return len(self.bins)

    @property
    def size(self) -> int:
        r"""The number of bins :math:`\prod_k N_k`."""

        return math.prod(self.bins)

    @property
    def width(self) -> np.ndarray:
        r"""The bin widths :math:`w_k = (b^+_k - b^-_k) / N_k`, with shape :math:`(K)`."""

        return (np.asarray(self.upper) - np.asarray(self.lower)) / np.asarray(self.bins)

    @property
    def volume(self) -> float:
        r"""The volume :math:`\prod_k w_k` of one bin."""

        return float(np.prod(self.width))

    def axes(self) -> list[np.ndarray]:
        r"""The bin midpoints along each dimension, :math:`(N_k)` each."""

        return [
            a + w * (np.arange(n) + 0.5)
            for a, w, n in zip(self.lower, self.width, self.bins, strict=True)
        ]

    def midpoints(self) -> np.ndarray:
        r"""The bin midpoints in float32 (the dtype of stored residuals), with shape
        :math:`(\prod_k N_k, K)`."""

        mesh = np.meshgrid(*self.axes(), indexing="ij")

        return np.stack(mesh, axis=-1).reshape(-1, self.K).astype(np.float32)

    def locate(self, eps: np.ndarray) -> np.ndarray:
        r"""Returns the bin of each residual, or :math:`-1` outside the bounds.

        Arguments:
            eps: The residuals, with shape :math:`(N, K)`.

        Returns:
            The bin indices, with shape :math:`(N)`.
        """

        eps = np.asarray(eps, dtype=np.float64)
        lower, upper = np.asarray(self.lower), np.asarray(self.upper)
        inside = np.all((eps >= lower) & (eps <= upper), axis=-1)
        # The upper bound belongs to the last bin.
        n = np.clip(np.floor((eps - lower) / self.width), 0, np.asarray(self.bins) - 1)
        index = np.ravel_multi_index(tuple(n.astype(np.int64).T), self.bins)

        return np.where(inside, index, -1)

    def coarsen(self, bins: int) -> "Grid":
        r"""Returns the grid of :py:`bins` bins per dimension over the same bounds.

        Arguments:
            bins: The number of bins per dimension, dividing every :math:`N_k`.
        """

        if any(n % bins for n in self.bins):
            raise ValueError(f"{bins} coarse bins must divide the {self.bins} bins of the grid")

        return Grid(self.lower, self.upper, (bins,) * self.K)

    def pool(self, probs: np.ndarray, coarse: "Grid") -> np.ndarray:
        r"""Sums bin probabilities into the bins of a coarser grid.

        Arguments:
            probs: The probabilities of this grid's bins, with shape :math:`(*, \prod_k N_k)`.
            coarse: A grid from :meth:`coarsen`.

        Returns:
            The probabilities of the coarse bins, with shape :math:`(*, \prod_k N'_k)`.
        """

        split = [d for n, c in zip(self.bins, coarse.bins, strict=True) for d in (c, n // c)]
        blocks = probs.reshape(*probs.shape[:-1], *split)
        axes = tuple(probs.ndim + 2 * k for k in range(self.K))

        return blocks.sum(axis=axes).reshape(*probs.shape[:-1], coarse.size)


def default_bins(K: int) -> tuple[int, int] | None:
    r"""Returns the default bins per dimension of the evaluation and calibration grids.

    Arguments:
        K: The residual dimension :math:`K`.

    Returns:
        The pair, or :py:`None` for :math:`K > 3`, where grid metrics are not computed.
    """

    return _DEFAULTS[K][:2] if K in _DEFAULTS else None


def grid_log_prob(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    grid: Grid,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> np.ndarray:
    r"""Returns the log-density of every condition at every bin midpoint of a grid.

    Arguments:
        log_prob_fn: The model's log-density, called on each condition repeated at every
            midpoint, :py:`max_rows` (condition, midpoint) pairs at a time.
        condition: The conditions, with shape :math:`(c, *C)`.
        grid: The grid.
        max_rows: The largest number of pairs per call of :py:`log_prob_fn`, or of conditions
            times midpoints per call of :py:`grid_fn` (but at least one condition).
        grid_fn: The same density on shared residuals, called instead of :py:`log_prob_fn`.

    Returns:
        The log-densities, with shape :math:`(c, \prod_k N_k)`.
    """

    if max_rows < 1:
        raise ValueError(f"max_rows must be positive, got {max_rows}")

    midpoints = grid.midpoints()
    c, B = len(condition), len(midpoints)

    if grid_fn is not None:
        parts = [np.empty((0, B))]
        for block in _blocks(c, max(1, max_rows // B)):
            size = block.stop - block.start
            out = np.asarray(grid_fn(condition[block], midpoints), dtype=np.float64)
            if out.shape != (size, B):
                raise ValueError(
                    f"grid_fn must return shape ({size}, {B}) for {size} conditions and {B} "
                    f"residuals, got {out.shape}"
                )
            parts.append(out)
        return _log_probs(np.concatenate(parts).reshape(-1), "grid_fn").reshape(c, B)

    out = np.empty(c * B)
    for block in _blocks(c * B, max_rows):
        pairs = np.arange(block.start, block.stop)
        out[block] = _call(log_prob_fn, condition[pairs // B], midpoints[pairs % B])

    return _log_probs(out, "log_prob_fn").reshape(c, B)


def grid_true_log_prob(truth: Mapping[str, np.ndarray], grid: Grid) -> np.ndarray:
    r"""Returns the true log-density of every row at every bin midpoint of a grid.

    Arguments:
        truth: The true MM-SGED of every row, as :meth:`zoo.sim.MMSGED.from_truth` takes it,
            with :math:`c` rows.
        grid: The grid.

    Returns:
        The log-densities, with shape :math:`(c, \prod_k N_k)`.
    """

    missing = [key for key in _TRUTH if key not in truth]
    if missing:
        raise ValueError(f"truth lacks {', '.join(map(repr, missing))}")
    density = MMSGED.from_truth({key: truth[key] for key in _TRUTH})

    return density.log_prob(grid.midpoints()[:, None, :]).T


def _call(log_prob_fn: LogProbFn, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
    r"""Calls the model and checks what it returns."""

    out = np.asarray(log_prob_fn(condition, residual), dtype=np.float64)
    if out.shape != (len(residual),):
        raise ValueError(
            f"log_prob_fn must return shape ({len(residual)},) for {len(residual)} rows, "
            f"got {out.shape}"
        )

    return out


def _blocks(n: int, size: int) -> Iterator[slice]:
    r"""Yields consecutive slices of at most :py:`size` of :py:`range(n)`."""

    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
