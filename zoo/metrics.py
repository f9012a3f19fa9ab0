r"""Evaluation metrics: NLL with standard errors, Hellinger distances and calibration."""

__all__ = [
    "Grid",
    "GridLogProbFn",
    "LogProbFn",
    "calibration",
    "conditional_hellinger",
    "default_bins",
    "evaluate",
    "grid_log_prob",
    "grid_true_log_prob",
    "hellinger",
    "marginal_hellinger",
    "nll_summary",
]

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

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

# Calibration buckets: [0, 1e-6), then two per decade up to 1. Most bin probabilities are tiny,
# so linear buckets would put almost every pair in the first one.
_EDGES = np.concatenate([[0.0], np.logspace(-6, 0, 13)])

# The arrays of a true MM-SGED, as shards store them.
_TRUTH = ("weight", "loc", "scale", "skew", "kurtosis", "rotation")

# Repetitions of the simulated perfectly calibrated model behind the noise floors.
_REPEATS = 20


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


def hellinger(p: np.ndarray, q: np.ndarray, axis: int = -1) -> np.ndarray:
    r"""Returns the Hellinger distance between discrete distributions.

    .. math:: H(P, Q) = \sqrt{1 - \sum_i \sqrt{p_i q_i}}
        = \frac{1}{\sqrt{2}} \| \sqrt{P} - \sqrt{Q} \|_2

    The paper's display sums :math:`\sqrt{(\sqrt{p_i} - \sqrt{q_i})^2}`, which is not bounded by
    one; this is the standard distance, in :math:`[0, 1]`: 0 for identical distributions, 1 for
    disjoint supports.

    References:
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        p: The probabilities :math:`p_i \geq 0`, summing to one along :py:`axis`.
        q: The probabilities :math:`q_i \geq 0`, summing to one along :py:`axis`.
        axis: The axis of the outcomes :math:`i`.

    Returns:
        The distances, with the broadcast shape of :py:`p` and :py:`q` less :py:`axis`.
    """

    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if np.any(p < 0) or np.any(q < 0):
        raise ValueError("probabilities must be non-negative")

    affinity = np.sum(np.sqrt(p * q), axis=axis)

    # Rounding can lift the affinity of identical distributions a hair above one.
    return np.sqrt(np.clip(1 - affinity, 0, 1))


def nll_summary(
    model_log_prob: np.ndarray, true_log_prob: np.ndarray | None = None
) -> dict[str, float | int]:
    r"""Summarises negative log-likelihoods with their standard errors, in nats.

    A row where the model gives :math:`-\infty` (a bounded family, for a residual outside its
    bounds) makes the mean over all rows infinite, so the mean over the finite rows is reported
    beside it with the fraction of rows left out. With the truth, the paired gap
    :math:`\mathrm{NLL}_\text{model} - \mathrm{NLL}_\text{true}` is the mean of the per-row
    differences over the same finite rows; the variation between rows that both share cancels, so
    its standard error is far smaller than those of the two means.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        model_log_prob: The model's log-density of every row's residual, with shape :math:`(N)`.
        true_log_prob: The true log-density of every row's residual, with shape :math:`(N)`.

    Returns:
        A dictionary with :py:`rows`, :py:`finite_rows`, :py:`out_of_bounds_fraction` (rows at
        :math:`-\infty`), :py:`nll` and :py:`nll_se` over all rows (infinite if any row is),
        :py:`nll_finite` and :py:`nll_finite_se` over the finite rows and, with the truth,
        :py:`true_nll` and :py:`true_nll_se` over all rows (the paper's "perfect reference"),
        :py:`true_nll_finite` and :py:`true_nll_finite_se` over the model's finite rows, and
        :py:`gap` and :py:`gap_se` over those rows. A standard error is NaN with fewer than two
        rows.
    """

    model = _log_probs(model_log_prob, "model_log_prob")
    finite = np.isfinite(model)
    nll, nll_finite = -model, -model[finite]

    summary: dict[str, float | int] = {
        "rows": len(model),
        "finite_rows": int(finite.sum()),
        "out_of_bounds_fraction": float(1 - finite.mean()) if len(model) else math.nan,
        **_mean_se("nll", nll),
        **_mean_se("nll_finite", nll_finite),
    }

    if true_log_prob is not None:
        true = _log_probs(true_log_prob, "true_log_prob")
        if true.shape != model.shape:
            raise ValueError(
                f"true_log_prob must have the shape {model.shape} of model_log_prob, "
                f"got {true.shape}"
            )
        summary.update(_mean_se("true_nll", -true))
        summary.update(_mean_se("true_nll_finite", -true[finite]))
        summary.update(_mean_se("gap", nll_finite + true[finite]))

    return summary


