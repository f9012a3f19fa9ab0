"""Fine-tuning a shipped model on a user's map against training from scratch, and flying both.

On `datasets/trn-flight-moon.toml` (the Moon flight's own surfaces), `gmm.trn-loop` is
fine-tuned with its standardisation kept and refitted, and the same gmm is trained from
scratch for 20 epochs; a fixed Gaussian + background is fitted to the same rows, the fair
baseline on this map. The targets: a fine-tune reaches the scratch training's best validation
NLL in at most a quarter of its wall time, and on held-out flights over the map (new seeds of
`flights/stress/moon.toml`) its filter CEP50 is at most both the scratch model's and the
shipped model's.

Every step is skipped where its result exists, so the script resumes; the trainings can run
in two processes at once:

    OMP_NUM_THREADS=1 python benchmarks/fine_tune.py --step scratch &
    OMP_NUM_THREADS=1 python benchmarks/fine_tune.py --step tune
    OMP_NUM_THREADS=1 python benchmarks/fine_tune.py --step report

It writes `benchmarks/results/fine_tune.json` and prints its tables.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from flight import fly_seeds, load_models, moon_map, pooled_rows  # noqa: E402

from zoo.core.files import write_json  # noqa: E402
from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data import Dataset, build_dataset, load_recipe  # noqa: E402
from zoo.estimators import FilterSettings, load_flight_recipe  # noqa: E402
from zoo.export import export_run  # noqa: E402
from zoo.export.parent import load_parent  # noqa: E402
from zoo.metrics.scoring import LOG_PROB, comparison_tables  # noqa: E402
from zoo.training.scoring import evaluate_models  # noqa: E402
from zoo.training.train import TrainConfig, train  # noqa: E402

RECIPE = Path("datasets/trn-flight-moon.toml")
FLIGHT = Path("flights/stress/moon.toml")
RUNS, EXPORTS = Path("benchmarks/runs/fine_tune"), Path("benchmarks/runs/fine_tune/export")
PARENT, SHIPPED_FIXED = "gmm.trn-loop", "fixed-gaussian.trn-loop"
GMM = {"width": 128, "depth": 3, "components": 8, "background": True}
SCRATCH_EPOCHS, TUNE_EPOCHS = 20, 10
# The fine-tunes: their standardisation and peak learning rate.
TUNES = {
    "keep": ("keep", 1e-3),
    "refit": ("refit", 1e-3),
    "keep-lr3e-4": ("keep", 3e-4),
}
SEEDS = list(range(8611, 8621))


def dataset() -> Dataset:
    moon_map(FLIGHT.parent)
    recipe = load_recipe(RECIPE)
    folder = Path("datasets") / recipe.name / recipe.version
    if not (folder / "manifest.json").is_file():
        build_dataset(recipe, root=Path("datasets"), progress=False)
    return Dataset.open(folder)


def _trained(folder: Path) -> bool:
    return (folder / "train_log.jsonl").is_file() and (folder / "model.safetensors").is_file()


def scratch(data: Dataset) -> None:
    folder = RUNS / "scratch"
    if not _trained(folder):
        train(data.folder, "gmm", out=folder, config=TrainConfig(max_epochs=SCRATCH_EPOCHS),
              hyperparameters=GMM, model_id="gmm.trn-flight-moon")  # fmt: skip
    fixed = RUNS / "fixed"
    if not _trained(fixed):
        train(data.folder, "fixed-gaussian", out=fixed, hyperparameters={"background": True},
              model_id="fixed-gaussian.trn-flight-moon")  # fmt: skip


def tune(data: Dataset) -> None:
    parent = load_parent(PARENT)
    for name, (standardisation, rate) in TUNES.items():
        folder = RUNS / f"tune-{name}"
        if not _trained(folder):
            config = TrainConfig(max_epochs=TUNE_EPOCHS, learning_rate=rate)
            model_id = f"gmm.trn-flight-moon-{name}"
            train(data.folder, "gmm", out=folder, config=config, parent=parent,
                  standardisation=standardisation, model_id=model_id)  # fmt: skip


def _log(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]


def curves() -> dict:
    r"""Each training's validation NLL by epoch with its cumulative seconds, and when each
    fine-tune first reached the scratch training's best validation NLL."""
    scratch_log = _log(RUNS / "scratch")
    target = min(row["val_nll"] for row in scratch_log)
    wall = scratch_log[-1]["seconds"]
    result = {"scratch": {"log": scratch_log, "best_val_nll": target, "seconds": wall}}
    for name in TUNES:
        log = _log(RUNS / f"tune-{name}")
        reached = next((row for row in log if row["val_nll"] <= target), None)
        result[name] = {
            "log": log,
            "best_val_nll": min(row["val_nll"] for row in log),
            "seconds": log[-1]["seconds"],
            "reached_scratch_at_epoch": reached and reached["epoch"],
            "reached_scratch_seconds": reached and reached["seconds"],
            "fraction_of_scratch_time": reached and reached["seconds"] / wall,
            "met": bool(reached) and reached["seconds"] <= 0.25 * wall,
        }
    return result


