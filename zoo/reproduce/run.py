r"""``zoo reproduce``: build a table's datasets, run its cells (resuming finished ones) and write
the table beside the paper's values."""

__all__ = [
    "QUICK_SPLITS",
    "ReproduceResult",
    "column_recipe",
    "reproduce",
    "select_cells",
]

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zoo
from zoo.core.files import write_json
from zoo.core.interrupt import Interrupted
from zoo.core.machine import describe_machine
from zoo.core.pool import task_pool
from zoo.data import build_dataset, load_recipe
from zoo.data.recipe import Recipe
from zoo.errors import InputError
from zoo.reproduce.cell import CellTask, read_record, run_cell
from zoo.reproduce.cells import TABLES, Cell, Table
from zoo.reproduce.tables import table_json, table_markdown

RECIPES = Path(__file__).resolve().parent.parent.parent / "datasets"

QUICK_SPLITS = {"train": 2000, "val": 500, "test": 500}
r"""The splits of ``--quick``'s datasets: enough rows to run every step, not to learn."""

# --quick: two epochs, metrics on few rows and samples, a bench of onnxruntime's graphs alone
# (no torch, TRN frame or loaded model's memory).
_QUICK_TRAINING = {"max_epochs": 2, "patience": 2}
_QUICK_SEEDS = 2
r"""The members of each ensemble under ``--quick``: two test the ensemble's path as five do."""
# --quick's flows and discretized models are small: the same code, where the full sizes made
# their exports and benches half of the quick tables' time.
_QUICK_HYPERPARAMETERS = {"flow": {"transforms": 2, "hidden": 32}, "discretized": {"bins": 15}}
_QUICK_EVALUATION = {"calibration_rows": 100, "samples": 200}
_BENCH_SECONDS = {False: 0.5, True: 0.01}


@dataclass(frozen=True)
class ReproduceResult:
    r"""What ``zoo reproduce`` wrote: the table's JSON and Markdown, and its records."""

    json: Path
    markdown: Path
    table: dict[str, Any]


def select_cells(table: Table, columns: list[str] | None, rows: list[str] | None) -> list[Cell]:
    r"""The table's cells of the given columns and rows; all of them by default. A row is
    picked by its name (``gmm`` is that row, not ``gmm-k3``), or by a family that names no row
    (``ensemble``: every ensemble row).

    Raises:
        InputError: A column or row the table does not have.
    """
    for asked, known, what in (
        (columns, table.columns, "column"),
        (rows, sorted({c.name for c in table.cells} | {c.family for c in table.cells}), "row"),
    ):
        unknown = sorted(set(asked or ()) - set(known))
        if unknown:
            raise InputError(
                f"{table.name} has no {what} {', '.join(unknown)}; choose from {', '.join(known)}"
            )
    names = {cell.name for cell in table.cells}
    # A row's name picks that row alone; a family that names no row picks its rows.
    families = {row for row in rows or () if row not in names}
    return [
        cell
        for cell in table.cells
        if (not columns or cell.column in columns)
        and (not rows or cell.name in rows or cell.family in families)
    ]


def column_recipe(column: str, quick: bool) -> Recipe:
    r"""The committed recipe of a column's dataset; with ``quick``, its tiny variant
    ``<name>-quick`` of :data:`QUICK_SPLITS`."""
    recipe = load_recipe(RECIPES / f"{column}.toml")
    if not quick:
        return recipe
    return dataclasses.replace(
        recipe,
        name=f"{recipe.name}-quick",
        splits=QUICK_SPLITS,
        shard_rows=min(recipe.shard_rows, 1000),
    )


