"""ONNX export and runtime speed of every family: onnxruntime against torch eager, one thread.

Trains every family on datasets/quickstart.toml (scalar conditions) and datasets/trn-tiny.toml
(33x33 NCC similarity surfaces) with its default architecture for a few epochs (latency depends
on the architecture, not on how well it is trained), or reuses the runs left by an earlier
invocation; exports each with `zoo.export.export_run` (reusing an export whose manifest
names the same weights); benches it with `zoo.export.bench.bench`: batch-1 latency (median,
p90) and batch-1,024 throughput of every graph, and a TRN frame of 50 surfaces. Prints the
tables and writes benchmarks/results/export_bench.json with the machine and the parity of
every graph.

    python benchmarks/export_bench.py [--families gmm flow] [--datasets quickstart trn-tiny]
                                      [--epochs 5] [--seconds 1.0] [--reexport]
"""

import argparse
import hashlib
import json
import os
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.core.run_folder import CONFIG, MODEL
from zoo.data import build_dataset, load_recipe
from zoo.export import export_run
from zoo.export.bench import bench, bench_table
from zoo.models import FAMILIES
from zoo.training.train import TrainConfig, train

RECIPES = Path(__file__).parent.parent / "datasets"


def machine() -> dict:
    return {
        **describe_machine(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "onnx": version("onnx"),
        "onnxruntime": version("onnxruntime"),
        "onnxscript": version("onnxscript"),
        "load_average": list(os.getloadavg()),
    }


def trained_run(folder: Path, data: Path, family: str, epochs: int) -> tuple[Path, float | None]:
    """The run of a family, trained unless an earlier invocation left one."""
    if (folder / MODEL).exists() and (folder / CONFIG).exists():
        return folder, None
    start = time.perf_counter()
    config = TrainConfig(max_epochs=epochs, batch_size=256, learning_rate=3e-3, warmup_epochs=1)
    train(data, family, out=folder, config=config, progress=False)
    return folder, time.perf_counter() - start


def exported(run: Path, folder: Path, again: bool) -> tuple[dict, float | None]:
    """The export manifest of a run, exporting unless the export there has the same weights."""
    manifest_path = folder / "manifest.json"
    if manifest_path.exists() and not again:
        manifest = json.loads(manifest_path.read_text())
        weights = hashlib.sha256((run / MODEL).read_bytes()).hexdigest()
        if manifest.get("run", {}).get("model_sha256") == weights:
            return manifest, None
    start = time.perf_counter()
    result = export_run(run, folder)
    return result.manifest, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES))
    parser.add_argument("--datasets", nargs="+", default=["quickstart", "trn-tiny"])
    parser.add_argument("--epochs", type=int, default=5, help="training epochs of a new run")
    parser.add_argument("--seconds", type=float, default=1.0, help="per measurement")
    parser.add_argument("--reexport", action="store_true", help="export even if up to date")
    parser.add_argument("--root", type=Path, default=Path("datasets"))
    parser.add_argument("--work", type=Path, default=Path("benchmarks/runs/export-bench"))
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/export_bench.json"))
    args = parser.parse_args()
    console = Console(width=160)

    results = []
    for name in args.datasets:
        recipe = load_recipe(RECIPES / f"{name}.toml")
        data = build_dataset(recipe, root=args.root, workers=2, progress=False).folder
        for family in args.families:
            torch.set_num_threads(os.cpu_count() or 1)
            model_id = f"{family}.{name}"
            run, train_seconds = trained_run(
                args.work / "runs" / model_id, data, family, args.epochs
            )
            manifest, export_seconds = exported(
                run, args.work / "export" / model_id, args.reexport
            )
            timings = bench(args.work / "export" / model_id, threads=1, seconds=args.seconds)
            console.print(bench_table(timings))
            results.append(
                {
                    "dataset": name,
                    "family": family,
                    "hyperparameters": manifest["hyperparameters"],
                    "train_seconds": train_seconds,
                    "export_seconds": export_seconds,
                    "parity": {
                        graph: {k: v for k, v in entry["parity"].items() if k != "probes"}
                        for graph, entry in manifest["graphs"].items()
                    },
                    "bench": timings,
                }
            )
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(
                json.dumps({"machine": machine(), "results": results}, indent=2) + "\n"
            )
    console.print(summary_table(results))
    console.print(parity_summary(results))
    print("\n".join(markdown(results)))
    info = machine()
    console.print(
        f"machine: {info['cpu']}, {info['cores']} cores, load average {info['load_average']}, "
        f"onnxruntime {info['onnxruntime']}, torch {info['torch']}"
    )
    console.print(f"wrote {args.json}")


def _met(target: dict) -> str:
    return {True: "yes", False: "NO", None: "n/a"}[target["met"]]


