"""Seconds per training epoch of every family, and the training time they project.

Trains each family for a few epochs on each dataset, one training at a time, and reads the
seconds of every epoch after the first from its train log; multiplies the median by the epochs
of `train_families.SETTINGS` to project the time of the benchmark's full training on a quiet
machine with --threads threads (1 by default: one core; 2 is the issue's budget of two cores).
Prints a table and writes benchmarks/results/epoch_seconds.json (or --json).

    python benchmarks/epoch_seconds.py [--datasets scalar-k1 scalar-k2] [--epochs 3] [--threads 1]
"""

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table
from train_families import RECIPES, SETTINGS, dataset_folder, machine

from zoo.core.run_folder import LOG
from zoo.data import load_recipe
from zoo.models import FAMILIES
from zoo.training.train import TrainConfig, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["scalar-k1", "scalar-k2"])
    parser.add_argument(
        "--families", nargs="+", default=[f for f in FAMILIES if f != "fixed-gaussian"]
    )
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each training")
    parser.add_argument("--root", type=Path, default=Path("datasets"))
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/epoch_seconds.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    results = []
    for name in args.datasets:
        folder = dataset_folder(name, args.root)
        K = load_recipe(RECIPES / f"{name}.toml").K
        for family in args.families:
            overrides, hyperparameters = SETTINGS[(family, K)]
            with tempfile.TemporaryDirectory() as scratch:
                run = Path(scratch) / "run"
                config = TrainConfig(max_epochs=args.epochs)
                train(folder, family, out=run, config=config, hyperparameters=hyperparameters)
                log = [json.loads(line) for line in (run / LOG).read_text().splitlines()]
            elapsed = [entry["seconds"] for entry in log]
            per_epoch = statistics.median(
                b - a for a, b in zip(elapsed, elapsed[1:], strict=False)
            )
            epochs = overrides.get("max_epochs", TrainConfig.max_epochs)
            results.append(
                {
                    "dataset": name,
                    "family": family,
                    "seconds_per_epoch": per_epoch,
                    "benchmark_epochs": epochs,
                    "projected_minutes": per_epoch * epochs / 60,
                }
            )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps({"machine": machine(1, args.threads), "results": results}, indent=2)
    )
    table = Table(title=f"seconds per epoch, {args.threads} thread(s)")
    for column in ("dataset", "family", "s / epoch", "epochs", "projected"):
        table.add_column(column, justify="left" if column in ("dataset", "family") else "right")
    for row in results:
        table.add_row(
            row["dataset"],
            row["family"],
            f"{row['seconds_per_epoch']:.2f}",
            str(row["benchmark_epochs"]),
            f"{row['projected_minutes']:.1f} min",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