def reproduce(
    name: str,
    root: Path = Path("runs/reproduce"),
    columns: list[str] | None = None,
    rows: list[str] | None = None,
    workers: int = 1,
    quick: bool = False,
    data_root: Path = Path("datasets"),
    results: Path = Path("cards/results"),
    cards: Path = Path("cards/models"),
    command: str = "",
) -> ReproduceResult:
    r"""Reproduces one of the paper's tables.

    Builds each column's dataset from its committed recipe, then runs every selected cell with
    :func:`zoo.reproduce.cell.run_cell` (train, evaluate, export, time, card), ``workers`` cells
    at a time on one thread each, the longest first. A cell whose folder records the same
    settings, recipe hash and code version is not run again, and an interrupted training
    resumes, so a rerun continues where a run stopped. The table covers every cell of the
    table that has a record, selected now or before, and keeps the cells of the table
    already in ``results`` of which ``root`` holds no record (run on another machine).

    Arguments:
        name: ``table1`` or ``table2``.
        root: Folder of the cells, ``<root>/<column>/<row>/``.
        columns: The columns to run, all by default.
        rows: The rows to run, by name or family, all by default.
        workers: Cells run at once.
        quick: Tiny datasets (:data:`QUICK_SPLITS`, named ``<name>-quick``) and two epochs: a
            test of the path, never a result. Datasets, cards and the table then all go under
            ``root``.
        data_root: Folder of the datasets.
        results: Folder of ``<name>.md`` and ``<name>.json``.
        cards: Folder of the model cards.
        command: The command line, for the table's header.

    Raises:
        InputError: An unknown table, column or row; a dataset folder or cell folder that holds
            another recipe's build or another run.
    """
    if name not in TABLES:
        raise InputError(f"no table {name!r}; choose from {', '.join(TABLES)}")
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    table = TABLES[name]
    selected = select_cells(table, columns, rows)
    if quick:
        data_root, results, cards = root / "datasets", root / "results", root / "cards"

    start = time.perf_counter()
    built, datasets = {}, {}
    for column in table.columns:
        recipe = column_recipe(column, quick)
        datasets[column] = f"{recipe.name}@{recipe.version}"
        folder = data_root / recipe.name / recipe.version
        if any(cell.column == column for cell in selected):
            dataset_cards = None if quick else Path("cards/datasets")
            build_dataset(recipe, root=data_root, workers=workers, cards_dir=dataset_cards)
        if (folder / "manifest.json").exists():
            built[column] = (folder, recipe.hash)

    tasks = [
        _task(cell, built[cell.column], root, cards, table, quick)
        for cell in table.cells
        if cell.column in built
    ]
    chosen = {(cell.column, cell.name) for cell in selected}
    todo = [task for task in tasks if (task.cell.column, task.cell.name) in chosen]
    # The longest trainings first, so that the workers finish together.
    todo.sort(key=lambda task: -task.training.get("max_epochs", 0) * task.cell.trainings)
    try:
        _run(todo, workers)
    except Interrupted as stop:
        done = sum(read_record(task) is not None for task in todo)
        raise Interrupted(
            stop.signum,
            f"{done} of {len(todo)} cells finished under {root}, the others keep their last "
            "checkpoints; the same command resumes them",
        ) from None

    records: dict[str, list[dict[str, Any]]] = {}
    folders: dict[str, dict[str, Path]] = {}
    for task in tasks:
        record = read_record(task)
        if record is not None:
            records.setdefault(task.cell.column, []).append(record)
            folders.setdefault(task.cell.column, {})[task.cell.name] = task.folder
    result = table_json(table, records, folders)
    for column, entry in result["columns"].items():
        entry["dataset"] = datasets[column]
    json_path, markdown_path = results / f"{name}.json", results / f"{name}.md"
    _keep_earlier_cells(result, json_path, table)
    machine = describe_machine()
    result.update(
        machine=machine,
        code_version=zoo.__version__,
        quick=quick,
        command=command,
        wall_seconds=time.perf_counter() - start,
    )
    results.mkdir(parents=True, exist_ok=True)
    write_json(json_path, result)
    figures = _calibration_figures(result, results)
    markdown_path.write_text(table_markdown(result, command, machine, figures))
    return ReproduceResult(json_path, markdown_path, result)