def _target(timings: dict, name: str) -> dict:
    r"""The bench's target whose description starts with ``name``."""
    return next(t for t in timings["targets"] if t["target"].startswith(name))


def summary_table(results: list[dict]) -> Table:
    table = Table(title="Every family, 1 thread: onnxruntime (ORT) against torch eager")
    columns = (
        "dataset",
        "family",
        "log_prob b=1 µs ORT",
        "torch",
        "speed-up",
        "worst graph speed-up",
        "log_prob b=1024 rows/s ORT",
        "torch",
        "TRN frame ms ORT",
        "torch",
        "targets ≤50µs / ≥3× / ≤20ms",
    )
    for column in columns:
        table.add_column(column, justify="left" if column in ("dataset", "family") else "right")
    for row in results:
        timings = row["bench"]
        log_prob = timings["graphs"][0]
        one, many = log_prob["batch1"], log_prob["batch1024"]
        frame_operation = "sample" if row["family"] == "flow" else "grid_log_prob"
        frame = next(f for f in timings["trn_frame"] if f["operation"] == frame_operation)
        latency = _target(timings, "batch-1 log_prob median")
        speedup = _target(timings, "batch-1 speed-up")
        trn = _target(timings, "TRN frame")
        torch_one = one["torch"]
        table.add_row(
            row["dataset"],
            row["family"],
            f"{one['onnxruntime']['median_us']:.1f} / {one['onnxruntime']['p90_us']:.1f}",
            "—"
            if torch_one is None
            else f"{torch_one['median_us']:.1f} / {torch_one['p90_us']:.1f}",
            "—" if one["speedup"] is None else f"{one['speedup']:.1f}×",
            "—" if speedup["value"] is None else f"{speedup['value']:.1f}×",
            f"{many['onnxruntime_rows_per_s']:,.0f}",
            "—" if many["torch_rows_per_s"] is None else f"{many['torch_rows_per_s']:,.0f}",
            f"{frame['onnxruntime_ms']:.2f} ({frame_operation})",
            "—" if frame["torch_ms"] is None else f"{frame['torch_ms']:.2f}",
            f"{_met(latency)} / {_met(speedup)} / {_met(trn)}",
        )
    table.caption = "b=1: median / p90; the flow's TRN frame samples 1,000 per surface"
    return table


def parity_summary(results: list[dict]) -> Table:
    table = Table(title="Parity at export: onnxruntime against torch (float32) and float64")
    for column in (
        "dataset",
        "family",
        "graph",
        "max |ORT − torch|",
        "on |v| < 10",
        "ORT err vs f64",
        "torch err vs f64",
        "non-finite",
    ):
        table.add_column(
            column, justify="left" if column in ("dataset", "family", "graph") else "right"
        )
    for row in results:
        for graph, parity in row["parity"].items():
            table.add_row(
                row["dataset"],
                row["family"],
                graph,
                f"{parity['max_abs_diff']:.2g}",
                f"{parity['max_abs_diff_below_10']:.2g}",
                f"{parity['onnxruntime_error']:.2g}",
                f"{parity['torch_error']:.2g}",
                f"{parity['nonfinite']:,}",
            )
    return table


def markdown(results: list[dict]) -> list[str]:
    """The summary as the Markdown table the README quotes."""
    lines = [
        "| dataset | family | `log_prob` b=1 µs median / p90, ORT | torch "
        "| speed-up (worst graph) | b=1,024 rows/s, ORT | torch | TRN frame ms, ORT | torch |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
    ]
    for row in results:
        timings = row["bench"]
        one, many = timings["graphs"][0]["batch1"], timings["graphs"][0]["batch1024"]
        operation = "sample" if row["family"] == "flow" else "grid_log_prob"
        frame = next(f for f in timings["trn_frame"] if f["operation"] == operation)
        worst = _target(timings, "batch-1 speed-up")["value"]
        torch_one = one["torch"] or {"median_us": float("nan"), "p90_us": float("nan")}
        lines.append(
            f"| {row['dataset']} | {row['family']} "
            f"| {one['onnxruntime']['median_us']:.1f} / {one['onnxruntime']['p90_us']:.1f} "
            f"| {torch_one['median_us']:.1f} / {torch_one['p90_us']:.1f} "
            f"| {one['speedup'] or float('nan'):.1f}× ({worst or float('nan'):.1f}×) "
            f"| {many['onnxruntime_rows_per_s']:,.0f} | {many['torch_rows_per_s'] or 0:,.0f} "
            f"| {frame['onnxruntime_ms']:.1f} (`{operation}`) | {frame['torch_ms'] or 0:.1f} |"
        )
    return lines


if __name__ == "__main__":
    main()
