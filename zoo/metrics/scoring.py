r"""``zoo eval`` of any model on any dataset's split, and of several models against each other.

A :class:`Scorer` is what the metrics need of a model: its log-density, on rows and on a grid,
its sampler and, for an ensemble, its epistemic score. A run is scored through torch
(:class:`zoo.training.evaluate.RunScorer`), an export or a registry name through
:mod:`zoo.runtime` (:class:`zoo.runtime.scoring.ExportScorer`), so scoring a shipped model
needs no torch; :func:`zoo.training.scoring.evaluate_models` opens either. A split is read one
shard at a time, so memory is a shard's whatever its size.

Several models scored on the same rows are compared row by row (:func:`paired_comparison`):
the paired difference of their NLLs cancels the variation between rows that they share, so its
standard error is far smaller than either NLL's.
"""

__all__ = [
    "COMPARISON",
    "EPISTEMIC",
    "LOG_PROB",
    "ROWS_PER_PASS",
    "TRUTH_KEYS",
    "Evaluation",
    "Scorer",
    "check_fits",
    "compare_scorers",
    "comparison_tables",
    "evaluate_scorer",
    "metrics_table",
    "paired_comparison",
]

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from zoo.core.claim import claim
from zoo.core.files import write_json
from zoo.core.run_folder import METRICS
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.metrics.epistemic import epistemic_summary
from zoo.metrics.evaluate import _plain, evaluate
from zoo.metrics.sampled import DEFAULT_SAMPLES, SampleFn

if TYPE_CHECKING:
    from rich.table import Table


TRUTH_KEYS = ("weight", "loc", "scale", "skew", "kurtosis", "rotation", "log_prob")
EPISTEMIC = "epistemic.npy"
r"""An ensemble's epistemic score of every row of the split ``zoo eval`` scored, in its order."""
LOG_PROB = "log_prob.npy"
r"""The model's log-density of every row of the split ``zoo eval`` scored, in its order."""
COMPARISON = "comparison.json"
r"""The paired comparison of several models, in the folder that holds each one's metrics."""
EPISTEMIC_SAMPLES = 64
# Rows per forward pass: the discretized family holds every bin's activations for each row.
ROWS_PER_PASS = 4096
HEAD_ROWS = 2000
r"""The first rows of a split whose conditions are kept whole: those the grid and sampled metrics
score by default (:func:`zoo.metrics.evaluate`) and the density figure draws."""