def _keep_earlier_cells(result: dict[str, Any], path: Path, table: Table) -> None:
    r"""Keeps the cells of the table already written at ``path`` that this root holds no
    record of, each with the command and machine that wrote it, so that a cell run elsewhere
    (or before) stays in the table: a whole column, or the rows of a column that this root
    holds other rows of, when they were scored on the same version of its dataset. A cell with
    a record here is this root's alone."""
    if not path.is_file():
        return
    earlier = json.loads(path.read_text())
    if earlier.get("quick") or earlier.get("table") != table.name:
        return
    by = {"command": earlier.get("command"), "machine": earlier.get("machine")}
    merged = {}
    for column in table.columns:
        now, before = result["columns"].get(column), earlier.get("columns", {}).get(column)
        if now is None and before is not None:
            before.setdefault("written_by", by)
            merged[column] = before
        elif now is not None:
            merged[column] = now
            if before is not None and before.get("dataset") == now["dataset"]:
                now["rows"] = _merged_rows(table, column, now["rows"], before, by)
    result["columns"] = merged


def _merged_rows(
    table: Table,
    column: str,
    rows: list[dict[str, Any]],
    before: dict[str, Any],
    by: dict[str, Any],
) -> list[dict[str, Any]]:
    r"""This run's rows of a column and the earlier rows of cells it has no record of, in the
    table's order; each earlier row says who wrote it."""
    ours = {row["name"]: row for row in rows}
    theirs = {row["name"]: row for row in before.get("rows", ())}
    merged = []
    for cell in table.cells:
        if cell.column != column:
            continue
        if cell.name in ours:
            merged.append(ours[cell.name])
        elif cell.name in theirs:
            row = theirs[cell.name]
            row.setdefault("written_by", before.get("written_by", by))
            merged.append(row)
    return merged


def _calibration_figures(result: dict[str, Any], results: Path) -> dict[str, str]:
    r"""One reliability diagram per column of every model that has a calibration; the PNGs'
    names by column."""
    from zoo.metrics.plots import plot_calibration_curves

    figures = {}
    for column, data in result["columns"].items():
        curves = {
            row["name"]: row["calibration"] for row in data["rows"] if row.get("calibration")
        }
        if curves:
            name = f"{result['table']}-{column}-calibration.png"
            plot_calibration_curves(curves, results / name, f"{column}: probability calibration")
            figures[column] = name
    return figures


def _task(
    cell: Cell, dataset: tuple[Path, str], root: Path, cards: Path, table: Table, quick: bool
) -> CellTask:
    training = {**cell.training, **_QUICK_TRAINING} if quick else dict(cell.training)
    if quick and cell.family in _QUICK_HYPERPARAMETERS:
        small = {**cell.hyperparameters, **_QUICK_HYPERPARAMETERS[cell.family]}
        cell = dataclasses.replace(cell, hyperparameters=small)
    if quick and cell.seeds > _QUICK_SEEDS:
        note = cell.note.replace(f"{cell.seeds} seeds", f"{_QUICK_SEEDS} seeds", 1)
        cell = dataclasses.replace(cell, seeds=_QUICK_SEEDS, note=note)
    evaluation = {**table.evaluation, **(_QUICK_EVALUATION if quick else {})}
    return CellTask(
        cell=cell,
        dataset=dataset[0],
        recipe_hash=dataset[1],
        folder=root / cell.column / cell.name,
        cards=cards,
        training=training,
        evaluation=evaluation,
        bench_seconds=_BENCH_SECONDS[quick],
        bench_full=not quick,
    )


def _run(tasks: list[CellTask], workers: int) -> None:
    r"""Runs the cells, in this process or in a pool of ``workers`` processes."""
    from rich.progress import Progress

    with Progress() as progress:
        bar = progress.add_task("cells", total=len(tasks))
        # One cell per worker process, started fresh. On a stop or an error the pool is
        # stopped at once: each worker ends its cell with its checkpoints whole, and a rerun
        # resumes it.
        with task_pool(run_cell, tasks, workers, fresh_workers=True) as finished:
            for _ in finished:
                progress.advance(bar)
