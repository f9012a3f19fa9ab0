"""Peak resident memory of `zoo train` against its memory budget.

Runs one epoch of the gaussian family (`zoo train DATASET --family gaussian --max-epochs 1`)
under `/usr/bin/time -v`, in a fresh process each: on a dataset of the same shapes whose splits
are a few batches (the process's baseline: torch, the model and one scoring batch), and on
DATASET with the default budget (1 GB: its rows loaded when they fit) and with
`--memory-budget 0` (always streamed). Reports each peak, the peak above the baseline, and that
as a multiple of the float32 bytes of the train and validation rows. Writes
benchmarks/results/train_memory.json.

    python benchmarks/train_memory.py [--data datasets/trn-synthetic/1.0.0]
        [--baseline DATASET]

The baseline dataset defaults to trn-tiny's recipe with 1,300 rows in each of train and val
(more than a scoring batch of 41 x 41 surfaces), built in a temporary folder.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.data import Dataset
from zoo.training.input import split_bytes

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parent.parent


def peak(dataset: Path, out: Path, *options: str) -> dict:
    """Peak resident bytes and wall seconds of one epoch of `zoo train` in a fresh process."""
    zoo = Path(sys.executable).parent / "zoo"
    command = [str(zoo), "train", str(dataset), "--family", "gaussian", "--max-epochs", "1",
               "--out", str(out), *options]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        ["/usr/bin/time", "-v", *command], capture_output=True, text=True, env=env, check=True
    )
    kilobytes = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", done.stderr)[1])
    return {"command": " ".join(["zoo", *command[1:]]), "peak_bytes": kilobytes * 1024}


def baseline_dataset(folder: Path) -> Path:
    """trn-tiny's recipe with 1,300 train and 1,300 validation rows, built under `folder`."""
    recipe = (ROOT / "datasets" / "trn-tiny.toml").read_text()
    changes = (('name = "trn-tiny"', 'name = "trn-baseline"'), ("train = 1200", "train = 1300"),
               ("val = 300", "val = 1300"), ("test = 300", "test = 100"))  # fmt: skip
    for old, new in changes:
        recipe = recipe.replace(old, new)
    path = folder / "trn-baseline.toml"
    path.write_text(recipe)
    zoo = Path(sys.executable).parent / "zoo"
    subprocess.run([str(zoo), "build-data", str(path), "--out", str(folder), "--cards",
                    str(folder)], check=True, capture_output=True)  # fmt: skip
    return folder / "trn-baseline" / "1.0.0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "datasets/trn-synthetic/1.0.0")
    parser.add_argument("--baseline", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=RESULTS / "train_memory.json")
    args = parser.parse_args()
    data = Dataset.open(args.data)
    rows = split_bytes(data, "train") + split_bytes(data, "val")
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        base_data = args.baseline or baseline_dataset(scratch)
        runs = {
            "baseline": peak(base_data, scratch / "base"),
            "default budget (1 GB)": peak(args.data, scratch / "loaded"),
            "--memory-budget 0": peak(args.data, scratch / "streamed", "--memory-budget", "0"),
        }
    base = runs["baseline"]["peak_bytes"]
    table = Table(title=f"zoo train, one gaussian epoch on {data.identifier}: peak RSS")
    for column in ("run", "peak MiB", "above baseline MiB", "× the rows' bytes"):
        table.add_column(column, justify="left" if column == "run" else "right")
    for name, run in runs.items():
        above = run["peak_bytes"] - base
        run["above_baseline_bytes"] = above
        run["above_baseline_over_rows"] = above / rows
        table.add_row(name, f"{run['peak_bytes'] / 2**20:,.0f}",
                      "—" if name == "baseline" else f"{above / 2**20:,.0f}",
                      "—" if name == "baseline" else f"{above / rows:.2f}")  # fmt: skip
    console = Console()
    console.print(table)
    console.print(f"train + val rows: {rows / 2**20:,.0f} MiB of float32")
    results = {
        "machine": describe_machine(),
        "dataset": data.identifier,
        "rows_bytes": rows,
        "runs": runs,
        "command": "python benchmarks/train_memory.py",
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