def conditional_hellinger(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    truth: Mapping[str, np.ndarray],
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    rows: int | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the Hellinger distance between the predicted and the true density, averaged over
    test conditions.

    For each of the first :py:`rows` conditions, both densities are evaluated at the midpoints of
    a regular grid over the bounds, times the bin volume, and each set of bin probabilities is
    renormalised to sum to one over the grid. Renormalising makes both distributions proper, so
    :math:`H \in [0, 1]`; it compares the two densities conditioned on the bounds, so mass that
    either puts outside them (for which the NLL accounts) does not count; and it cancels the
    midpoint rule's error on the total mass, so the truth scored against itself gives exactly
    zero. The grid masses before renormalising are returned as a check that the grid resolves the
    densities: far from one, the grid is too coarse or the bounds too narrow.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        truth: The true MM-SGED of every row, as :meth:`zoo.sim.MMSGED.from_truth` takes it.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The bins per dimension, by default 512, 64 and 32 for :math:`K = 1, 2, 3`.
        rows: The number of conditions, the first ones, by default 500 (100 for :math:`K = 3`).
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with :py:`mean`, its standard error :py:`se`, :py:`median` and :py:`max`
        of the distances, :py:`rows`, :py:`bins`, and the mean grid masses
        :py:`model_grid_mass` and :py:`true_grid_mass`; :py:`None` for :math:`K > 3`.
    """

    K = _dimension(bounds)
    if K not in _DEFAULTS:
        return None

    grid = Grid.over(bounds, bins or _DEFAULTS[K][0])
    n = _rows(rows, _DEFAULTS[K][2], len(condition))
    parts = _grid_pass(
        _on_grid(log_prob_fn, grid_fn, grid, max_rows),
        condition,
        grid=grid,
        truth=truth,
        hellinger_rows=n,
        max_rows=max_rows,
    )

    return parts["hellinger"]


def marginal_hellinger(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    calibration_bins: int | None = None,
    rows: int | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the Hellinger distance between the average predicted density and the histogram of
    the observed residuals, which needs no truth.

    Over the rows whose residual lies within the bounds, among the first :py:`rows`, each row's
    predicted bin probabilities (renormalised as in :func:`conditional_hellinger`, then summed
    into the bins of the coarser calibration grid) are averaged and compared with the histogram
    of the same rows' residuals on that grid. Using the same rows pairs the two, so the variation
    between conditions cancels and only the sampling noise of one residual per row remains.
    That noise keeps even a perfect model above zero: :py:`floor` is the mean distance for
    residuals drawn from the predicted densities themselves (20 draws, seeded), the value a
    perfect model would score on as many rows. The marginal loses the conditional structure,
    which is why it is paired with the NLL.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The evaluation bins per dimension, by default 512, 64 and 32 for
            :math:`K = 1, 2, 3`.
        calibration_bins: The histogram's bins per dimension, dividing :py:`bins`, by default 32,
            16 and 8.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with :py:`value`, :py:`floor`, :py:`rows` (within the bounds) and
        :py:`bins`; :py:`None` for :math:`K > 3`.
    """

    parts = _calibration_pass(
        log_prob_fn,
        grid_fn,
        condition,
        residual,
        bounds,
        bins,
        calibration_bins,
        rows,
        None,
        max_rows,
    )

    return None if parts is None else parts["marginal_hellinger"]


def calibration(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None = None,
    calibration_bins: int | None = None,
    rows: int | None = None,
    edges: Sequence[float] | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any] | None:
    r"""Returns the probability calibration of the predicted bin probabilities (paper, Fig. 6).

    Every row whose residual lies within the bounds, among the first :py:`rows`, contributes one
    pair per bin of a coarse calibration grid: the bin's predicted probability (renormalised as
    in :func:`conditional_hellinger` on the fine grid, where the midpoint rule is accurate, then
    summed into the coarse bins) and whether the residual fell in it. Pairs are grouped into
    buckets of predicted probability, :math:`[0, 10^{-6})` then two per decade up to 1 by
    default; a calibrated model's observed frequency in each bucket equals its mean predicted
    probability. The coarse grid gives every bucket enough hits to estimate a frequency; the
    fine grid must resolve the densities within each coarse bin, or the midpoint rule's error
    shows up as miscalibration of the truth itself (at :math:`K = 2`, 64 evaluation bins per 16
    calibration bins leave the truth at its noise floor, 32 per 16 do not).

    The summary :py:`ece` is the count-weighted calibration error relative to the hits,

    .. math:: \mathrm{ECE} = \frac{1}{2 n} \sum_b n_b |\bar{p}_b - f_b|
        = \frac{1}{2 n} \sum_b \Big| \sum_{(r, i) \in b} p_{ri} - \sum_{(r, i) \in b}
        \mathbb{1}[\epsilon_r \in i] \Big|

    over buckets :math:`b` of :math:`n_b` pairs, :math:`n` rows. As each row's probabilities and
    hits both sum to one, it is the fraction of probability mass that the buckets misplace, in
    :math:`[0, 1]`; the usual normalisation by the number of pairs would shrink it by the number
    of bins, towards zero for any model. Finite rows keep it above zero even for a calibrated
    model: :py:`ece_floor` is its mean for residuals drawn from the predicted densities
    themselves (20 draws, seeded).

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        bins: The evaluation bins per dimension, by default 512, 64 and 32 for
            :math:`K = 1, 2, 3`.
        calibration_bins: The calibration bins per dimension, dividing :py:`bins`, by default
            32, 16 and 8.
        rows: The number of rows, the first ones, by default 2000 (200 for :math:`K = 3`).
        edges: The increasing bucket edges, from 0 to 1.
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with, per non-empty bucket, the lists :py:`lower` and :py:`upper` (its
        edges), :py:`predicted` (mean predicted probability), :py:`observed` (frequency of
        hits), :py:`count` (pairs) and :py:`hits`; and :py:`ece`, :py:`ece_floor`, :py:`rows`
        (within the bounds), :py:`rows_outside_bounds` and :py:`bins`; :py:`None` for
        :math:`K > 3`.
    """

    parts = _calibration_pass(
        log_prob_fn,
        grid_fn,
        condition,
        residual,
        bounds,
        bins,
        calibration_bins,
        rows,
        edges,
        max_rows,
    )

    return None if parts is None else parts["calibration"]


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


def evaluate(
    log_prob_fn: LogProbFn,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    truth: Mapping[str, np.ndarray] | None = None,
    bins: int | None = None,
    calibration_bins: int | None = None,
    hellinger_rows: int | None = None,
    calibration_rows: int | None = None,
    edges: Sequence[float] | None = None,
    max_rows: int = MAX_ROWS,
    grid_fn: GridLogProbFn | None = None,
) -> dict[str, Any]:
    r"""Evaluates a conditional density on test rows: every metric, as plain JSON values.

    The NLL covers every row; the grid metrics (:func:`conditional_hellinger`,
    :func:`marginal_hellinger` and :func:`calibration`) the first rows, in one pass over the
    grid, and are :py:`None` for :math:`K > 3`, where a grid is not practical. Non-finite
    numbers (an NLL made infinite by rows out of bounds, a standard error of one row) are written
    as :py:`None`, so the result is strict JSON.

    The grid metrics evaluate each condition at every grid midpoint, 2000 conditions of 4096
    midpoints at :math:`K = 2` by default. Through :py:`log_prob_fn` that is 8 million rows; a
    family whose log-density recomputes per-condition outputs at every row (the discretized
    family decodes all its bins for each) should pass :py:`grid_fn`, which computes them once per
    condition.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        log_prob_fn: The model's log-density.
        condition: The test conditions, with shape :math:`(N, *C)`.
        residual: The observed residuals, with shape :math:`(N, K)`.
        bounds: The lower and upper residual bounds, with shape :math:`(K)` each.
        truth: The true MM-SGED of every row, with its :py:`log_prob`, as a simulated split
            stores it; without it, the metrics against the truth are :py:`None`.
        bins: The evaluation bins per dimension, by default 512, 64 and 32 for
            :math:`K = 1, 2, 3`.
        calibration_bins: The calibration and marginal bins per dimension, dividing :py:`bins`,
            by default 32, 16 and 8.
        hellinger_rows: The conditions of the Hellinger distance to the truth, by default 500
            (100 for :math:`K = 3`).
        calibration_rows: The rows of the calibration and the marginal Hellinger distance, by
            default 2000 (200 for :math:`K = 3`).
        edges: The calibration bucket edges, from 0 to 1.
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.

    Returns:
        A dictionary with :py:`K`, :py:`rows`, :py:`bounds` (:py:`lower`, :py:`upper`),
        :py:`nll` (:func:`nll_summary`), :py:`hellinger` (:func:`conditional_hellinger`),
        :py:`marginal_hellinger` (:func:`marginal_hellinger`) and :py:`calibration`
        (:func:`calibration`).
    """

    condition, residual = _check_rows(condition, residual, bounds)
    K = residual.shape[1]

    if max_rows < 1:
        raise ValueError(f"max_rows must be positive, got {max_rows}")
    log_prob = np.concatenate(
        [np.empty(0)]
        + [_call(log_prob_fn, condition[b], residual[b]) for b in _blocks(len(residual), max_rows)]
    )
    if truth is not None and "log_prob" not in truth:
        raise ValueError("truth lacks 'log_prob', the true log-density of every row's residual")
    nll = nll_summary(log_prob, None if truth is None else truth["log_prob"])

    parts: dict[str, Any] = {"hellinger": None, "marginal_hellinger": None, "calibration": None}
    if K in _DEFAULTS:
        fine, coarse, h_rows, c_rows = _DEFAULTS[K]
        grid = Grid.over(bounds, bins or fine)
        n_h = 0 if truth is None else _rows(hellinger_rows, h_rows, len(residual))
        n_c = _rows(calibration_rows, c_rows, len(residual))
        parts = _grid_pass(
            _on_grid(log_prob_fn, grid_fn, grid, max_rows),
            condition,
            residual=residual,
            grid=grid,
            coarse=grid.coarsen(calibration_bins or coarse),
            truth=truth,
            hellinger_rows=n_h,
            calibration_rows=n_c,
            max_rows=max_rows,
            edges=edges,
        )

    lower, upper = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)
    result = {
        "K": K,
        "rows": len(residual),
        "bounds": {"lower": lower, "upper": upper},
        "nll": nll,
        **parts,
    }

    return _plain(result)


