r"""Negative log-likelihoods with their standard errors."""

__all__ = [
    "nll_by_label",
    "nll_summary",
]

import math
from collections.abc import Mapping, Sequence

import numpy as np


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


def nll_by_label(
    model_log_prob: np.ndarray,
    labels: Mapping[str, np.ndarray],
    names: Mapping[str, Sequence[str]],
) -> dict[str, dict[str, dict[str, float | int]]]:
    r"""The NLL summary (:func:`nll_summary`) of the rows of each value of each label: the
    factors of a model card, such as the TRN match class and terrain.

    Arguments:
        model_log_prob: The model's log-density of every row's residual :math:`(N,)`.
        labels: Per label, the index of every row's value :math:`(N,)`.
        names: Per label, the names of its values, in index order.

    Returns:
        Per label and value name, the summary of its rows (values without rows left out).
    """
    model = _log_probs(model_log_prob, "model_log_prob")
    factors: dict[str, dict[str, dict[str, float | int]]] = {}
    for label, index in labels.items():
        index = np.asarray(index)
        if index.shape != model.shape:
            raise ValueError(f"label {label!r} must have shape {model.shape}, got {index.shape}")
        factors[label] = {
            name: nll_summary(model[index == value])
            for value, name in enumerate(names[label])
            if (index == value).any()
        }
    return factors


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
