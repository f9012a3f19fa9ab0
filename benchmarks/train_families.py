"""Every family trained and evaluated on Table I datasets: NLL, gap to the truth, Hellinger, time.

Builds each dataset from its committed recipe if it is not built yet, trains every family with
`zoo.training.train.train` and the settings of SETTINGS below, scores it with
`zoo.training.evaluate.evaluate_run` on the test split, prints a table and writes
benchmarks/results/train_families.json. Each training runs in its own process on one thread;
`--jobs 2` runs two at once, one per core, so a reported time is what one core takes. `--seeds`
lists the seeds to train, with the same settings, to count runs whose loss became non-finite; every
seed is scored, the table shows seed 0's metrics and the gap's spread over seeds, and `--score-
only` scores run folders an earlier run left (a rescored seed counts among the trained ones where
its folder shows a run with the same settings that reached its end). A run merges into the JSON: it
replaces the rows of the datasets and families it trains, and adds its seeds to a row's earlier
ones where the settings are the same, so the NaN count can grow in parts.

    python benchmarks/train_families.py [--datasets scalar-k1 scalar-k2] [--families gmm flow]
    python benchmarks/train_families.py --families gmm --seeds 1 2 3 4
"""

import argparse
import dataclasses
import json
import multiprocessing
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.core.run_folder import CONFIG, LOG, training_finished
from zoo.data import build_dataset, load_recipe
from zoo.models import FAMILIES
from zoo.reproduce import TABLES
from zoo.training.evaluate import evaluate_run
from zoo.training.train import TrainConfig, TrainingDiverged, train

RECIPES = Path(__file__).parent.parent / "datasets"

# (family, K) -> (optimisation settings, family hyper-parameters): those of Table I's scalar
# columns in zoo reproduce, where their choice is explained.
SETTINGS: dict[tuple[str, int], tuple[dict[str, Any], dict[str, Any]]] = {
    (cell.family, K): (cell.training, cell.hyperparameters)
    for K, column in ((1, "scalar-k1"), (2, "scalar-k2"))
    for cell in TABLES["table1"].cells
    if cell.column == column
}


def dataset_folder(name: str, root: Path) -> Path:
    recipe = load_recipe(RECIPES / f"{name}.toml")
    return build_dataset(recipe, root=root, workers=2, progress=False, cards_dir=None).folder


def run_folder(runs: Path, family: str, dataset: str, seed: int) -> Path:
    r"""The folder of one training of the benchmark."""
    return runs / f"{family}.{dataset}.seed{seed}"


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    r"""Trains (unless ``score_only``) and evaluates one family in a worker on one thread."""
    torch.set_num_threads(1)
    run = run_folder(Path(task["runs"]), task["family"], task["dataset"], task["seed"])
    overrides, hyperparameters = SETTINGS[(task["family"], task["K"])]
    config = TrainConfig(**{**overrides, "seed": task["seed"]})
    if task["score_only"]:
        # The time and epochs the run's own log recorded.
        log = (run / LOG).read_text().splitlines()
        trained = {
            "train_seconds": json.loads(log[-1])["seconds"],
            "epochs": len(log),
            "finished": finished(run, config),
        }
    else:
        # The benchmark's own folder from an earlier run of it, which this row replaces.
        shutil.rmtree(run, ignore_errors=True)
        start = time.perf_counter()
        try:
            result = train(
                task["folder"],
                task["family"],
                out=run,
                config=config,
                hyperparameters=hyperparameters,
                progress=False,
            )
        except TrainingDiverged:
            return {**task, "diverged": True}
        trained = {"train_seconds": time.perf_counter() - start, "epochs": result.epochs}
    metrics = evaluate_run(run, plots=task["seed"] == 0)
    return {**task, **trained, "diverged": False, "metrics": metrics}


def finished(run: Path, config: TrainConfig) -> bool:
    r"""Whether a run folder holds a training with ``config`` that reached its end: the last
    epoch of its schedule, or an early stop. A non-finite loss stops a run before either."""
    training = json.loads((run / CONFIG).read_text())["training"]
    settings = dataclasses.asdict(config)
    same = {key: training.get(key) for key in settings} == settings
    return same and training_finished(run)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["scalar-k1", "scalar-k2"])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES))
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[0], help="seeds to train and score"
    )
    parser.add_argument("--jobs", type=int, default=2, help="trainings at once, one core each")
    parser.add_argument(
        "--score-only",
        action="store_true",
        help="score the run folders an earlier run left; time and epochs from their logs",
    )
    parser.add_argument("--root", type=Path, default=Path("datasets"))
    parser.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/train_families.json")
    )
    args = parser.parse_args()

    tasks = []
    for name in args.datasets:
        folder = dataset_folder(name, args.root)
        K = load_recipe(RECIPES / f"{name}.toml").K
        for family in args.families:
            for seed in args.seeds:
                tasks.append(
                    {
                        "dataset": name,
                        "K": K,
                        "family": family,
                        "seed": seed,
                        "folder": str(folder),
                        "runs": str(args.runs),
                        "score_only": args.score_only,
                    }
                )
    # The longest trainings first, so that the two cores finish together.
    tasks.sort(key=lambda task: -SETTINGS[(task["family"], task["K"])][0].get("max_epochs", 0))
    done = []
    context = multiprocessing.get_context("spawn")
    with context.Pool(args.jobs, maxtasksperchild=1) as pool, Progress() as progress:
        bar = progress.add_task("trainings", total=len(tasks))
        for outcome in pool.imap_unordered(run_one, tasks):
            done.append(outcome)
            progress.advance(bar)
    earlier = json.loads(args.json.read_text())["results"] if args.json.exists() else []
    results = merge(earlier, summarise(done, machine(args.jobs)))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"results": results}, indent=2))
    print_table(results)


