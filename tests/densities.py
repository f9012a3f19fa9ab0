"""Integration cells and a goodness-of-fit test shared by the density tests."""

import numpy as np
import torch
from scipy import stats

# Integration over [-BOX, BOX]^K in cells of width CELL; the residual bounds of the tests lie on
# multiples of the cells, so the midpoint rule integrates a uniform background exactly.
BOX, CELL = 12.0, {1: 0.05, 2: 0.1}
BIN = {1: 0.5, 2: 1.0}


def cell_masses(model, x):
    r"""Probability masses :math:`(B, n, ..., n)` of the integration cells, by the midpoint
    rule, and the cell width."""
    K, h = model.K, CELL[model.K]
    centres = torch.arange(-BOX + h / 2, BOX, h, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(*[centres] * K, indexing="ij"), -1).reshape(-1, K)
    masses = []
    with torch.no_grad():
        for row in x:
            log_p = model.log_prob(row.expand(len(grid), *row.shape), grid)
            masses.append((log_p.exp() * h**K).reshape([len(centres)] * K))
    return torch.stack(masses).numpy()


def chi_square_pvalue(samples, masses, K):
    r"""Pearson's test of samples :math:`(n, K)` against cell masses merged into bins; bins
    expecting fewer than 5 samples are pooled with the samples outside the box."""
    factor = round(BIN[K] / CELL[K])
    bins = masses.reshape(*[masses.shape[0] // factor, factor] * K).sum(tuple(range(1, 2 * K, 2)))
    # The midpoint rule's error on the total would make the pooled bin's expectation negative.
    bins = bins / bins.sum()
    edges = np.arange(-BOX, BOX + BIN[K] / 2, BIN[K])
    counts, _ = np.histogramdd(samples, bins=[edges] * K)
    expected = len(samples) * bins.ravel()
    counts = counts.ravel()
    keep = expected >= 5
    observed = np.append(counts[keep], len(samples) - counts[keep].sum())
    expected = np.append(expected[keep], len(samples) - expected[keep].sum())
    chi2 = ((observed - expected) ** 2 / np.maximum(expected, 1e-12)).sum()
    return stats.chi2.sf(chi2, len(observed) - 1)
