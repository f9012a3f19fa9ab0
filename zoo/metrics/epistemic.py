r"""Summaries of an ensemble's epistemic score over test rows, overall and per label value."""

__all__ = [
    "auroc",
    "epistemic_summary",
]

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.stats import mannwhitneyu

QUANTILES = (0.5, 0.9, 0.99)


def epistemic_summary(
    scores: np.ndarray,
    labels: Mapping[str, np.ndarray] | None = None,
    names: Mapping[str, Sequence[str]] | None = None,
) -> dict:
    r"""The mean with its standard error and the quantiles of per-row epistemic scores, over
    all rows and over the rows of each value of each label (a TRN row's match class and
    terrain): where the ensemble's members disagree.

    Arguments:
        scores: One score per row :math:`(N,)`, finite and non-negative (nats).
        labels: Per label, the index of every row's value :math:`(N,)`.
        names: Per label, the names of its values, in index order.

    Returns:
        :py:`rows`, :py:`mean`, :py:`se` (:py:`None` for one row), :py:`quantiles`
        (:py:`q50`, :py:`q90`, :py:`q99`) and, with labels, :py:`by_label`: the same per label
        and value name (values without rows left out).

    Raises:
        ValueError: Scores that are not one finite non-negative number per row, or labels of
            another shape.
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 1 or not np.isfinite(scores).all() or (scores < 0).any():
        raise ValueError(f"scores must be finite, non-negative and (N,), got {scores.shape}")
    summary = _summary(scores)
    if labels:
        by_label: dict[str, dict[str, dict]] = {}
        for label, index in labels.items():
            index = np.asarray(index)
            if index.shape != scores.shape:
                raise ValueError(
                    f"label {label!r} must have shape {scores.shape}, got {index.shape}"
                )
            by_label[label] = {
                name: _summary(scores[index == value])
                for value, name in enumerate((names or {})[label])
                if (index == value).any()
            }
        summary["by_label"] = by_label
    return summary


def auroc(negative: np.ndarray, positive: np.ndarray) -> float:
    r"""The area under the ROC curve of a score meant to be higher on the positive rows: the
    probability that a positive row outscores a negative one, ties counting half (the
    Mann-Whitney :math:`U` over both counts).

    Raises:
        ValueError: An empty side.
    """
    negative, positive = (np.ravel(np.asarray(s, dtype=np.float64)) for s in (negative, positive))
    if not len(negative) or not len(positive):
        raise ValueError("the AUROC needs rows on both sides")
    u = mannwhitneyu(positive, negative, alternative="greater").statistic
    return float(u / (len(negative) * len(positive)))


def _summary(scores: np.ndarray) -> dict:
    se = float(scores.std(ddof=1) / math.sqrt(len(scores))) if len(scores) > 1 else None
    return {
        "rows": len(scores),
        "mean": float(scores.mean()),
        "se": se,
        "quantiles": {f"q{round(100 * q)}": float(np.quantile(scores, q)) for q in QUANTILES},
    }
