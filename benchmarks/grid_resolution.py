"""Whether the Hellinger grid resolves the densities: the distance to the truth at N and 2N bins.

The Hellinger distance to the truth is a midpoint rule on a grid over the bounds (zoo eval's
default: 512 bins at K = 1, 64 at K = 2). A density whose peaks are narrower than a bin is
sampled, not integrated, and the distance then depends on where the midpoints fall. For each
run this scores the first --rows test conditions at the default grid and at twice as many bins
per dimension, with the truth's grid mass (the fraction of its mass the midpoint rule finds,
which for a resolved density within the bounds is about 1). Prints a table and writes
benchmarks/results/grid_resolution.json.

    python benchmarks/grid_resolution.py runs/reproduce/param-k2/gmm runs/reproduce/image-k2/gmm
"""

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.core.run_folder import load_config
from zoo.data import Dataset
from zoo.metrics import conditional_hellinger, default_bins
from zoo.metrics.scoring import TRUTH_KEYS
from zoo.training.checkpoint import load_model
from zoo.training.evaluate import numpy_grid_log_prob, numpy_log_prob


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--rows", type=int, default=200, help="test conditions, the first ones")
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/grid_resolution.json")
    )
    args = parser.parse_args()

    results = []
    for run in args.runs:
        config = load_config(run)
        model = load_model(run)
        dataset = Dataset.open(config["dataset"]["folder"])
        arrays = dataset.split("test").load(truth=True)
        truth = {key: arrays[key][: args.rows] for key in TRUTH_KEYS}
        bins = default_bins(dataset.K)[0]
        for n in (bins, 2 * bins):
            distance = conditional_hellinger(
                numpy_log_prob(model),
                arrays["condition"][: args.rows],
                truth,
                dataset.bounds,
                bins=n,
                grid_fn=numpy_grid_log_prob(model),
            )
            results.append(
                {
                    "model_id": config["model_id"],
                    "dataset": dataset.identifier,
                    "bins": n,
                    "rows": distance["rows"],
                    "hellinger": distance["mean"],
                    "hellinger_se": distance["se"],
                    "true_grid_mass": distance["true_grid_mass"],
                    "model_grid_mass": distance["model_grid_mass"],
                }
            )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"machine": describe_machine(), "results": results}, indent=2))

    table = Table(title="Hellinger distance to the truth at the default grid and twice as fine")
    for column in ("model", "bins", "Hellinger ± SE", "true grid mass", "model grid mass"):
        table.add_column(column, justify="left" if column == "model" else "right")
    for row in results:
        table.add_row(
            row["model_id"],
            str(row["bins"]),
            f"{row['hellinger']:.4f} ± {row['hellinger_se']:.4f}",
            f"{row['true_grid_mass']:.4f}",
            f"{row['model_grid_mass']:.4f}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
