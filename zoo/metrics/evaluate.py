r"""Every metric of a conditional density on test rows, in one pass, as plain JSON values."""

__all__ = [
    "evaluate",
]

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from zoo.metrics.calibration import _sampled
from zoo.metrics.grid import _DEFAULTS, MAX_ROWS, Grid, GridLogProbFn, LogProbFn, _blocks, _call
from zoo.metrics.nll import nll_by_label, nll_summary
from zoo.metrics.sampled import DEFAULT_SAMPLES, SampleFn
from zoo.metrics.sweep import _check_rows, _grid_pass, _on_grid, _rows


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
    labels: Mapping[str, np.ndarray] | None = None,
    label_names: Mapping[str, Sequence[str]] | None = None,
    sample_fn: SampleFn | None = None,
    samples: int = DEFAULT_SAMPLES,
    log_prob: np.ndarray | None = None,
) -> dict[str, Any]:
    r"""Evaluates a conditional density on test rows: every metric, as plain JSON values.

    The NLL covers every row. The Hellinger distance to the truth (:func:`conditional_hellinger`)
    covers the first rows on an evaluation grid, and the metrics of bin probabilities
    (:func:`marginal_hellinger` and :func:`calibration`, from the model's samples) the first
    rows on a coarser grid; they are :py:`None` for :math:`K > 3`, where a grid is not
    practical, and the latter two without a sampler. Non-finite
    numbers (an NLL made infinite by rows out of bounds, a standard error of one row) are written
    as :py:`None`, so the result is strict JSON.

    The Hellinger distance evaluates each condition at every grid midpoint, 500 conditions of
    4096 midpoints at :math:`K = 2` by default. Through :py:`log_prob_fn` that is 8 million rows; a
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
        calibration_bins: The calibration and marginal bins per dimension, by default 32, 16 and
            8.
        hellinger_rows: The conditions of the Hellinger distance to the truth, by default 500
            (100 for :math:`K = 3`).
        calibration_rows: The rows of the calibration and the marginal Hellinger distance, by
            default 2000 (200 for :math:`K = 3`).
        edges: The calibration bucket edges, from 0 to 1.
        max_rows: The largest number of rows per call of :py:`log_prob_fn`.
        grid_fn: The same density on shared residuals, used for the grid when given.
        labels: Per-row labels (such as a TRN row's match class and terrain), each
            :math:`(N,)` indices into ``label_names``; their NLL is reported by value.
        label_names: The names of each label's values.
        sample_fn: The model's sampler, for the calibration and the marginal distance.
        samples: The draws per row behind those metrics' bin probabilities.
        log_prob: The model's log-density of every row, computed by the caller from a split
            read shard by shard; ``condition`` and ``residual`` then hold only the first rows,
            at least those the grid and sampled metrics score, and ``truth`` and ``labels``
            every row.

    Returns:
        A dictionary with :py:`K`, :py:`rows`, :py:`bounds` (:py:`lower`, :py:`upper`),
        :py:`nll` (:func:`nll_summary`), :py:`hellinger` (:func:`conditional_hellinger`),
        :py:`marginal_hellinger` (:func:`marginal_hellinger`), :py:`calibration`
        (:func:`calibration`) and, with labels, :py:`factors` (:func:`nll_by_label`).
    """

    condition, residual = _check_rows(condition, residual, bounds)
    K = residual.shape[1]

    if max_rows < 1:
        raise ValueError(f"max_rows must be positive, got {max_rows}")
    if log_prob is None:
        log_prob = np.concatenate(
            [np.empty(0)]
            + [
                _call(log_prob_fn, condition[b], residual[b])
                for b in _blocks(len(residual), max_rows)
            ]
        )
    elif len(log_prob) < len(residual):
        raise ValueError(f"log_prob has {len(log_prob)} rows, residual {len(residual)}")
    if truth is not None and "log_prob" not in truth:
        raise ValueError("truth lacks 'log_prob', the true log-density of every row's residual")
    nll = nll_summary(log_prob, None if truth is None else truth["log_prob"])
    head = None if truth is None else {key: value[: len(residual)] for key, value in truth.items()}

    parts: dict[str, Any] = {"hellinger": None, "marginal_hellinger": None, "calibration": None}
    if K in _DEFAULTS:
        fine, _, h_rows, _ = _DEFAULTS[K]
        if truth is not None:
            grid = Grid.over(bounds, bins or fine)
            parts |= _grid_pass(
                _on_grid(log_prob_fn, grid_fn, grid, max_rows),
                condition,
                grid=grid,
                truth=head,
                hellinger_rows=_rows(hellinger_rows, h_rows, len(residual)),
                max_rows=max_rows,
            )
        if sample_fn is not None:
            parts |= _sampled(
                sample_fn,
                condition,
                residual,
                bounds,
                calibration_bins,
                calibration_rows,
                samples,
                edges,
                seed=0,
            )

    lower, upper = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)
    result = {
        "K": K,
        "rows": len(log_prob),
        "bounds": {"lower": lower, "upper": upper},
        "nll": nll,
        **parts,
    }
    if labels:
        result["factors"] = nll_by_label(log_prob, labels, label_names or {})

    return _plain(result)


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
