"""Every family trained and evaluated on Table I datasets: NLL, gap to the truth, Hellinger, time.

Builds each dataset from its committed recipe if it is not built yet, trains every family with
`zoo.train.train`, scores it with `zoo.evaluate.evaluate_run` on the test split, prints a
table and writes benchmarks/results/train_families.json. With --seeds N every family is also
trained with seeds 1..N-1 to count runs whose loss became non-finite.

    python benchmarks/train_families.py [--datasets scalar-k1 scalar-k2] [--families gmm flow]
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from zoo.data import build_dataset, load_recipe
from zoo.evaluate import evaluate_run
from zoo.models import FAMILIES
from zoo.train import TrainConfig, TrainingDiverged, train

RECIPES = Path(__file__).parent.parent / "datasets"


def dataset_folder(name: str, root: Path) -> Path:
    recipe = load_recipe(RECIPES / f"{name}.toml")
    return build_dataset(recipe, root=root, workers=2, progress=False, cards_dir=None).folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["scalar-k1", "scalar-k2"])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES))
    parser.add_argument("--max-epochs", type=int, default=TrainConfig.max_epochs)
    parser.add_argument("--seeds", type=int, default=1, help="seeds per family for the NaN count")
    parser.add_argument("--root", type=Path, default=Path("datasets"))
    parser.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/train_families.json")
    )
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)

    results = []
    for name in args.datasets:
        folder = dataset_folder(name, args.root)
        for family in args.families:
            row = {"dataset": name, "family": family, "diverged_seeds": 0}
            for seed in range(args.seeds):
                run = args.runs / f"{family}.{name}.seed{seed}"
                config = TrainConfig(max_epochs=args.max_epochs, seed=seed)
                start = time.perf_counter()
                try:
                    result = train(folder, family, out=run, config=config, progress=seed == 0)
                except TrainingDiverged:
                    row["diverged_seeds"] += 1
                    continue
                if seed == 0:
                    row["train_seconds"] = time.perf_counter() - start
                    row["epochs"] = result.epochs
                    row["metrics"] = evaluate_run(run, plots=True)
            results.append(row)
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
    print_table(results)


def machine() -> dict:
    cpu = platform.processor()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


def print_table(results: list[dict]) -> None:
    table = Table(title="families on Table I datasets (test split)")
    for column in ("dataset", "family", "NLL ± SE", "gap ± SE", "Hellinger", "train", "NaN"):
        table.add_column(column, justify="left" if column in ("dataset", "family") else "right")
    for row in results:
        metrics = row.get("metrics")
        if metrics is None:
            table.add_row(row["dataset"], row["family"], "diverged", "", "", "", "")
            continue
        nll, hellinger = metrics["nll"], metrics.get("hellinger")
        # A bounded family's NLL is over its in-bounds rows (the others have no -inf rows).
        mean, error = nll["nll_finite"], nll["nll_finite_se"]
        table.add_row(
            row["dataset"],
            row["family"],
            f"{mean:.4f} ± {error:.4f}",
            f"{nll['gap']:.4f} ± {nll['gap_se']:.4f}" if nll.get("gap") is not None else "n/a",
            f"{hellinger['mean']:.4f}" if hellinger else "n/a",
            f"{row['train_seconds'] / 60:.1f} min ({row['epochs']} ep)",
            f"{row['diverged_seeds']}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
