"""The discretization floor: the NLL gap to the truth that N bins per dimension cannot go under.

A discretized model's density is constant on each bin, so the best it can be is the true density
averaged over every bin, P_m(x) / w. Its expected gap to the truth at a condition is the
Kullback-Leibler divergence KL(p || P / w), and the mean over test conditions is the floor of the
paired test gap of every discretized model of that grid, however well it is trained. Both are
integrals over the bounds by the midpoint rule, on a grid RESOLUTION cells per dimension fine,
which every bin count must divide. Prints a table and writes
benchmarks/results/discretization_floor.json.

    python benchmarks/discretization_floor.py [--datasets scalar-k1 scalar-k2] [--bins 32 64 128]
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table
from train_families import dataset_folder

from zoo.data import Dataset
from zoo.metrics import Grid, grid_true_log_prob

# Fine cells per dimension by K, a fourteenth of the narrowest mode's scale or less on the
# scalar recipes' bounds: at K = 2, halving the resolution to 512 moves the floor of 128 bins
# from 0.0109 to 0.0104 nats.
RESOLUTION = {1: 4096, 2: 1024}
ROWS_PER_PASS = {1: 256, 2: 1}


def floor(dataset: Dataset, bins: list[int], conditions: int, resolution: int) -> list[dict]:
    r"""The floor of each bin count over the first ``conditions`` test conditions."""
    arrays = dataset.split("test").load(truth=True)
    fine = Grid.over(dataset.bounds, resolution)
    grids = [fine.coarsen(n) for n in bins]
    # The coarse bin of every fine cell.
    cells = [grid.locate(fine.midpoints()) for grid in grids]
    kl = np.empty((len(bins), conditions))
    passes = range(0, conditions, ROWS_PER_PASS[dataset.K])
    for start in track(passes, description=f"{dataset.identifier} floors"):
        chunk = slice(start, min(start + ROWS_PER_PASS[dataset.K], conditions))
        log_density = grid_true_log_prob({k: v[chunk] for k, v in arrays.items()}, fine)
        mass = np.exp(log_density) * fine.volume
        for index, (grid, cell) in enumerate(zip(grids, cells, strict=True)):
            # Cells the truth gives no mass add nothing (rather than 0 * inf).
            with np.errstate(divide="ignore", invalid="ignore"):
                log_average = np.log(fine.pool(mass, grid)[:, cell]) - math.log(grid.volume)
                terms = np.where(mass > 0, mass * (log_density - log_average), 0.0)
            kl[index, chunk] = terms.sum(axis=-1)
    return [
        {
            "dataset": dataset.identifier,
            "bins": n,
            "resolution": resolution,
            "conditions": conditions,
            "floor": float(kl[index].mean()),
            "floor_se": float(kl[index].std(ddof=1) / math.sqrt(conditions)),
        }
        for index, n in enumerate(bins)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["scalar-k1", "scalar-k2"])
    parser.add_argument("--bins", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--conditions", type=int, default=300, help="test conditions")
    parser.add_argument("--root", type=Path, default=Path("datasets"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/discretization_floor.json")
    )
    args = parser.parse_args()

    results = []
    for name in args.datasets:
        dataset = Dataset(dataset_folder(name, args.root))
        results += floor(dataset, args.bins, args.conditions, RESOLUTION[dataset.K])
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"results": results}, indent=2))

    table = Table(title="discretization floor: gap of the bin-averaged true density")
    for column in ("dataset", "bins per dimension", "conditions", "floor ± SE (nats)"):
        table.add_column(column)
    for row in results:
        table.add_row(
            row["dataset"],
            str(row["bins"]),
            str(row["conditions"]),
            f"{row['floor']:.4f} ± {row['floor_se']:.4f}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
