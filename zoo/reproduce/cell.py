r"""One cell of a table, from its dataset to its card: train (or resume), evaluate, export, time
and describe, each step skipped where the cell's folder already holds its result."""

__all__ = [
    "LOG_PROB",
    "RECORD",
    "CellTask",
    "read_record",
    "run_cell",
]

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import zoo
from zoo.core.claim import claim
from zoo.core.files import write_json
from zoo.core.run_folder import CONFIG, training_finished
from zoo.errors import InputError
from zoo.reproduce.cells import Cell

RECORD = "reproduce.json"
r"""The file of a finished cell: its settings, code version, recipe hash, metrics and times."""

LOG_PROB = "test_log_prob.npy"
r"""Every test row's log-density under the cell's model, for paired comparisons of rows."""


@dataclass(frozen=True)
class CellTask:
    r"""A cell to run, with where its dataset is and where it goes.

    Arguments:
        cell: The cell.
        dataset: The built dataset's folder.
        recipe_hash: The hash of the recipe that built it.
        folder: The cell's run folder; its export goes to ``folder/export``.
        cards: The folder of model cards.
        training: The cell's training settings, with ``--quick``'s applied.
        evaluation: Options of :func:`zoo.training.evaluate.evaluate_run`.
        bench_seconds: Time per engine that :func:`zoo.export.bench.bench` spends on each graph.
        bench_full: Whether the bench also times torch eager and a TRN frame and measures the
            loaded model's memory (all but ``--quick``, which times onnxruntime's graphs only).
    """

    cell: Cell
    dataset: Path
    recipe_hash: str
    folder: Path
    cards: Path
    training: dict[str, Any]
    evaluation: dict[str, Any]
    bench_seconds: float
    bench_full: bool

    def settings(self) -> dict[str, Any]:
        r"""What a finished cell's record must repeat for the cell to count as done."""
        return {
            **self.cell.settings(),
            "training": self.training,
            "evaluation": self.evaluation,
            "recipe_hash": self.recipe_hash,
            "code_version": zoo.__version__,
        }


def read_record(task: CellTask) -> dict[str, Any] | None:
    r"""The cell's record if it is finished with the task's settings, else ``None``."""
    record = _read(task.folder / RECORD)
    return record if record is not None and record.get("settings") == task.settings() else None


def run_cell(task: CellTask) -> dict[str, Any]:
    r"""Runs a cell to the end and returns its record (the content of ``reproduce.json``).

    A record with the same settings, recipe hash and code version means the cell is done and is
    returned as it is. Otherwise a finished training with those settings is kept, an interrupted
    one resumes, and evaluation, export, timing and card are redone.

    Raises:
        InputError: The folder holds a run of other settings, data or code version.
    """
    import torch

    torch.set_num_threads(1)
    record = read_record(task)
    if record is not None:
        return record
    with claim(task.folder, "zoo reproduce"):
        return _run(task)


def _run(task: CellTask) -> dict[str, Any]:
    start = time.perf_counter()
    trained = _train(task)
    steps = {"train": time.perf_counter() - start}
    record = {
        "table_cell": {"column": task.cell.column, "name": task.cell.name},
        "model_id": task.cell.model_id,
        "paper_row": task.cell.paper_row,
        "note": task.cell.note,
        "settings": task.settings(),
        **trained,
    }
    record.update(_evaluate(task, steps))
    record["seconds"] = steps
    write_json(task.folder / RECORD, record)
    return record


def _train(task: CellTask) -> dict[str, Any]:
    r"""Trains the cell's run (an ensemble's members, then the ensemble of them), resumes it,
    or keeps it where it is finished."""
    from zoo.training.train import TrainConfig

    cell = task.cell
    if not cell.seeds:
        _train_run(task, task.folder, cell.family, TrainConfig(**task.training), cell.model_id)
        return _trained([task.folder])
    members = [task.folder / "members" / f"seed{seed}" for seed in range(cell.seeds)]
    for seed, member in enumerate(members):
        config = TrainConfig(**{**task.training, "seed": seed})
        _train_run(
            task, member, cell.member_family, config, f"{cell.name}.seed{seed}.{cell.column}"
        )
    _combine(task, members)
    return _trained(members)


