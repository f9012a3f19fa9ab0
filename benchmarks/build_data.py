"""Rows per second of `zoo build-data` for every source, with 1 and 2 workers.

End to end: drawing, HDF5 writing with gzip, checksums, manifest and card, timed around
`build_dataset`. Prints a table and writes benchmarks/results/build_data.json.

    python benchmarks/build_data.py [--scale 1.0] [--repeats 2]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.data import build_dataset
from zoo.data.recipe import parse_recipe

CASES = [
    # (label, source, K, train rows, shard rows, simulator options)
    ("sged-scalar K=1", "sged-scalar", 1, 800_000, 50_000, {}),
    ("sged-scalar K=2", "sged-scalar", 2, 800_000, 50_000, {}),
    ("sged-scalar K=6", "sged-scalar", 6, 200_000, 12_500, {}),
    ("sged-param K=1", "sged-param", 1, 800_000, 50_000, {}),
    ("sged-param K=2", "sged-param", 2, 800_000, 50_000, {}),
    ("sged-image K=2 (32x32)", "sged-image", 2, 160_000, 10_000, {"image_size": 32}),
    ("import K=2 (.npz)", "import", 2, 800_000, 50_000, {}),
]
TARGETS = {"sged-scalar": 200_000, "sged-param": 200_000, "sged-image": 20_000}


def machine() -> dict:
    return {
        **describe_machine(),
        "numpy": np.__version__,
        "h5py": h5py.__version__,
        "hdf5": h5py.version.hdf5_version,
    }


def recipe_for(case, folder: Path, scale: float):
    label, source, K, train, shard_rows, options = case
    train = int(train * scale)
    data = {
        "name": "bench",
        "version": "1.0.0",
        "source": source,
        "seed": 1,
        "shard_rows": shard_rows,
    }
    if source == "import":
        rows = int(train / 0.8)
        rng = np.random.default_rng(0)
        condition = rng.normal(size=(rows, 4)).astype(np.float32)
        residual = rng.standard_t(4, size=(rows, K)).astype(np.float32)
        np.savez(folder / "log.npz", condition=condition, residual=residual)
        data["import"] = {"path": "log.npz", "val_fraction": 0.1, "test_fraction": 0.1}
    else:
        data.update(K=K, splits={"train": train, "val": train // 10, "test": train // 10})
        data["simulator"] = options
    return parse_recipe(data, folder=folder)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every row count")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/build_data.json"))
    args = parser.parse_args()

    results = []
    for case in CASES:
        row = {"case": case[0], "source": case[1], "K": case[2]}
        for workers in (1, 2):
            best = float("inf")
            for _ in range(args.repeats):
                with tempfile.TemporaryDirectory() as tmp:
                    folder = Path(tmp)
                    recipe = recipe_for(case, folder, args.scale)
                    start = time.perf_counter()
                    build_dataset(recipe, root=folder / "out", workers=workers, progress=False)
                    best = min(best, time.perf_counter() - start)
                    manifest = json.loads(
                        (folder / "out" / "bench" / "1.0.0" / "manifest.json").read_text()
                    )
            row["rows"] = manifest["rows"]
            row[f"seconds_{workers}"] = best
            row[f"rows_per_s_{workers}"] = manifest["rows"] / best
        row["speedup"] = row["seconds_1"] / row["seconds_2"]
        row["target_per_core"] = TARGETS.get(case[1])
        results.append(row)

    table = Table(title="zoo build-data throughput (end to end, best of repeats)")
    for column in ("source", "rows", "1 worker rows/s", "2 workers rows/s", "speed-up", "target"):
        table.add_column(column, justify="left" if column == "source" else "right")
    for row in results:
        target = row["target_per_core"]
        table.add_row(
            row["case"],
            f"{row['rows']:,}",
            f"{row['rows_per_s_1']:,.0f}",
            f"{row['rows_per_s_2']:,.0f}",
            f"{row['speedup']:.2f}x",
            f"≥ {target:,}/core, ≥ 1.8x" if target else "≥ 1.8x",
        )
    console = Console()
    console.print(table)
    info = machine()
    console.print(f"machine: {info['cpu']}, {info['cores']} cores, {info['platform']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"machine": info, "results": results}, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