def summarise(done: list[dict], machine: dict) -> list[dict]:
    r"""One row per dataset and family: the seeds trained, those that diverged, every scored
    seed's gap and, from seed 0, the metrics, time and epochs."""
    results = []
    for name, family, K in sorted({(r["dataset"], r["family"], r["K"]) for r in done}):
        runs = [r for r in done if r["dataset"] == name and r["family"] == family]
        overrides, hyperparameters = SETTINGS[(family, K)]
        row = {
            "dataset": name,
            "family": family,
            "settings": {"training": overrides, "hyperparameters": hyperparameters},
            "seeds": sorted(r["seed"] for r in runs if not r["score_only"] or r["finished"]),
            "diverged_seeds": sorted(r["seed"] for r in runs if r["diverged"]),
            "gaps": {
                str(r["seed"]): r["metrics"]["nll"]["gap"]
                for r in runs
                if not r["diverged"] and r["metrics"]["nll"].get("gap") is not None
            },
        }
        first = next((r for r in runs if r["seed"] == 0 and not r["diverged"]), None)
        if first is not None:
            row["metrics"] = first["metrics"]
            row.update(train_seconds=first["train_seconds"], epochs=first["epochs"])
            # A rescored run's log gives its time, not how many trainings ran beside it.
            row["machine"] = (
                {**machine, "trainings_at_once": None} if first["score_only"] else machine
            )
        results.append(row)
    return results


def merge(earlier: list[dict], new: list[dict]) -> list[dict]:
    r"""The earlier rows with the new ones in place of those of the same dataset and family; a
    row with the same settings keeps what the new one lacks and the union of both's seeds."""
    rows = {(row["dataset"], row["family"]): row for row in earlier}
    for row in new:
        old = rows.get((row["dataset"], row["family"]))
        if old is not None and old["settings"] == row["settings"]:
            row = {
                **old,
                **row,
                "seeds": sorted(set(old["seeds"]) | set(row["seeds"])),
                "diverged_seeds": sorted(set(old["diverged_seeds"]) | set(row["diverged_seeds"])),
                "gaps": {**old.get("gaps", {}), **row["gaps"]},
            }
        rows[(row["dataset"], row["family"])] = row
    order = list(FAMILIES)
    return sorted(rows.values(), key=lambda row: (row["dataset"], order.index(row["family"])))


def machine(jobs: int, threads: int = 1) -> dict:
    return {
        **describe_machine(),
        "torch": torch.__version__,
        "threads_per_training": threads,
        "trainings_at_once": jobs,
    }


def seed_spread(gaps: dict[str, float]) -> str:
    r"""Mean ± standard deviation of the seeds' gaps, and how many."""
    if len(gaps) < 2:
        return ""
    values = list(gaps.values())
    return f"{statistics.mean(values):.4f} ± {statistics.stdev(values):.4f} ({len(values)})"


def print_table(results: list[dict]) -> None:
    table = Table(title="families on Table I datasets (test split)")
    columns = (
        "dataset",
        "family",
        "NLL ± SE",
        "gap ± SE",
        "gap over seeds",
        "Hellinger",
        "train",
        "NaN seeds",
    )
    for column in columns:
        table.add_column(column, justify="left" if column in ("dataset", "family") else "right")
    for row in results:
        metrics = row.get("metrics")
        if metrics is None:
            why = "diverged" if 0 in row["diverged_seeds"] else "seed 0 not trained"
            table.add_row(row["dataset"], row["family"], why, "", "", "", "", "")
            continue
        nll, hellinger = metrics["nll"], metrics.get("hellinger")
        # A bounded family's NLL is over its in-bounds rows (the others have no -inf rows).
        mean, error = nll["nll_finite"], nll["nll_finite_se"]
        table.add_row(
            row["dataset"],
            row["family"],
            f"{mean:.4f} ± {error:.4f}",
            f"{nll['gap']:.4f} ± {nll['gap_se']:.4f}" if nll.get("gap") is not None else "n/a",
            seed_spread(row.get("gaps", {})),
            f"{hellinger['mean']:.4f}" if hellinger else "n/a",
            f"{row['train_seconds'] / 60:.1f} min ({row['epochs']} ep)",
            f"{len(row['diverged_seeds'])} / {len(row['seeds'])}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