def _calibration_pass(
    log_prob_fn: LogProbFn,
    grid_fn: GridLogProbFn | None,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int | None,
    calibration_bins: int | None,
    rows: int | None,
    edges: Sequence[float] | None,
    max_rows: int,
) -> dict[str, Any] | None:
    r"""Runs the grid pass of the metrics that need no truth, with their defaults."""

    condition, residual = _check_rows(condition, residual, bounds)
    K = residual.shape[1]
    if K not in _DEFAULTS:
        return None

    fine, coarse, _, c_rows = _DEFAULTS[K]
    grid = Grid.over(bounds, bins or fine)
    n = _rows(rows, c_rows, len(residual))

    return _grid_pass(
        _on_grid(log_prob_fn, grid_fn, grid, max_rows),
        condition,
        residual=residual,
        grid=grid,
        coarse=grid.coarsen(calibration_bins or coarse),
        calibration_rows=n,
        max_rows=max_rows,
        edges=edges,
    )


def _on_grid(
    log_prob_fn: LogProbFn, grid_fn: GridLogProbFn | None, grid: Grid, max_rows: int
) -> Callable[[np.ndarray], np.ndarray]:
    r"""Returns the model's log-density on the grid as a function of a block of conditions."""

    return lambda condition: grid_log_prob(log_prob_fn, condition, grid, max_rows, grid_fn)