def _export(run: Path) -> Path:
    out = EXPORTS / run.name
    if not (out / "manifest.json").is_file():
        export_run(run, out)
    return out


def report(data: Dataset, console: Console) -> None:
    learning = curves()
    best = min(TUNES, key=lambda name: learning[name]["best_val_nll"])
    exports = {
        "scratch": _export(RUNS / "scratch"),
        "fine-tuned": _export(RUNS / f"tune-{best}"),
        "fixed": _export(RUNS / "fixed"),
    }
    models = [PARENT, str(exports["scratch"]), str(exports["fine-tuned"]), str(exports["fixed"])]
    scored = evaluate_models([*models, SHIPPED_FIXED], data=data.folder, out=RUNS / "eval",
                             plots=False)  # fmt: skip
    for printed in comparison_tables(scored.metrics, scored.comparison):
        console.print(printed)

    # zoo eval of the scratch run through torch against its export through zoo.runtime.
    evaluate_models([RUNS / "scratch"], data=data.folder, out=RUNS / "eval-run", plots=False)
    through_torch = np.load(RUNS / "eval-run" / LOG_PROB)
    through_runtime = np.load(RUNS / "eval" / "gmm.trn-flight-moon" / LOG_PROB)
    parity = float(np.abs(through_torch - through_runtime).max())
    console.print(f"zoo eval of the export against its run: {parity:.2e} nats at most per row")

    recipe = load_flight_recipe(FLIGHT)
    flown = load_models([*models, SHIPPED_FIXED])
    settings = FilterSettings()
    per_seed = fly_seeds(recipe, SEEDS, flown, settings, console)
    rows, _ = pooled_rows(per_seed, list(flown))
    flights = Table(title=f"held-out Moon flights, seeds {SEEDS}: filter and fix")
    for column in ("model", "filter CEP50", "filter p90", "coverage", "lost", "fix CEP50"):
        flights.add_column(column, justify="left" if column == "model" else "right")
    for name, row in rows.items():
        flights.add_row(
            name,
            f"{row['filter']['cep50']:.4f}",
            f"{row['filter']['p90']:.4f}",
            f"{row['filter']['coverage_95']:.1%}",
            str(row["filter"]["lost_episodes"]),
            f"{row['fix']['cep50']:.4f}",
        )
    console.print(flights)

    tuned, scratch_id = f"gmm.trn-flight-moon-{best}", "gmm.trn-flight-moon"
    cep = {name: rows[name]["filter"]["cep50"] for name in rows}
    learning_table = Table(title="validation NLL against the scratch training's best")
    for column in ("training", "best val NLL", "seconds", "reached scratch at", "≤ 25%"):
        learning_table.add_column(column, justify="left" if column == "training" else "right")
    for name, entry in learning.items():
        at = entry.get("reached_scratch_seconds")
        learning_table.add_row(
            name,
            f"{entry['best_val_nll']:.4f}",
            f"{entry['seconds']:.0f}",
            "-" if at is None else f"{at:.0f} s ({entry['fraction_of_scratch_time']:.0%})",
            "" if name == "scratch" else ("met" if entry["met"] else "missed"),
        )
    console.print(learning_table)
    targets = {
        "time_to_scratch_nll": learning[best]["met"],
        "filter_cep50_at_most_scratch": cep[tuned] <= cep[scratch_id],
        "filter_cep50_at_most_shipped": cep[tuned] <= cep[PARENT],
        "export_against_run_within_1e-4": parity <= 1e-4,
    }
    console.print(f"best fine-tune: {best}; targets: {targets}")
    write_json(
        Path("benchmarks/results/fine_tune.json"),
        {
            "command": "python benchmarks/fine_tune.py --step report",
            "machine": describe_machine(),
            "dataset": data.identifier,
            "parent": load_parent(PARENT).record,
            "tunes": {
                name: {"standardisation": s, "learning_rate": r} for name, (s, r) in TUNES.items()
            },  # fmt: skip
            "learning": learning,
            "best_tune": best,
            "eval": scored.summary,
            "export_against_run_max_abs_nats": parity,
            "flights": {"recipe": str(FLIGHT), "seeds": SEEDS, "rows": rows},
            "targets": targets,
        },
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", choices=("scratch", "tune", "report", "all"), default="all")
    args = parser.parse_args()
    console = Console(width=160)
    data = dataset()
    if args.step in ("scratch", "all"):
        scratch(data)
    if args.step in ("tune", "all"):
        tune(data)
    if args.step in ("report", "all"):
        report(data, console)


if __name__ == "__main__":
    main()
