"""The runtime's cost above onnxruntime itself: `zoo bench` over models, and a thread sweep.

For each export or registry name, `zoo.export.bench.bench` (one thread) times every graph through
`DensityModel` (every check on, on conditions inside the training range where its dataset is
here) against the graph's bare `InferenceSession.run` on the same inputs, in interleaved
rounds, with the floor (an identity graph through IO binding) and the resident memory a fresh
process gains by loading the model; `zoo.export.bench.thread_sweep` then times one model
shared by 1, 2 and 4 threads at batch 1 and 1,024. Prints the tables and writes
benchmarks/results/runtime_overhead.json.

    python benchmarks/runtime_overhead.py [MODEL ...] [--seconds 1]
"""

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.export.bench import bench, thread_sweep, thread_table

RESULTS = Path(__file__).parent / "results"
DEFAULT = (
    "sged-mixture.scalar-k2",
    "flow.param-k2",
    "fixed-gaussian.trn-synthetic",
    "gmm.trn-synthetic",
    "flow.trn-synthetic",
)
SCORING = ("log_prob", "set_log_prob", "encoded_set_log_prob")


def _us(entry: dict | None) -> str:
    return "—" if entry is None else f"{entry['median_us']:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", default=list(DEFAULT))
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--json", type=Path, default=RESULTS / "runtime_overhead.json")
    args = parser.parse_args()
    console = Console()
    results = {"machine": describe_machine(), "command": "python benchmarks/runtime_overhead.py"}
    results["models"] = [
        bench(model, seconds=args.seconds, torch_eager=False) for model in args.models
    ]
    table = Table(title="batch 1, one thread: the runtime against the bare session (µs, median)")
    for column in ("model", "conditions", "graph", "runtime", "bare", "above bare", "floor",
                   "b=1024 runtime / bare", "loaded MiB"):  # fmt: skip
        table.add_column(
            column, justify="left" if column in ("model", "graph", "conditions") else "right"
        )
    for result in results["models"]:
        for row in result["graphs"]:
            one, many = row["batch1"], row["batch1024"]
            ratio = "—"
            if many.get("bare_rows_per_s"):
                ratio = f"{many['onnxruntime_rows_per_s'] / many['bare_rows_per_s']:.2f}"
            overhead = one["overhead_us"]
            table.add_row(
                result["model_id"],
                "range check on" if result["conditions"].endswith("on") else "random, check off",
                row["graph"],
                _us(one["onnxruntime"]),
                _us(one["bare"]),
                "—" if overhead is None else f"{overhead:+.1f}",
                f"{result['floor']['bound']['median_us']:.1f}",
                ratio,
                f"{result['memory']['loaded_bytes'] / 2**20:.1f}" if result["memory"] else "—",
            )
    console.print(table)
    results["threads"] = [thread_sweep(model, seconds=args.seconds) for model in args.models[:2]]
    for sweep in results["threads"]:
        console.print(thread_table(sweep))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
