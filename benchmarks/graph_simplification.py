"""What graph simplification does to batch-1 latency: onnxslim, and onnxruntime's own offline
optimisation saved with the export, against the graphs as exported.

For each export and graph (`log_prob` and `encoded_set_log_prob` by default) it builds three
sessions in the runtime's options (one thread, sequential, every onnxruntime optimisation on):
the exported graph; the graph onnxruntime optimises and saves offline (`optimized_model_filepath`),
loaded with the optimisations off, as a shipped optimised graph would be; and the graph
`onnxslim.slim` rewrites. It reports the node counts, the batch-1 latency of each in
interleaved rounds (median of every call), a batch of 30 x 1,000 residuals for the set graph
(a flight frame's particles), and the largest difference of the rewritten graphs' outputs from
the exported one's on the export's test data. Writes benchmarks/results/graph_simplification.json.

    python benchmarks/graph_simplification.py [EXPORT ...] [--seconds 1]
"""

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import onnxslim
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.export.test_data import read_test_data
from zoo.runtime import DensityModel, timings

RESULTS = Path(__file__).parent / "results"
DEFAULT = (
    "fixed-gaussian.trn-loop",
    "gmm.trn-synthetic",
    "sged-mixture.trn-synthetic",
    "sged-mixture.scalar-k2",
    "flow.param-k2",
)
GRAPHS = ("log_prob", "encoded_set_log_prob")
ROUNDS = 5


def options(optimise: bool) -> ort.SessionOptions:
    out = ort.SessionOptions()
    out.intra_op_num_threads = 1
    out.inter_op_num_threads = 1
    out.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    out.graph_optimization_level = (
        ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if optimise
        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    )
    return out


def variants(path: Path, scratch: Path) -> dict[str, tuple[ort.InferenceSession, int]]:
    """The exported, offline-optimised and onnxslim sessions of a graph, with node counts."""
    model = onnx.load(path)  # the weights come in from weights.bin
    exported = model.SerializeToString()
    offline = scratch / f"{path.stem}.ort.onnx"
    saving = options(True)
    saving.optimized_model_filepath = str(offline)
    ort.InferenceSession(exported, saving, providers=["CPUExecutionProvider"])
    slim = onnxslim.slim(model)
    out = {}
    for name, data, optimise, nodes in (
        ("exported", exported, True, len(model.graph.node)),
        ("ort offline", offline.read_bytes(), False, len(onnx.load(offline).graph.node)),
        ("onnxslim", slim.SerializeToString(), True, len(slim.graph.node)),
    ):
        session = ort.InferenceSession(data, options(optimise), providers=["CPUExecutionProvider"])
        out[name] = (session, nodes)
    return out


def own(session: ort.InferenceSession, feed: dict) -> dict:
    """The inputs of ``feed`` that ``session`` takes: a simplified graph may drop an input it
    does not use (the fixed Gaussian's condition)."""
    names = {node.name for node in session.get_inputs()}
    return {name: value for name, value in feed.items() if name in names}


def measure(model: DensityModel, graph: str, seconds: float, scratch: Path) -> dict:
    sessions = variants(model.folder / model.manifest["graphs"][graph]["file"], scratch)
    inputs, _ = read_test_data(model.folder / model.manifest["graphs"][graph]["test_data"])
    reference = sessions["exported"][0].run(None, inputs)
    feeds = {"batch 1": {name: value[:1] for name, value in inputs.items()}}
    if graph == "encoded_set_log_prob":
        features = np.repeat(inputs["features"][:1], 30, 0)
        rng = np.random.default_rng(0)
        residual = rng.uniform(-2, 2, (30, 1000, model.K)).astype(np.float32)
        feeds["30 x 1,000"] = {"features": features, "residual": residual}
    row = {"graph": graph}
    for variant, (session, nodes) in sessions.items():
        outputs = session.run(None, own(session, inputs))
        difference = max(
            float(np.max(np.abs(np.where(np.isfinite(a), a - b, 0.0))))
            for a, b in zip(outputs, reference, strict=True)
        )
        row[variant] = {"nodes": nodes, "max_abs_difference": difference}
    for label, feed in feeds.items():
        times = {variant: [] for variant in sessions}
        for index in range(ROUNDS):
            for variant, (session, _) in sessions.items():
                mine = own(session, feed)
                call = lambda session=session, feed=mine: session.run(None, feed)  # noqa: E731
                times[variant].append(
                    timings(call, seconds / ROUNDS, warmup=5 if index == 0 else 1)
                )
        for variant, pooled in times.items():
            row[variant][f"{label} us"] = float(np.median(np.concatenate(pooled)) * 1e6)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("exports", nargs="*", default=list(DEFAULT))
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--json", type=Path, default=RESULTS / "graph_simplification.json")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for export in args.exports:
            model = DensityModel.load(export)
            for graph in GRAPHS:
                rows.append(
                    {"model": model.model_id, **measure(model, graph, args.seconds, Path(scratch))}
                )
    table = Table(title="graph simplification, batch-1 latency (µs) and nodes, one thread")
    for column in (
        "model",
        "graph",
        "exported",
        "ort offline",
        "onnxslim",
        "max |diff|",
        "30 x 1,000 (µs)",
    ):
        table.add_column(column, justify="left" if column in ("model", "graph") else "right")
    for row in rows:
        cells = [
            f"{row[v]['batch 1 us']:.1f} ({row[v]['nodes']})"
            for v in ("exported", "ort offline", "onnxslim")
        ]
        frame = "—"
        if "30 x 1,000 us" in row["exported"]:
            frame = " / ".join(
                f"{row[v]['30 x 1,000 us']:,.0f}" for v in ("exported", "ort offline", "onnxslim")
            )
        difference = max(row[v]["max_abs_difference"] for v in ("ort offline", "onnxslim"))
        table.add_row(row["model"], row["graph"], *cells, f"{difference:.1e}", frame)
    Console().print(table)
    results = {
        "machine": describe_machine(),
        "onnxruntime": ort.__version__,
        "onnxslim": onnxslim.__version__,
        "command": "python benchmarks/graph_simplification.py",
        "rows": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