class Scorer(Protocol):
    r"""A model as the metrics score it: numpy in, float64 out.

    Attributes:
        model_id: The model's name in tables.
        family: Its family id.
        K: Its residual dimension.
        condition_shape: The shape of one of its conditions.
        sample: Its sampler (:data:`zoo.metrics.SampleFn`), ``None`` for a model without one.
    """

    model_id: str
    family: str
    K: int
    condition_shape: tuple[int, ...]
    sample: SampleFn | None

    def log_prob(self, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        r"""Log-densities :math:`(N,)` of residuals :math:`(N, K)` given conditions."""
        ...

    def grid_log_prob(self, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        r"""Log-densities :math:`(C, G)` of shared residuals :math:`(G, K)` under every
        condition :math:`(C, *C_x)`."""
        ...

    def epistemic(self, samples: int, seed: int) -> Callable[[np.ndarray], np.ndarray] | None:
        r"""An ensemble's epistemic score of conditions, from ``samples`` residuals each,
        drawn from one stream seeded once; ``None`` for a model that is not an ensemble."""
        ...


@dataclass(frozen=True)
class Evaluation:
    r"""What :func:`compare_scorers` or :func:`zoo.training.scoring.evaluate_models` scored
    and wrote.

    Arguments:
        metrics: Each model's metrics, in the order given.
        comparison: Their paired comparison against the first; ``None`` for one model.
        folder: The folder they were written to.
    """

    metrics: list[dict[str, Any]]
    comparison: dict[str, Any] | None
    folder: Path

    @property
    def summary(self) -> dict[str, Any]:
        r"""One model's metrics, or several models' (``metrics``) with their ``comparison``."""
        if self.comparison is None:
            return self.metrics[0]
        return {"metrics": self.metrics, "comparison": self.comparison}


def check_fits(scorer: Scorer, dataset: Dataset, name: str) -> None:
    r"""Refuses a model whose residual dimension or condition shape is not the dataset's.

    Raises:
        InputError: They differ; the line names the model as ``name``.
    """
    if dataset.K != scorer.K or tuple(dataset.condition_shape) != tuple(scorer.condition_shape):
        raise InputError(
            f"{dataset.identifier} has K = {dataset.K} and conditions "
            f"{tuple(dataset.condition_shape)}, but {name} models K = {scorer.K} and "
            f"conditions {tuple(scorer.condition_shape)}"
        )


def _read_split(
    scorer: Scorer, dataset: Dataset, split: str, head: int, epistemic_samples: int
) -> dict[str, np.ndarray]:
    r"""Reads a split one shard at a time: the model's log-density of every row
    (``log_prob_model``), an ensemble's epistemic score and an export's flags of every row,
    the truth and labels of every row, and the conditions and residuals of the first ``head``
    rows."""
    epistemic = scorer.epistemic(epistemic_samples, 0)
    flags = getattr(scorer, "flags", None)
    parts: dict[str, list[np.ndarray]] = {}
    kept = 0
    names = dataset.label_names
    for shard in dataset.split(split).batches(truth=dataset.has_truth, labels=bool(names)):
        condition, residual = shard.pop("condition"), shard.pop("residual")
        shard["log_prob_model"] = scorer.log_prob(condition, residual)
        if epistemic is not None:
            shard["epistemic"] = epistemic(condition)
        if flags is not None:
            shard |= flags(condition)
        if kept < head:
            shard["condition"], shard["residual"] = (
                condition[: head - kept],
                residual[: head - kept],
            )
            kept += len(shard["residual"])
        for key, value in shard.items():
            parts.setdefault(key, []).append(value)
    return {key: np.concatenate(values) for key, values in parts.items()}


def evaluate_scorer(
    scorer: Scorer,
    dataset: Dataset,
    out: Path,
    split: str = "test",
    json_path: Path | None = None,
    plots: bool = True,
    calibration_bins: int | None = None,
    calibration_rows: int | None = None,
    samples: int = DEFAULT_SAMPLES,
    epistemic_samples: int = EPISTEMIC_SAMPLES,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    r"""Scores a model on a split and writes ``metrics.json``, ``log_prob.npy`` and the PNGs
    into ``out``.

    An ensemble's metrics also hold its epistemic score (the mutual information between member
    and residual) over the rows and per value of each label; every row's score goes to
    ``epistemic.npy``.

    Arguments:
        scorer: The model.
        dataset: The dataset; its K and condition shape must be the model's.
        out: The folder the metrics, the per-row log-densities and the PNGs go to.
        split: ``train``, ``val`` or ``test``.
        json_path: Another place to write the metrics to.
        plots: Write ``calibration.png`` and ``densities.png`` (K ≤ 2).
        calibration_bins: The bins per dimension of the calibration and the marginal distance.
        calibration_rows: The rows they score.
        samples: The model's draws per row behind their bin probabilities.
        epistemic_samples: An ensemble's draws per row behind its epistemic score.

    Returns:
        The metrics, and per row of the split in its order the model's log-density
        (``log_prob``) and each label's value index.

    Raises:
        InputError: The dataset's K or condition shape is not the model's.
    """
    check_fits(scorer, dataset, scorer.model_id)
    names = dataset.label_names
    head = max(HEAD_ROWS, calibration_rows or 0)
    arrays = _read_split(scorer, dataset, split, head, epistemic_samples)
    truth = {key: arrays[key] for key in TRUTH_KEYS} if dataset.has_truth else None
    labels = {label: arrays[label] for label in names}
    metrics = evaluate(
        scorer.log_prob,
        arrays["condition"],
        arrays["residual"],
        dataset.bounds,
        truth=truth,
        grid_fn=scorer.grid_log_prob,
        labels=labels,
        label_names=names,
        sample_fn=scorer.sample,
        samples=samples,
        calibration_bins=calibration_bins,
        calibration_rows=calibration_rows,
        log_prob=arrays["log_prob_model"],
    )
    metrics = {
        "model_id": scorer.model_id,
        "family": scorer.family,
        "dataset": dataset.identifier,
        "split": split,
        **metrics,
    }
    for flag in ("out_of_range", "unfamiliar"):
        if flag in arrays:
            metrics[f"{flag}_fraction"] = float(arrays[flag].mean())
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / LOG_PROB, arrays["log_prob_model"])
    if "epistemic" in arrays:
        scores = arrays["epistemic"]
        np.save(out / EPISTEMIC, scores)
        metrics["epistemic"] = {
            "samples": epistemic_samples,
            **epistemic_summary(scores, labels, names),
        }
    write_json(out / METRICS, metrics)
    if json_path is not None:
        write_json(Path(json_path), metrics)
    if plots and scorer.K <= 2:
        from zoo.metrics.plots import plot_calibration, plot_densities

        if metrics.get("calibration"):
            plot_calibration(metrics["calibration"], out / "calibration.png")
        plot_densities(
            scorer.log_prob,
            arrays["condition"],
            dataset.bounds,
            out / "densities.png",
            truth=truth,
            grid_fn=scorer.grid_log_prob,
        )
    return metrics, {"log_prob": arrays["log_prob_model"], **labels}


def compare_scorers(
    scorers: Sequence[Scorer],
    names: Sequence[str],
    dataset: Dataset,
    folder: Path,
    split: str = "test",
    **options: Any,
) -> Evaluation:
    r"""Scores several models on the same split, each into a folder of its id under
    ``folder``, and compares them row by row against the first (:func:`paired_comparison`)
    in ``comparison.json`` beside them.

    Arguments:
        scorers: The models.
        names: Their names in the comparison, as the user gave them.
        dataset: The dataset.
        folder: The folder of the metrics.
        split: ``train``, ``val`` or ``test``.
        options: More options of :func:`evaluate_scorer`.

    Raises:
        InputError: A model's K or condition shape is not the dataset's; nothing is written.
    """
    for name, scorer in zip(names, scorers, strict=True):
        check_fits(scorer, dataset, name)
    folders = _unique([scorer.model_id for scorer in scorers])
    results, log_probs = [], []
    with claim(folder, "zoo eval"):
        for own, scorer in zip(folders, scorers, strict=True):
            metrics, rows = evaluate_scorer(scorer, dataset, folder / own, split, **options)
            results.append(metrics)
            log_probs.append(rows.pop("log_prob"))
        comparison = paired_comparison(names, log_probs, rows, dataset.label_names)
        comparison = {"dataset": dataset.identifier, "split": split, **comparison}
        write_json(folder / COMPARISON, comparison)
    return Evaluation(results, comparison, folder)


def _unique(names: Sequence[str]) -> list[str]:
    r"""The names, numbered where two are the same."""
    return [
        name if names.count(name) == 1 else f"{name}-{names[: i + 1].count(name)}"
        for i, name in enumerate(names)
    ]


def _paired(difference: np.ndarray) -> dict[str, float | int]:
    n = len(difference)
    mean = float(difference.mean()) if n else math.nan
    se = float(difference.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return {"rows": n, "difference": mean, "se": se}


def paired_comparison(
    names: Sequence[str],
    log_probs: Sequence[np.ndarray],
    labels: Mapping[str, np.ndarray] | None = None,
    label_names: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Any]:
    r"""Every model's NLL against the first's on the same rows: the mean of the per-row
    differences :math:`-\log p_m + \log p_1` (negative where model :math:`m` is the better)
    with its standard error, over all rows and over the rows of each value of each label.

    A row where either model gives :math:`-\infty` (a bounded family, for a residual outside
    its bounds) is left out of the difference and counted in ``infinite_rows``.

    Arguments:
        names: The models' names, the reference first.
        log_probs: Each model's log-density of every row :math:`(N,)`, in the same order.
        labels: Per label, the index of every row's value :math:`(N,)`.
        label_names: Per label, the names of its values.

    Returns:
        ``reference`` and, per other model, ``model``, ``all`` (``rows``, ``difference``,
        ``se``), ``infinite_rows`` and ``by_label``.
    """
    if len(names) != len(log_probs) or len(names) < 2:
        raise ValueError("give two or more models, each with its log-densities")
    reference = np.asarray(log_probs[0], dtype=np.float64)
    labels, label_names = labels or {}, label_names or {}
    entries = []
    for name, log_prob in zip(names[1:], log_probs[1:], strict=True):
        log_prob = np.asarray(log_prob, dtype=np.float64)
        if log_prob.shape != reference.shape:
            raise ValueError(
                f"{name} scored {log_prob.shape} rows, the reference {reference.shape}"
            )
        finite = np.isfinite(log_prob) & np.isfinite(reference)
        difference = reference - log_prob
        by_label = {
            label: {
                value: _paired(difference[finite & (np.asarray(index) == i)])
                for i, value in enumerate(label_names[label])
                if (np.asarray(index) == i).any()
            }
            for label, index in labels.items()
        }
        entries.append(
            {
                "model": name,
                "all": _paired(difference[finite]),
                "infinite_rows": int((~finite).sum()),
                "by_label": by_label,
            }
        )
    return _plain({"reference": names[0], "models": entries})


def _signed(entry: Mapping[str, Any]) -> str:
    if entry["difference"] is None:
        return "-"
    se = entry["se"]
    return f"{entry['difference']:+.4f}" + (f" ± {se:.4f}" if se is not None else "")


def comparison_tables(
    metrics: Sequence[Mapping[str, Any]], comparison: Mapping[str, Any]
) -> list["Table"]:
    r"""The printed comparison: each model's NLL and its paired difference from the first's,
    then the differences by the value of each label; models go by their ids."""
    from rich.table import Table

    names = _unique([scored["model_id"] for scored in metrics])
    where = f"{comparison['dataset']} ({comparison['split']})"
    overall = Table(title=f"{where}: NLL against {names[0]}")
    for column in ("model", "NLL (nats)", "paired difference", "rows at -inf"):
        overall.add_column(column, justify="left" if column == "model" else "right")
    overall.add_row(names[0], _nll(metrics[0]["nll"]), "reference", "")
    for name, entry, scored in zip(names[1:], comparison["models"], metrics[1:], strict=True):
        overall.add_row(
            name, _nll(scored["nll"]), _signed(entry["all"]), str(entry["infinite_rows"])
        )
    tables = [overall]
    for label in comparison["models"][0]["by_label"]:
        table = Table(title=f"paired difference by {label} (negative: better than {names[0]})")
        table.add_column(label)
        for name in names[1:]:
            table.add_column(name, justify="right")
        for value in comparison["models"][0]["by_label"][label]:
            table.add_row(
                value,
                *(_signed(entry["by_label"][label][value]) for entry in comparison["models"]),
            )
        tables.append(table)
    return tables


def _nll(nll: Mapping[str, Any]) -> str:
    if nll["out_of_bounds_fraction"]:
        return f"{nll['nll_finite']:.4f} (finite rows)"
    return f"{nll['nll']:.4f} ± {nll['nll_se']:.4f}"


def metrics_table(metrics: Mapping[str, Any]) -> "Table":
    r"""The printed summary of one model's metrics (:func:`evaluate_scorer`)."""
    from rich.table import Table

    nll = metrics["nll"]
    table = Table(title=f"{metrics['model_id']} on {metrics['dataset']} ({metrics['split']})")
    table.add_column("metric", style="bold")
    table.add_column("value", justify="right")

    def row(name: str, value: float | None, error: float | None = None) -> None:
        if value is not None:
            table.add_row(name, f"{value:.4f}" + (f" ± {error:.4f}" if error is not None else ""))

    if nll["out_of_bounds_fraction"] > 0:
        row("NLL (in-bounds rows, nats)", nll["nll_finite"], nll["nll_finite_se"])
        table.add_row("out-of-bounds rows (log p = -inf)", f"{nll['out_of_bounds_fraction']:.4%}")
    else:
        row("NLL (nats)", nll["nll"], nll["nll_se"])
    row("true-density NLL", nll.get("true_nll_finite"), nll.get("true_nll_finite_se"))
    row("paired gap NLL - true", nll.get("gap"), nll.get("gap_se"))
    if metrics.get("hellinger"):
        row("Hellinger to the truth", metrics["hellinger"]["mean"], metrics["hellinger"]["se"])
    if metrics.get("marginal_hellinger"):
        row("marginal Hellinger", metrics["marginal_hellinger"]["value"])
    if metrics.get("calibration"):
        row("calibration error (ECE)", metrics["calibration"]["ece"])
    if metrics.get("epistemic"):
        row("epistemic score (nats)", metrics["epistemic"]["mean"], metrics["epistemic"]["se"])
        for label, values in metrics["epistemic"].get("by_label", {}).items():
            for name, summary in values.items():
                row(f"  {label} {name}", summary["mean"], summary["se"])
    for flag, what in (
        ("out_of_range_fraction", "conditions beyond the training range"),
        ("unfamiliar_fraction", "conditions above the unfamiliarity threshold"),
    ):
        if flag in metrics:
            table.add_row(what, f"{metrics[flag]:.2%}")
    table.add_row("rows", f"{nll['rows']:,}")
    return table
