"""The sged-mixture against the gmm and the flow on the TRN surfaces: NLL, epoch time, latency.

Reads the Table II cells `zoo reproduce table2` leaves under --root (`trn-synthetic/<row>/`):
the paired NLL difference of each model to the sged-mixture, row by row over the 10,000 test
rows (`test_log_prob.npy`), with its standard error and how many SE it is. Then, on a quiet
machine and one thread, one training at a time: the seconds of an epoch of each family with its
cell's settings (the median of --epochs epochs after the first, on the cell's dataset), and the
batch-1 `log_prob` latency of each cell's export with `zoo.export.bench.bench`, all exports
measured in the same run. Prints a table and writes benchmarks/results/sged_mixture_trn.json.

    python benchmarks/sged_mixture_trn.py [--root runs/reproduce] [--rows gmm-k3 gmm flow]
"""

import argparse
import json
import math
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from train_families import machine

from zoo.core.run_folder import LOG
from zoo.export.bench import bench
from zoo.reproduce import TABLES
from zoo.reproduce.cell import LOG_PROB
from zoo.training.train import TrainConfig, train

COLUMN = "trn-synthetic"
MODEL = "sged-mixture"


def paired(model: Path, other: Path) -> dict[str, float]:
    r"""How far the model's NLL is below the other's: the other's minus the model's, paired
    over the rows both score (``test_log_prob.npy`` holds log densities)."""
    difference = np.load(model) - np.load(other)
    difference = difference[np.isfinite(difference)]
    se = float(difference.std(ddof=1) / math.sqrt(len(difference)))
    mean = float(difference.mean())
    return {"nll_below": mean, "se": se, "standard_errors": mean / se, "rows": len(difference)}


def epoch_seconds(cell, dataset: Path, epochs: int) -> float:
    r"""The median seconds of an epoch after the first, with the cell's settings."""
    with tempfile.TemporaryDirectory() as scratch:
        run = Path(scratch) / "run"
        config = TrainConfig(max_epochs=epochs + 1)
        train(dataset, cell.family, out=run, config=config, hyperparameters=cell.hyperparameters)
        log = [json.loads(line) for line in (run / LOG).read_text().splitlines()]
    elapsed = [entry["seconds"] for entry in log]
    return statistics.median(b - a for a, b in zip(elapsed, elapsed[1:], strict=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("runs/reproduce"))
    parser.add_argument("--rows", nargs="+", default=["gmm-k3", "gmm", "flow"])
    parser.add_argument("--epochs", type=int, default=2, help="timed epochs per family")
    parser.add_argument("--seconds", type=float, default=1.0, help="per latency measurement")
    parser.add_argument("--data", type=Path, default=Path("datasets/trn-synthetic/1.0.0"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/sged_mixture_trn.json")
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    cells = {c.name: c for c in TABLES["table2"].cells if c.column == COLUMN}
    folders = {name: args.root / COLUMN / name for name in [MODEL, *args.rows]}
    results = []
    for name, folder in folders.items():
        cell = cells[name]
        log = (folder / LOG).read_text().splitlines()
        timings = bench(folder / "export", threads=1, seconds=args.seconds, torch_eager=False)
        log_prob = next(row for row in timings["graphs"] if row["graph"] == "log_prob")
        results.append(
            {
                "row": name,
                "family": cell.family,
                "hyperparameters": cell.hyperparameters,
                "epochs": len(log),
                "seconds_per_epoch": epoch_seconds(cell, args.data, args.epochs),
                "log_prob_batch1_us": log_prob["batch1"]["onnxruntime"]["median_us"],
                "paired": None
                if name == MODEL
                else paired(folders[MODEL] / LOG_PROB, folder / LOG_PROB),
            }
        )
        Console().print(f"{name}: {results[-1]}")

    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps({"machine": machine(1, 1), "column": COLUMN, "results": results}, indent=2)
        + "\n"
    )
    table = Table(title=f"{MODEL} against the others on {COLUMN}, one thread")
    for column in ("row", "sged-mixture's NLL below ± SE", "SE", "s / epoch", "log_prob b=1 µs"):
        table.add_column(column, justify="left" if column == "row" else "right")
    for row in results:
        pair = row["paired"]
        table.add_row(
            row["row"],
            f"{pair['nll_below']:.4f} ± {pair['se']:.4f}" if pair else "—",
            f"{pair['standard_errors']:.1f}" if pair else "—",
            f"{row['seconds_per_epoch']:.1f}",
            f"{row['log_prob_batch1_us']:.1f}",
        )
    Console().print(table)
    Console().print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