def _train_run(task: CellTask, folder: Path, family: str, config: Any, model_id: str) -> None:
    r"""Trains one run of the cell into ``folder``, resuming it or keeping it if finished."""
    from zoo.training.train import train

    resume = False
    if (folder / CONFIG).exists():
        if not _same_run(folder, task, family, config, model_id):
            raise InputError(
                f"{folder} holds a run of other settings, data or code version than cell "
                f"{task.cell.model_id}; move it away to train the cell again"
            )
        if training_finished(folder):
            return
        resume = True
    train(
        task.dataset,
        family,
        out=folder,
        config=config,
        hyperparameters=task.cell.hyperparameters,
        resume=resume,
        progress=False,
        model_id=model_id,
    )


def _combine(task: CellTask, members: list[Path]) -> None:
    r"""The equal-weight ensemble of the members in the cell's folder, kept if it is there."""
    from zoo.training.ensemble import make_ensemble

    if (task.folder / CONFIG).exists():
        run = json.loads((task.folder / CONFIG).read_text())
        runs = [member["run"] for member in run["training"].get("members", ())]
        if runs != [str(member.resolve()) for member in members] or run["code_version"] != (
            zoo.__version__
        ):
            raise InputError(
                f"{task.folder} holds another ensemble than cell {task.cell.model_id}; move "
                "it away to make the cell again"
            )
        return
    make_ensemble(members, task.folder, model_id=task.cell.model_id)


def _same_run(folder: Path, task: CellTask, family: str, config: Any, model_id: str) -> bool:
    r"""Whether a run folder was trained as the cell: family, settings, data and code version."""
    run = json.loads((folder / CONFIG).read_text())
    training = {k: v for k, v in run["training"].items() if k != "rows_outside_bounds_dropped"}
    # A streamed split records the streams it resolved: one, for a cell's single process.
    if config.streams is None and training.get("streams") == 1:
        training["streams"] = None
    hyperparameters = run["hyperparameters"]
    return (
        run["family"] == family
        and run["model_id"] == model_id
        and run["dataset"]["recipe_hash"] == task.recipe_hash
        and run["code_version"] == zoo.__version__
        and training == dataclasses.asdict(config)
        and all(hyperparameters.get(k) == v for k, v in task.cell.hyperparameters.items())
    )


def _trained(folders: list[Path]) -> dict[str, Any]:
    r"""The epochs (the most of any run) and training seconds (all runs') their logs
    recorded."""
    last = [json.loads((f / "train_log.jsonl").read_text().splitlines()[-1]) for f in folders]
    return {
        "epochs": max(line["epoch"] for line in last),
        "train_seconds": sum(line["seconds"] for line in last),
    }


def _evaluate(task: CellTask, steps: dict[str, float]) -> dict[str, Any]:
    r"""Scores, exports, times and describes the cell's run; records each step's seconds."""
    from zoo.data import Dataset
    from zoo.export import export_run
    from zoo.export.bench import bench
    from zoo.registry.card import write_model_card
    from zoo.training.checkpoint import load_model
    from zoo.training.evaluate import evaluate_run, split_log_prob

    run, export = task.folder, task.folder / "export"
    start = time.perf_counter()
    metrics = evaluate_run(run, data=task.dataset, **task.evaluation)
    log_prob = split_log_prob(load_model(run), Dataset.open(task.dataset), "test")
    np.save(run / LOG_PROB, log_prob.astype(np.float64))
    steps["evaluate"] = time.perf_counter() - start

    start = time.perf_counter()
    export_run(run, out=export)
    steps["export"] = time.perf_counter() - start
    start = time.perf_counter()
    write_json(
        export / "bench.json",
        bench(
            export,
            torch_eager=task.bench_full,
            seconds=task.bench_seconds,
            memory=task.bench_full,
            frames=task.bench_full,
        ),
    )
    steps["bench"] = time.perf_counter() - start
    write_model_card(run, export, out=task.cards / f"{task.cell.model_id}.md")
    return {"metrics": _summary(metrics)}


def _summary(metrics: dict[str, Any]) -> dict[str, Any]:
    r"""The metrics a table shows; the full ones stay in the run's ``metrics.json``."""
    keys = ("nll", "hellinger", "marginal_hellinger", "factors", "epistemic")
    summary = {key: metrics.get(key) for key in keys}
    calibration = metrics.get("calibration")
    if calibration is not None:
        summary["calibration"] = calibration
    return summary


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
