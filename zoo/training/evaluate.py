r"""``zoo eval``: a trained run scored on a dataset split, against the true density if known."""

__all__ = [
    "EPISTEMIC",
    "TRUTH_KEYS",
    "epistemic_scores",
    "evaluate_run",
    "metrics_table",
    "numpy_grid_log_prob",
    "numpy_log_prob",
    "numpy_sample",
    "split_log_prob",
]

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from zoo.core.claim import claim
from zoo.core.files import write_json
from zoo.core.run_folder import METRICS, load_config
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.metrics import epistemic_summary, evaluate
from zoo.metrics.sampled import DEFAULT_SAMPLES
from zoo.models import DensityModel
from zoo.training.checkpoint import load_model

if TYPE_CHECKING:
    from rich.table import Table

TRUTH_KEYS = ("weight", "loc", "scale", "skew", "kurtosis", "rotation", "log_prob")

EPISTEMIC = "epistemic.npy"
r"""An ensemble's epistemic score of every row of the split ``zoo eval`` scored, in its order."""
EPISTEMIC_SAMPLES = 64
# Rows per forward pass: the discretized family holds every bin's activations for each row.
ROWS_PER_PASS = 4096
HEAD_ROWS = 2000
r"""The first rows of a split whose conditions are kept whole: those the grid and sampled metrics
score by default (:func:`zoo.metrics.evaluate`) and the density figure draws."""


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def numpy_log_prob(model: DensityModel) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    r"""The model's ``log_prob`` as a numpy function, the form :mod:`zoo.metrics` scores."""

    @torch.no_grad()
    def log_prob(condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        parts = [
            model.log_prob(
                _tensor(condition[start : start + ROWS_PER_PASS]),
                _tensor(residual[start : start + ROWS_PER_PASS]),
            )
            for start in range(0, len(residual), ROWS_PER_PASS)
        ]
        return torch.cat(parts).double().numpy()

    return log_prob


def numpy_grid_log_prob(model: DensityModel) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    r"""The model's ``grid_log_prob`` as a numpy function: conditions :math:`(C, *C_x)` and
    shared residuals :math:`(G, K)` to :math:`(C, G)`."""

    @torch.no_grad()
    def grid_log_prob(condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        return model.grid_log_prob(_tensor(condition), _tensor(residual)).double().numpy()

    return grid_log_prob


def numpy_sample(
    model: DensityModel,
) -> Callable[[np.ndarray, int, np.random.Generator], np.ndarray]:
    r"""The model's ``sample`` as a numpy function, each call seeded from the generator it is
    given."""

    @torch.no_grad()
    def sample(condition: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        generator = torch.Generator().manual_seed(int(rng.integers(2**63)))
        return model.sample(_tensor(condition), n, generator).double().numpy()

    return sample


@torch.no_grad()
def epistemic_scores(
    model: DensityModel, condition: np.ndarray, samples: int = EPISTEMIC_SAMPLES, seed: int = 0
) -> np.ndarray:
    r"""An ensemble's epistemic score (:meth:`zoo.models.Ensemble.epistemic`, the mutual
    information between member and residual) of every condition :math:`(N,)`, from
    ``samples`` residuals each drawn from the ensemble with a seeded generator.

    Raises:
        InputError: The model is not an ensemble.
    """
    if not hasattr(model, "epistemic"):
        raise InputError(f"the {model.family} family has no epistemic score: not an ensemble")
    return _epistemic(model, condition, samples, torch.Generator().manual_seed(seed))


@torch.no_grad()
def _epistemic(
    model: DensityModel, condition: np.ndarray, samples: int, generator: torch.Generator
) -> np.ndarray:
    # Every member scores every sample of every row: fewer rows per pass than log_prob's.
    rows = max(1, ROWS_PER_PASS // samples)
    parts = []
    for start in range(0, len(condition), rows):
        x = _tensor(condition[start : start + rows])
        parts.append(model.epistemic(x, model.sample(x, samples, generator)))
    return torch.cat(parts).double().numpy()


def evaluate_run(
    run: Path,
    data: str | Path | None = None,
    split: str = "test",
    json_path: Path | None = None,
    plots: bool = True,
    root: Path = Path("datasets"),
    calibration_bins: int | None = None,
    calibration_rows: int | None = None,
    samples: int = DEFAULT_SAMPLES,
    epistemic_samples: int = EPISTEMIC_SAMPLES,
) -> dict[str, Any]:
    r"""Scores a run folder on a split and writes ``metrics.json`` (and PNGs) into it.

    An ensemble's metrics also hold its epistemic score (:func:`epistemic_scores`) over the
    rows and per value of each label; every row's score goes to ``epistemic.npy``.

    Arguments:
        run: A folder written by ``zoo train``.
        data: The dataset to score on; defaults to the one the run was trained on.
        split: ``train``, ``val`` or ``test``.
        json_path: Another place to write the metrics to.
        plots: Write ``calibration.png`` and ``densities.png`` (K ≤ 2).
        root: Folder of datasets named by ``name@version``.
        calibration_bins: The bins per dimension of the calibration and the marginal distance.
        calibration_rows: The rows they score.
        samples: The model's draws per row behind their bin probabilities.
        epistemic_samples: An ensemble's draws per row behind its epistemic score.

    Raises:
        InputError: The run or dataset cannot be read, or they disagree in shape.
    """
    run = Path(run)
    config = load_config(run)
    with claim(run, "zoo eval"):
        return _evaluate(
            run, config, data, split, json_path, plots, root, calibration_bins,
            calibration_rows, samples, epistemic_samples,
        )  # fmt: skip


def _evaluate(
    run: Path,
    config: dict[str, Any],
    data: str | Path | None,
    split: str,
    json_path: Path | None,
    plots: bool,
    root: Path,
    calibration_bins: int | None,
    calibration_rows: int | None,
    samples: int,
    epistemic_samples: int,
) -> dict[str, Any]:
    model = load_model(run)
    dataset = Dataset.open(data if data is not None else config["dataset"]["folder"], root=root)
    if dataset.K != model.K or dataset.condition_shape != model.spec.condition_shape:
        raise InputError(
            f"{dataset.identifier} has K = {dataset.K} and conditions {dataset.condition_shape}, "
            f"but {run} models K = {model.K} and conditions {model.spec.condition_shape}"
        )
    names = dataset.label_names
    head = max(HEAD_ROWS, calibration_rows or 0)
    arrays = _read_split(model, dataset, split, head, epistemic_samples)
    truth = {key: arrays[key] for key in TRUTH_KEYS} if dataset.has_truth else None
    log_prob, grid_fn = numpy_log_prob(model), numpy_grid_log_prob(model)
    labels = {label: arrays[label] for label in names}
    metrics = evaluate(
        log_prob,
        arrays["condition"],
        arrays["residual"],
        dataset.bounds,
        truth=truth,
        grid_fn=grid_fn,
        labels=labels,
        label_names=names,
        sample_fn=numpy_sample(model),
        samples=samples,
        calibration_bins=calibration_bins,
        calibration_rows=calibration_rows,
        log_prob=arrays["log_prob_model"],
    )
    metrics = {
        "model_id": config["model_id"],
        "family": config["family"],
        "dataset": dataset.identifier,
        "split": split,
        **metrics,
    }
    if "epistemic" in arrays:
        scores = arrays["epistemic"]
        np.save(run / EPISTEMIC, scores)
        metrics["epistemic"] = {
            "samples": epistemic_samples,
            **epistemic_summary(scores, labels, names),
        }
    write_json(run / METRICS, metrics)
    if json_path is not None:
        write_json(Path(json_path), metrics)
    if plots and model.K <= 2:
        from zoo.metrics.plots import plot_calibration, plot_densities

        if metrics.get("calibration"):
            plot_calibration(metrics["calibration"], run / "calibration.png")
        plot_densities(
            log_prob,
            arrays["condition"],
            dataset.bounds,
            run / "densities.png",
            truth=truth,
            grid_fn=grid_fn,
        )
    return metrics


def _read_split(
    model: DensityModel, dataset: Dataset, split: str, head: int, epistemic_samples: int
) -> dict[str, np.ndarray]:
    r"""Reads a split one shard at a time, so that memory is a shard's whatever the split's
    size: the model's log-density of every row (``log_prob_model``), an ensemble's epistemic
    score of every row (``epistemic``), the truth and labels of every row, and the conditions
    and residuals of the first ``head`` rows."""
    log_prob = numpy_log_prob(model)
    generator = torch.Generator().manual_seed(0)
    ensemble = hasattr(model, "epistemic")
    parts: dict[str, list[np.ndarray]] = {}
    kept = 0
    names = dataset.label_names
    for shard in dataset.split(split).batches(truth=dataset.has_truth, labels=bool(names)):
        condition, residual = shard.pop("condition"), shard.pop("residual")
        shard["log_prob_model"] = log_prob(condition, residual)
        if ensemble:
            shard["epistemic"] = _epistemic(model, condition, epistemic_samples, generator)
        if kept < head:
            shard["condition"], shard["residual"] = (
                condition[: head - kept],
                residual[: head - kept],
            )
            kept += len(shard["residual"])
        for key, value in shard.items():
            parts.setdefault(key, []).append(value)
    return {key: np.concatenate(values) for key, values in parts.items()}


def split_log_prob(model: DensityModel, dataset: Dataset, split: str) -> np.ndarray:
    r"""The model's log-density of every row of a split, in order, read one shard at a time."""
    log_prob = numpy_log_prob(model)
    return np.concatenate(
        [
            log_prob(shard["condition"], shard["residual"])
            for shard in dataset.split(split).batches()
        ]
    )


def metrics_table(metrics: dict[str, Any]) -> "Table":
    r"""The printed summary of :func:`evaluate_run`'s metrics."""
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
    table.add_row("rows", f"{nll['rows']:,}")
    return table
