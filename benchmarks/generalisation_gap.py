"""Whether a trained family is limited by its fit or by the data: its gap to the truth on
training rows against test rows, and the test gap of ensembles of its seeds.

Reads the run folders benchmarks/train_families.py leaves, of the --seeds that have one. For
the first it gives the paired gap NLL_model - NLL_true on the first --rows training rows and on
the test rows: a training gap far below the test gap means the model fits draws of the training
set that the truth does not have. For m = 1 .. M seeds it gives the test gap of their
equal-weight mixture, log (1/m) sum_i p_i: what averaging out the seeds' own variance buys,
and its log density above the first run's, paired row by row, with its standard error.
Rows where a bounded model gives -inf are left out, as in `zoo eval`. Prints a table and writes
benchmarks/results/generalisation_gap.json.

    python benchmarks/generalisation_gap.py [--datasets scalar-k1 scalar-k2] [--families gmm flow]

A family's runs are the folders <family>.<dataset>.seed<k> under --runs; a table's other rows
(gmm-500) are linked there under their own name.
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from train_families import run_folder

from zoo.core.run_folder import MODEL, load_config
from zoo.data import Dataset
from zoo.metrics import nll_summary
from zoo.training.checkpoint import load_model
from zoo.training.evaluate import numpy_log_prob


def gaps(folders: list[Path], rows: int) -> dict:
    r"""The first run's training and test gaps, and the test gap of the first m runs' mixture."""
    config = load_config(folders[0])
    dataset = Dataset(Path(config["dataset"]["folder"]))
    train = dataset.split("train").load(truth=True)
    test = dataset.split("test").load(truth=True)
    train = {key: value[:rows] for key, value in train.items()}

    def scored(folder: Path, split: dict) -> np.ndarray:
        return numpy_log_prob(load_model(folder))(split["condition"], split["residual"])

    def gap(log_prob: np.ndarray, split: dict) -> dict:
        summary = nll_summary(log_prob, split["log_prob"])
        return {"gap": summary["gap"], "gap_se": summary["gap_se"]}

    test_log_probs = np.stack([scored(folder, test) for folder in folders])

    def ensemble(m: int) -> dict:
        # The mixture's log density above the first run's, paired row by row.
        log_prob = np.logaddexp.reduce(test_log_probs[:m], axis=0) - math.log(m)
        kept = np.isfinite(log_prob) & np.isfinite(test_log_probs[0])
        gain = log_prob[kept] - test_log_probs[0][kept]
        return {
            **gap(log_prob, test),
            "below_first": float(gain.mean()),
            "below_first_se": float(gain.std(ddof=1) / math.sqrt(len(gain))),
        }

    ensembles = [ensemble(m) for m in range(1, len(folders) + 1)]
    return {
        "dataset": dataset.identifier,
        "family": config["family"],
        "seeds": [folder.name.rsplit("seed", 1)[1] for folder in folders],
        "train_rows": len(train["residual"]),
        "train": gap(scored(folders[0], train), train),
        "test": ensembles[0],
        "ensembles": ensembles,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["scalar-k1", "scalar-k2"])
    parser.add_argument(
        "--families", nargs="+", default=["gaussian", "gmm", "discretized", "flow"]
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="the first is scored alone"
    )
    parser.add_argument("--rows", type=int, default=10_000, help="training rows scored")
    parser.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/generalisation_gap.json")
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    results = []
    for dataset in args.datasets:
        for family in args.families:
            folders = [run_folder(args.runs, family, dataset, seed) for seed in args.seeds]
            folders = [folder for folder in folders if (folder / MODEL).is_file()]
            if folders:
                # The name the runs are linked under: a family, or a row of the tables
                # (gmm-500), whose config's family is the same.
                results.append({"name": family, **gaps(folders, args.rows)})
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"results": results}, indent=2))

    table = Table(title="gap to the truth (nats): training rows, test rows, ensembles of seeds")
    columns = ("dataset", "runs", "seeds", "train gap", "test gap", "test gap of 1 .. M",
               "M seeds below the first")  # fmt: skip
    for column in columns:
        table.add_column(column)
    for row in results:
        table.add_row(
            row["dataset"],
            row["name"],
            " ".join(row["seeds"]),
            f"{row['train']['gap']:.4f} ± {row['train']['gap_se']:.4f}",
            f"{row['test']['gap']:.4f} ± {row['test']['gap_se']:.4f}",
            ", ".join(f"{e['gap']:.4f}" for e in row["ensembles"]),
            f"{row['ensembles'][-1]['below_first']:.4f} ± "
            f"{row['ensembles'][-1]['below_first_se']:.4f}",
        )
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
