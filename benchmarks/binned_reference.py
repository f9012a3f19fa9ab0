"""The discretization floor where there is no truth: a continuous model's NLL once binned.

A discretized model of N bins per dimension is at best constant on each bin. On data without an
analytic truth (the TRN surfaces) the floor that N sets is measured against a continuous
reference model q instead: the test NLL of the binned reference, -log(P_q(bin of e) / w^K), next
to q's own NLL, row by row. Their paired difference is what binning alone costs on these rows,
however well a discretized model is trained; where the binned reference scores worse than the
fixed Gaussian, no discretized model of that grid can score better. P_q of each row's own bin is
the midpoint rule on SUB x SUB cells inside that bin (a hundredth of a pixel at 0.64 px bins, far
finer than the 0.1 px inlier peaks), which the table checks against twice as many cells on the
first rows. Prints a table and writes benchmarks/results/binned_reference.json.

    python benchmarks/binned_reference.py [--run runs/reproduce/trn-synthetic/gmm]
        [--bins 41 64 82 164] [--rows 10000]
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import track
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.core.run_folder import load_config
from zoo.data import Dataset
from zoo.training.checkpoint import load_model

SUB = 64
CHECK_ROWS = 200
ROWS_PER_PASS = 16


@torch.no_grad()
def binned_log_prob(
    model: torch.nn.Module,
    condition: np.ndarray,
    residual: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    bins: int,
    sub: int,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Each row's log q(e) and log(P_q(bin of e) / w^K) on ``bins`` bins per dimension."""
    lower, upper = (np.asarray(b, dtype=np.float64) for b in bounds)
    width = (upper - lower) / bins
    K = len(lower)
    offsets = (np.arange(sub) + 0.5) / sub
    cell = np.stack(np.meshgrid(*[offsets] * K, indexing="ij"), axis=-1).reshape(-1, K)
    own, binned = [], []
    for start in range(0, len(residual), ROWS_PER_PASS):
        x = torch.from_numpy(condition[start : start + ROWS_PER_PASS]).float()
        eps = residual[start : start + ROWS_PER_PASS].astype(np.float64)
        corner = lower + np.clip(np.floor((eps - lower) / width), 0, bins - 1) * width
        points = corner[:, None, :] + cell[None] * width
        h = model.encode(x)
        log_points = model.encoded_set_log_prob(h, torch.from_numpy(points).float()).double()
        # The bin's probability over its volume: the mean density of its cells.
        binned.append((torch.logsumexp(log_points, dim=1) - math.log(len(cell))).numpy())
        own.append(model.encoded_set_log_prob(h, torch.from_numpy(eps[:, None]).float())[:, 0])
    return torch.cat(own).double().numpy(), np.concatenate(binned)


def paired(difference: np.ndarray) -> tuple[float, float]:
    return float(difference.mean()), float(difference.std(ddof=1) / math.sqrt(len(difference)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=Path("runs/reproduce/trn-synthetic/gmm"))
    parser.add_argument("--bins", type=int, nargs="+", default=[41, 64, 82, 164])
    parser.add_argument("--rows", type=int, default=10000, help="test rows, the first ones")
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/binned_reference.json")
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    config = load_config(args.run)
    model = load_model(args.run).eval()
    dataset = Dataset.open(config["dataset"]["folder"])
    arrays = dataset.split("test").load()
    condition, residual = arrays["condition"][: args.rows], arrays["residual"][: args.rows]
    results = []
    for bins in track(args.bins, description="bin counts"):
        own, binned = binned_log_prob(model, condition, residual, dataset.bounds, bins, SUB)
        _, finer = binned_log_prob(
            model, condition[:CHECK_ROWS], residual[:CHECK_ROWS], dataset.bounds, bins, 2 * SUB
        )
        floor, floor_se = paired(own - binned)
        results.append(
            {
                "bins": bins,
                "bin_width": float((dataset.bounds[1][0] - dataset.bounds[0][0]) / bins),
                "rows": len(residual),
                "reference_nll": float(-own.mean()),
                "binned_nll": float(-binned.mean()),
                "binned_nll_se": float(binned.std(ddof=1) / math.sqrt(len(binned))),
                "floor": floor,
                "floor_se": floor_se,
                "sub_cells": SUB,
                "finer_cells_change": float(np.abs(finer - binned[:CHECK_ROWS]).max()),
            }
        )
    out = {
        "reference": {"run": str(args.run), "model_id": config["model_id"]},
        "dataset": dataset.identifier,
        "machine": describe_machine(),
        "results": results,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))

    table = Table(title=f"{config['model_id']} binned on {dataset.identifier} (test rows)")
    for column in (
        "bins",
        "bin width",
        "reference NLL",
        "binned NLL ± SE",
        "floor ± SE (paired)",
        f"change at {2 * SUB}² cells",
    ):
        table.add_column(column, justify="right")
    for row in results:
        table.add_row(
            str(row["bins"]),
            f"{row['bin_width']:.3f}",
            f"{row['reference_nll']:.4f}",
            f"{row['binned_nll']:.4f} ± {row['binned_nll_se']:.4f}",
            f"{row['floor']:.4f} ± {row['floor_se']:.4f}",
            f"{row['finer_cells_change']:.1e}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
