r"""Bin probabilities from a model's own samples, feeding the calibration and the marginal
Hellinger distance.

A bin's probability is the fraction of a row's samples that fall in it. Unlike the midpoint rule
on an evaluation grid, that estimate does not depend on how sharp the density is: a peak of
0.1 px on bins of 0.64 px puts its mass in the right bins, where the midpoint rule sees the peak
only if a midpoint happens to lie near it (on TRN surfaces it made a well-fitted gmm look
miscalibrated, ECE 0.19 against 0.03 from samples). The noise floors come from further,
independent samples of the same model scored as if they were observed: they carry the sampling
noise of the fractions as well as that of the rows, so a model whose bin probabilities are
right meets its floor, whatever its peak width.
"""

__all__ = [
    "DEFAULT_SAMPLES",
    "SampleFn",
]

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from zoo.metrics.grid import Grid, _blocks
from zoo.metrics.hellinger import hellinger

SampleFn = Callable[[np.ndarray, int, np.random.Generator], np.ndarray]
r"""A conditional sampler in numpy: conditions :math:`(B, *C)`, a number of samples :math:`n`
and a generator to raw residual samples :math:`(B, n, K)`. A torch model, an ONNX export or a
true density all fit."""

DEFAULT_SAMPLES = 4000
r"""Samples per row behind the default bin probabilities: they resolve probabilities down to
:math:`2.5 \cdot 10^{-4}`, smaller ones are estimated as zero."""

# Samples per call of a sampler: 8 MiB of float32 residuals at K = 2.
MAX_SAMPLES = 2**20

# Calibration buckets: [0, 1e-6), then two per decade up to 1. Most bin probabilities are tiny,
# so linear buckets would put almost every pair in the first one.
EDGES = np.concatenate([[0.0], np.logspace(-6, 0, 13)])

# Draws of each row's own model standing in for the observed residual, behind the noise floors.
REPEATS = 20


