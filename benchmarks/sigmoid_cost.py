"""What the exact sigmoids of `zoo.export.sigmoid` cost at batch 1: a run exported twice, with
onnxruntime's own `Sigmoid` and with the rewrite to 1 / (1 + exp(-x)), and each graph's bare
`InferenceSession.run` timed in the bench's alternating rounds, one thread. Prints a table and
writes benchmarks/results/sigmoid_cost.json with the machine.

    python benchmarks/sigmoid_cost.py benchmarks/runs/export-bench/runs/gmm.quickstart
"""

import argparse
import functools
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
from rich.console import Console
from rich.table import Table

import zoo.export.onnx
from zoo.core.machine import describe_machine
from zoo.export import export_run
from zoo.export.bench import _interleaved


def exported(run: Path, folder: Path, exact: bool) -> Path:
    r"""The run's export, with or without the sigmoid rewrite."""
    rewrite = zoo.export.onnx.exact_sigmoids
    if not exact:
        zoo.export.onnx.exact_sigmoids = lambda model: (model, 0)
    try:
        return export_run(run, folder).folder
    finally:
        zoo.export.onnx.exact_sigmoids = rewrite


def bare_times(paths: dict[str, Path], seconds: float) -> dict[str, float]:
    r"""The median µs of each graph's bare batch-1 run, timed in the bench's alternating
    rounds (:func:`zoo.export.bench._interleaved`)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    sessions = {
        name: ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        for name, path in paths.items()
    }
    first = next(iter(sessions.values()))
    feed = {
        i.name: np.zeros([1 if isinstance(d, str) else d for d in i.shape], np.float32)
        for i in first.get_inputs()
    }
    calls = [functools.partial(session.run, None, feed) for session in sessions.values()]
    times = _interleaved(calls, seconds, warmup=20)
    return {name: float(np.median(t)) * 1e6 for name, t in zip(sessions, times, strict=True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--graphs", nargs="+", default=["log_prob", "params"])
    parser.add_argument("--seconds", type=float, default=1.0, help="per graph and export")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/sigmoid_cost.json"))
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for run in args.runs:
            folders = {
                kind: exported(run, Path(work) / run.name / kind, kind == "exact")
                for kind in ("onnxruntime", "exact")
            }
            for graph in args.graphs:
                if not (folders["exact"] / f"{graph}.onnx").exists():
                    continue
                paths = {kind: folder / f"{graph}.onnx" for kind, folder in folders.items()}
                median = bare_times(paths, args.seconds)
                rows.append({"run": run.name, "graph": graph, "median_us": median})
    table = Table(title="Bare batch-1 run, one thread: onnxruntime's Sigmoid against the exact")
    for column in ("run", "graph", "Sigmoid µs", "1 / (1 + exp(-x)) µs", "cost"):
        table.add_column(column, justify="left" if column in ("run", "graph") else "right")
    for row in rows:
        ours, theirs = row["median_us"]["exact"], row["median_us"]["onnxruntime"]
        cost = f"{ours / theirs - 1:+.0%}"
        table.add_row(row["run"], row["graph"], f"{theirs:.1f}", f"{ours:.1f}", cost)
    Console().print(table)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    results = {"machine": describe_machine(), "command": sys.argv, "rows": rows}
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