def _grid_pass(
    on_grid: Callable[[np.ndarray], np.ndarray],
    condition: np.ndarray,
    *,
    grid: Grid,
    max_rows: int,
    residual: np.ndarray | None = None,
    coarse: Grid | None = None,
    truth: Mapping[str, np.ndarray] | None = None,
    hellinger_rows: int = 0,
    calibration_rows: int = 0,
    edges: Sequence[float] | None = None,
) -> dict[str, Any]:
    r"""Evaluates the model once on the grid of the first rows and feeds every grid metric.

    Conditions are taken in blocks small enough that a block's grid fits :py:`max_rows`, so
    memory stays bounded whatever the number of rows.
    """

    if truth is not None and hellinger_rows:
        if "weight" not in truth:
            raise ValueError("truth lacks 'weight'")
        if len(truth["weight"]) != len(condition):
            raise ValueError(
                f"truth has {len(truth['weight'])} rows, condition has {len(condition)}"
            )

    n = max(hellinger_rows, calibration_rows)
    block = max(1, max_rows // grid.size)

    to_truth = _Hellinger(grid) if hellinger_rows else None
    to_data = _Calibration(grid, coarse, edges) if calibration_rows and coarse else None

    for rows in _blocks(n, block):
        start = rows.start
        log_f = on_grid(condition[rows])
        probs, mass = _normalise(log_f, grid.volume)

        if to_truth is not None and start < hellinger_rows:
            h = slice(start, min(rows.stop, hellinger_rows))
            part = {key: np.asarray(truth[key])[h] for key in _TRUTH}
            true_log_f = grid_true_log_prob(part, grid)
            true_probs, true_mass = _normalise(true_log_f, grid.volume)
            to_truth.add(probs[: h.stop - start], mass[: h.stop - start], true_probs, true_mass)

        if to_data is not None and start < calibration_rows:
            c = slice(start, min(rows.stop, calibration_rows))
            to_data.add(probs[: c.stop - start], residual[c])

    return {
        "hellinger": None if to_truth is None else to_truth.result(),
        **(
            {"marginal_hellinger": None, "calibration": None}
            if to_data is None
            else to_data.result()
        ),
    }


class _Hellinger:
    r"""Accumulates the Hellinger distances between predicted and true bin probabilities."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.values: list[np.ndarray] = []
        self.mass: list[np.ndarray] = []
        self.true_mass: list[np.ndarray] = []

    def add(
        self, probs: np.ndarray, mass: np.ndarray, true_probs: np.ndarray, true_mass: np.ndarray
    ) -> None:
        self.values.append(hellinger(probs, true_probs))
        self.mass.append(mass)
        self.true_mass.append(true_mass)

    def result(self) -> dict[str, Any]:
        values = np.concatenate(self.values)
        summary = _mean_se("mean", values)

        return {
            "mean": summary["mean"],
            "se": summary["mean_se"],
            "median": float(np.median(values)),
            "max": float(values.max()),
            "rows": len(values),
            "bins": list(self.grid.bins),
            "model_grid_mass": float(np.concatenate(self.mass).mean()),
            "true_grid_mass": float(np.concatenate(self.true_mass).mean()),
        }


class _Calibration:
    r"""Accumulates, on the coarse grid, the calibration buckets and the marginal densities of the
    rows within the bounds, with draws of a perfectly calibrated model for the noise floors."""

    def __init__(self, grid: Grid, coarse: Grid, edges: Sequence[float] | None) -> None:
        edges = _EDGES if edges is None else np.asarray(edges, dtype=np.float64)
        if edges.ndim != 1 or len(edges) < 2 or edges[0] != 0 or edges[-1] != 1:
            raise ValueError("edges must be a sequence of at least two numbers from 0 to 1")
        if np.any(np.diff(edges) <= 0):
            raise ValueError("edges must increase")

        self.grid, self.coarse, self.edges = grid, coarse, edges
        self.rng = np.random.default_rng(0)
        buckets = len(edges) - 1
        self.predicted = np.zeros(buckets)
        self.count = np.zeros(buckets, dtype=np.int64)
        self.hits = np.zeros(buckets, dtype=np.int64)
        self.drawn_hits = np.zeros((_REPEATS, buckets), dtype=np.int64)
        self.average = np.zeros(coarse.size)
        self.histogram = np.zeros(coarse.size, dtype=np.int64)
        self.drawn_histogram = np.zeros((_REPEATS, coarse.size), dtype=np.int64)
        self.outside = 0

    def add(self, probs: np.ndarray, residual: np.ndarray) -> None:
        hit = self.coarse.locate(residual)
        inside = hit >= 0
        self.outside += int((~inside).sum())
        probs, hit = self.grid.pool(probs[inside], self.coarse), hit[inside]

        # Searching the inner edges puts p = 1 in the last bucket and p = 0 in the first.
        bucket = np.searchsorted(self.edges[1:-1], probs, side="right")
        rows = np.arange(len(hit))
        buckets = len(self.edges) - 1
        self.predicted += np.bincount(bucket.ravel(), probs.ravel(), buckets)
        self.count += np.bincount(bucket.ravel(), minlength=buckets)
        self.hits += np.bincount(bucket[rows, hit], minlength=buckets)
        self.average += probs.sum(axis=0)
        self.histogram += np.bincount(hit, minlength=self.coarse.size)

        # A row with no mass on the grid predicts nothing to draw from.
        live = probs.sum(axis=1) > 0
        cdf = np.cumsum(probs[live], axis=1)
        u = self.rng.random((int(live.sum()), _REPEATS, 1)) * cdf[:, None, -1:]
        drawn = np.minimum((u >= cdf[:, None, :]).sum(axis=-1), self.coarse.size - 1)
        drawn_bucket = np.take_along_axis(bucket[live], drawn, axis=1)
        for r in range(_REPEATS):
            self.drawn_hits[r] += np.bincount(drawn_bucket[:, r], minlength=buckets)
            self.drawn_histogram[r] += np.bincount(drawn[:, r], minlength=self.coarse.size)

    def result(self) -> dict[str, Any]:
        n = int(self.histogram.sum())
        keep = self.count > 0

        average = self.average / max(self.average.sum(), np.finfo(float).tiny)
        marginal = float(hellinger(average, self.histogram / max(n, 1)))
        floor = hellinger(average, self.drawn_histogram / max(n, 1)).mean()

        error = np.abs(self.predicted - self.hits).sum() / max(2 * n, 1)
        error_floor = np.abs(self.predicted - self.drawn_hits).sum(axis=1).mean() / max(2 * n, 1)

        return {
            "marginal_hellinger": {
                "value": marginal if n else math.nan,
                "floor": float(floor) if n else math.nan,
                "rows": n,
                "bins": list(self.coarse.bins),
            },
            "calibration": {
                "lower": self.edges[:-1][keep],
                "upper": self.edges[1:][keep],
                "predicted": self.predicted[keep] / self.count[keep],
                "observed": self.hits[keep] / self.count[keep],
                "count": self.count[keep],
                "hits": self.hits[keep],
                "ece": float(error) if n else math.nan,
                "ece_floor": float(error_floor) if n else math.nan,
                "rows": n,
                "rows_outside_bounds": self.outside,
                "bins": list(self.coarse.bins),
            },
        }


def _normalise(log_f: np.ndarray, volume: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Turns log-densities on a grid, :math:`(c, B)`, into bin probabilities renormalised over
    the grid and the grid masses before renormalising, :math:`(c)`; a row with no mass gets
    zeros."""

    # Shifting by the row's largest value keeps sharp densities from overflowing and wide
    # ones from underflowing to nothing.
    top = np.max(log_f, axis=1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    f = np.exp(log_f - top)
    total = f.sum(axis=1, keepdims=True)
    probs = f / np.where(total > 0, total, 1.0)
    with np.errstate(divide="ignore"):
        mass = np.exp(np.log(total[:, 0]) + top[:, 0] + math.log(volume))

    return probs, mass


def _call(log_prob_fn: LogProbFn, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
    r"""Calls the model and checks what it returns."""

    out = np.asarray(log_prob_fn(condition, residual), dtype=np.float64)
    if out.shape != (len(residual),):
        raise ValueError(
            f"log_prob_fn must return shape ({len(residual)},) for {len(residual)} rows, "
            f"got {out.shape}"
        )

    return out


def _log_probs(x: np.ndarray, name: str) -> np.ndarray:
    r"""Checks log-densities: one per row, finite or :math:`-\infty`."""

    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{name} must have shape (N,), got {x.shape}")
    bad = np.isnan(x) | (x == np.inf)
    if np.any(bad):
        raise ValueError(
            f"{name} holds {int(bad.sum())} NaN or +inf values at rows such as "
            f"{int(np.flatnonzero(bad)[0])}"
        )

    return x


def _check_rows(
    condition: np.ndarray, residual: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    r"""Checks that conditions, residuals and bounds agree."""

    condition, residual = np.asarray(condition), np.asarray(residual)
    if residual.ndim != 2:
        raise ValueError(f"residual must have shape (N, K), got {residual.shape}")
    if len(condition) != len(residual):
        raise ValueError(
            f"condition and residual must have as many rows, got {len(condition)} and "
            f"{len(residual)}"
        )
    if _dimension(bounds) != residual.shape[1]:
        raise ValueError(
            f"bounds are for K = {_dimension(bounds)}, residuals have K = {residual.shape[1]}"
        )

    return condition, residual


def _dimension(bounds: tuple[np.ndarray, np.ndarray]) -> int:
    r"""Returns :math:`K` of a pair of bounds."""

    lower, upper = (np.asarray(b).reshape(-1) for b in bounds)
    if lower.shape != upper.shape:
        raise ValueError(f"lower and upper bounds differ in shape: {lower.shape}, {upper.shape}")

    return len(lower)


def _rows(rows: int | None, default: int, available: int) -> int:
    r"""Returns the number of leading rows to use."""

    if rows is not None and rows < 1:
        raise ValueError(f"rows must be positive, got {rows}")

    return min(default if rows is None else rows, available)


def _mean_se(name: str, x: np.ndarray) -> dict[str, float]:
    r"""Returns the mean of :py:`x` and its standard error as :py:`name` and :py:`name_se`."""

    n = len(x)
    if n == 0:
        return {name: math.nan, f"{name}_se": math.nan}
    mean = float(np.mean(x))
    if not math.isfinite(mean):
        return {name: mean, f"{name}_se": math.nan}
    se = float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else math.nan

    return {name: mean, f"{name}_se": se}


def _plain(x: Any) -> Any:
    r"""Returns :py:`x` with numpy values as plain Python ones and non-finite floats as None."""

    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray | list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None

    return x


def _blocks(n: int, size: int) -> Iterator[slice]:
    r"""Yields consecutive slices of at most :py:`size` of :py:`range(n)`."""

    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