def sampled_pass(
    sample_fn: SampleFn,
    condition: np.ndarray,
    residual: np.ndarray,
    coarse: Grid,
    rows: int,
    samples: int,
    edges: Sequence[float] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    r"""Draws :py:`samples` + :data:`REPEATS` residuals for each of the first :py:`rows`
    conditions and returns the :py:`calibration` and :py:`marginal_hellinger` they give."""

    if samples < 1:
        raise ValueError(f"samples must be positive, got {samples}")
    rng = np.random.default_rng(seed)
    accumulator = _Calibration(coarse, edges)
    block = max(1, MAX_SAMPLES // (samples + REPEATS))
    for chunk in _blocks(rows, block):
        drawn = np.asarray(sample_fn(condition[chunk], samples + REPEATS, rng))
        if drawn.shape != (chunk.stop - chunk.start, samples + REPEATS, coarse.K):
            raise ValueError(
                f"sample_fn must return shape {(chunk.stop - chunk.start, samples + REPEATS)} "
                f"+ ({coarse.K},), got {drawn.shape}"
            )
        accumulator.add(drawn[:, :samples], drawn[:, samples:], residual[chunk])
    return accumulator.result()


class _Calibration:
    r"""Accumulates, on the coarse grid, the calibration buckets and the marginal densities of the
    rows within the bounds, and the same for draws of the model standing in for the residuals."""

    def __init__(self, coarse: Grid, edges: Sequence[float] | None) -> None:
        edges = EDGES if edges is None else np.asarray(edges, dtype=np.float64)
        if edges.ndim != 1 or len(edges) < 2 or edges[0] != 0 or edges[-1] != 1:
            raise ValueError("edges must be a sequence of at least two numbers from 0 to 1")
        if np.any(np.diff(edges) <= 0):
            raise ValueError("edges must increase")

        self.coarse, self.edges = coarse, edges
        buckets = len(edges) - 1
        self.predicted = np.zeros(buckets)
        self.count = np.zeros(buckets, dtype=np.int64)
        self.hits = np.zeros(buckets, dtype=np.int64)
        self.average = np.zeros(coarse.size)
        self.histogram = np.zeros(coarse.size, dtype=np.int64)
        # Per repetition: the predicted probability and hits of its buckets, its rows (the draws
        # within the bounds) and their histogram.
        self.drawn_predicted = np.zeros((REPEATS, buckets))
        self.drawn_hits = np.zeros((REPEATS, buckets), dtype=np.int64)
        self.drawn_rows = np.zeros(REPEATS, dtype=np.int64)
        self.drawn_average = np.zeros((REPEATS, coarse.size))
        self.drawn_histogram = np.zeros((REPEATS, coarse.size), dtype=np.int64)
        self.outside = 0

    def add(self, samples: np.ndarray, draws: np.ndarray, residual: np.ndarray) -> None:
        r"""Adds rows: their samples :math:`(c, S, K)` for the bin probabilities, draws
        :math:`(c, R, K)` for the floors and observed residuals :math:`(c, K)`."""
        c, S, K = samples.shape
        size, buckets = self.coarse.size, len(self.edges) - 1
        located = self.coarse.locate(samples.reshape(-1, K)).reshape(c, S)
        inside_samples = located >= 0
        rows = np.repeat(np.arange(c), S)[inside_samples.ravel()]
        counts = np.bincount(rows * size + located.ravel()[inside_samples.ravel()], None, c * size)
        # Conditioned on lying within the bounds, as the observed residuals that are scored are.
        within = counts.reshape(c, size).sum(axis=1, keepdims=True)
        probs = counts.reshape(c, size) / np.maximum(within, 1)
        bucket = np.searchsorted(self.edges[1:-1], probs, side="right")
        live = within[:, 0] > 0

        hit = self.coarse.locate(residual)
        scored = (hit >= 0) & live
        self.outside += int((hit < 0).sum())
        self._score(scored, hit, probs, bucket)

        drawn = self.coarse.locate(draws.reshape(-1, K)).reshape(c, -1)
        for r in range(REPEATS):
            use = (drawn[:, r] >= 0) & live
            self.drawn_rows[r] += int(use.sum())
            self.drawn_predicted[r] += np.bincount(
                bucket[use].ravel(), probs[use].ravel(), buckets
            )
            self.drawn_hits[r] += np.bincount(bucket[use, drawn[use, r]], minlength=buckets)
            self.drawn_average[r] += probs[use].sum(axis=0)
            self.drawn_histogram[r] += np.bincount(drawn[use, r], minlength=size)

    def _score(
        self, scored: np.ndarray, hit: np.ndarray, probs: np.ndarray, bucket: np.ndarray
    ) -> None:
        buckets = len(self.edges) - 1
        self.predicted += np.bincount(bucket[scored].ravel(), probs[scored].ravel(), buckets)
        self.count += np.bincount(bucket[scored].ravel(), minlength=buckets)
        self.hits += np.bincount(bucket[scored, hit[scored]], minlength=buckets)
        self.average += probs[scored].sum(axis=0)
        self.histogram += np.bincount(hit[scored], minlength=self.coarse.size)

    def result(self) -> dict[str, Any]:
        n = int(self.histogram.sum())
        keep = self.count > 0

        marginal = float(hellinger(_unit(self.average), self.histogram / max(n, 1)))
        floor = np.mean(
            [
                hellinger(_unit(average), histogram / max(rows, 1))
                for average, histogram, rows in zip(
                    self.drawn_average, self.drawn_histogram, self.drawn_rows, strict=True
                )
            ]
        )
        error = np.abs(self.predicted - self.hits).sum() / max(2 * n, 1)
        error_floor = np.mean(
            np.abs(self.drawn_predicted - self.drawn_hits).sum(axis=1)
            / np.maximum(2 * self.drawn_rows, 1)
        )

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


def _unit(x: np.ndarray) -> np.ndarray:
    return x / max(x.sum(), np.finfo(float).tiny)
