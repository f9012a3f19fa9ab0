r"""``zoo bench``: onnxruntime against torch eager on an export folder, one thread each.

For every graph: latency at batch 1 (median and 90th percentile) and throughput at batch
1,024; then a terrain-relative-navigation frame: 50 landmark similarity surfaces, the log
density at every pixel of each (``grid_log_prob``), and for the flow also 1,000 samples of each
(the paper dismissed its flow because sampling it was slower than real time). The torch column
needs the run folder the manifest names, with the weights that were exported; without it, or
without torch, it is left out.
"""

__all__ = ["FRAME_SAMPLES", "FRAME_SURFACES", "SURFACE", "TARGETS", "bench", "bench_table"]

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from rich.table import Table

import zoo
from zoo.errors import InputError
from zoo.files import sha256_file
from zoo.machine import describe_machine
from zoo.runtime import DensityModel, timings

BENCH_FORMAT = "aleatoric-zoo/bench/1"
BATCHES = (1, 1024)
FRAME_SURFACES = 50
r"""Landmark surfaces in a TRN frame."""
SURFACE = (32, 32)
r"""The pixels of a surface for vector-conditioned models; image models use their image."""
FRAME_SAMPLES = 1000
r"""Samples per surface of the flow's TRN frame."""
ROUNDS = 5
r"""Alternating rounds of onnxruntime and torch calls in each measurement."""
TARGETS = {
    "log_prob_batch1_us": 50.0,
    "speedup_batch1": 3.0,
    "trn_frame_ms": 20.0,
}
r"""Batch-1 ``log_prob`` latency of the gaussian, gmm, sged-mixture and flow families on vector
conditions (µs), onnxruntime's speed-up over torch eager at batch 1, and the TRN frame (ms)."""


def _torch_model(manifest: dict[str, Any]) -> tuple[Any, str]:
    r"""The torch model an export came from, or None and why not."""
    folder = manifest.get("run", {}).get("folder")
    weights = Path(folder) / "model.safetensors" if folder else None
    if weights is None or not weights.is_file():
        return None, f"the run folder {folder} is not here"
    if sha256_file(weights) != manifest["run"].get("model_sha256"):
        return None, f"the weights in {folder} changed since the export"
    try:
        import torch

        from zoo.checkpoint import load_model
    except ImportError:
        return None, "torch is not installed"
    try:
        return load_model(Path(folder)), f"torch {torch.__version__} eager"
    except InputError as error:
        return None, f"the run folder cannot be loaded: {error}"


@contextlib.contextmanager
def _torch_threads(threads: int) -> Iterator[None]:
    r"""Runs torch on ``threads`` threads, then restores its setting."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _surface_grid(model: DensityModel, rng: np.random.Generator) -> np.ndarray:
    r"""Residuals at every pixel of a surface: pixel centres over the bounds for :math:`K = 2`,
    as many points on a line (:math:`K = 1`) or uniform in the bounds (:math:`K > 2`)."""
    shape = model.condition_shape if len(model.condition_shape) == 2 else SURFACE
    pixels = shape[0] * shape[1]
    lower, upper = model.lower.astype(np.float64), model.upper.astype(np.float64)
    if model.K == 2:
        axes = [
            lower[k] + (np.arange(n) + 0.5) * (upper[k] - lower[k]) / n
            for k, n in [(0, shape[0]), (1, shape[1])]
        ]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    elif model.K == 1:
        grid = lower + (np.arange(pixels)[:, None] + 0.5) * (upper - lower) / pixels
    else:
        grid = lower + (upper - lower) * rng.random((pixels, model.K))
    return grid.astype(np.float32)


def _inputs(model: DensityModel, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    x = rng.standard_normal((batch, *model.condition_shape)).astype(np.float32)
    eps = model.lower + (model.upper - model.lower) * rng.random((batch, model.K))
    return x, eps.astype(np.float32)


def _calls(
    graph: str, model: DensityModel, network: Any, x: np.ndarray, eps: np.ndarray, n: int = 1
) -> tuple[Callable[[], object], Callable[[], object] | None]:
    r"""The onnxruntime and torch calls of a graph on the same inputs."""
    rng = np.random.default_rng(0)
    runtime = {
        "log_prob": lambda: model.log_prob(x, eps),
        "grid_log_prob": lambda: model.grid_log_prob(x, eps),
        "sample": lambda: model.sample(x, n, rng),
        "params": lambda: model.params(x),
        "bin_probs": lambda: model.bin_probs(x),
    }[graph]
    if network is None:
        return runtime, None
    import torch

    def eager() -> object:
        with torch.inference_mode():
            tx, te = torch.from_numpy(x), torch.from_numpy(eps)
            if graph == "log_prob":
                return network.log_prob(tx, te)
            if graph == "grid_log_prob":
                return network.grid_log_prob(tx, te)
            if graph == "sample":
                return network.sample(tx, n)
            return getattr(network, graph)(tx)

    return runtime, eager


def _interleaved(
    runtime: Callable[[], object],
    eager: Callable[[], object] | None,
    seconds: float,
    warmup: int = 5,
) -> tuple[np.ndarray, np.ndarray | None]:
    r"""The call times of onnxruntime and torch, measured in :data:`ROUNDS` alternating rounds
    of ``seconds / ROUNDS`` each and pooled, so that a slow spell of a shared host falls on both
    engines alike rather than on whichever was being timed."""
    ours, theirs = [], []
    for index in range(ROUNDS):
        first = warmup if index == 0 else 1
        ours.append(timings(runtime, seconds / ROUNDS, warmup=first))
        if eager is not None:
            theirs.append(timings(eager, seconds / ROUNDS, warmup=first))
    return np.concatenate(ours), np.concatenate(theirs) if eager is not None else None


def _latency(times: np.ndarray) -> dict[str, float]:
    return {
        "median_us": float(np.median(times) * 1e6),
        "p90_us": float(np.percentile(times, 90) * 1e6),
        "calls": len(times),
    }


def bench(
    export: str | Path, threads: int = 1, torch_eager: bool = True, seconds: float = 0.5
) -> dict[str, Any]:
    r"""Times every graph of an export folder with onnxruntime and, where it can, torch eager.

    Arguments:
        export: A folder written by ``zoo export --onnx``.
        threads: Threads of onnxruntime (intra-op) and of torch.
        torch_eager: Whether to time the torch model too, when its run folder is here.
        seconds: Time spent on each engine's measurement, in :data:`ROUNDS` rounds that
            alternate with the other engine's (at least 3 calls a round).

    Returns:
        The results: ``graphs`` (latency at batch 1, throughput at batch 1,024, each for
        onnxruntime and torch, and the speed-up), ``trn_frame`` and ``targets``.

    Raises:
        InputError: Not a loadable export folder, or a bad ``threads``.
    """
    # The graphs are timed on random conditions, which lie outside most training ranges; the
    # range check that every call with a recorded range adds is timed on its own.
    model = DensityModel.load(export, threads=threads, out_of_range="ignore")
    network, torch_note = _torch_model(model.manifest) if torch_eager else (None, "not asked for")
    with _torch_threads(threads) if network is not None else contextlib.nullcontext():
        graphs, frames = _measure(model, network, seconds)
    results = {
        "format": BENCH_FORMAT,
        "export": str(Path(export)),
        "model_id": model.model_id,
        "family": model.family,
        "K": model.K,
        "condition_shape": list(model.condition_shape),
        "threads": threads,
        "onnxruntime": ort.__version__,
        "aleatoric-zoo": zoo.__version__,
        "torch": torch_note if network is not None else None,
        "torch_skipped": None if network is not None else torch_note,
        "machine": describe_machine(),
        "graphs": graphs,
        "trn_frame": frames,
        "range_check": _range_check(model, seconds),
    }
    results["targets"] = _targets(results)
    return results


def _measure(
    model: DensityModel, network: Any, seconds: float
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    r"""The graphs' rows and the TRN frames of :func:`bench`."""
    rng = np.random.default_rng(2025)
    graphs = []
    for graph in ("log_prob", "sample", "params", "bin_probs"):
        if graph not in model.graphs and not (graph == "sample" and model.can_sample):
            continue
        row: dict[str, Any] = {"graph": graph}
        for batch in BATCHES:
            runtime, eager = _calls(graph, model, network, *_inputs(model, batch, rng))
            ours, theirs = _interleaved(runtime, eager, seconds)
            if batch == 1:
                row["batch1"] = {
                    "onnxruntime": _latency(ours),
                    "torch": _latency(theirs) if theirs is not None else None,
                    "speedup": float(np.median(theirs) / np.median(ours))
                    if theirs is not None
                    else None,
                }
            else:
                row[f"batch{batch}"] = {
                    "onnxruntime_rows_per_s": float(batch / np.median(ours)),
                    "torch_rows_per_s": float(batch / np.median(theirs))
                    if theirs is not None
                    else None,
                }
        graphs.append(row)

    x = rng.standard_normal((FRAME_SURFACES, *model.condition_shape)).astype(np.float32)
    grid = _surface_grid(model, rng)
    frames = []
    cases = [("grid_log_prob", grid, 1)]
    if model.family == "flow":
        cases.append(("sample", grid, FRAME_SAMPLES))
    for graph, eps, n in cases:
        runtime, eager = _calls(graph, model, network, x, eps, n)
        ours, theirs = _interleaved(runtime, eager, 2 * seconds, warmup=2)
        frames.append(
            {
                "operation": graph,
                "surfaces": FRAME_SURFACES,
                "evaluations": FRAME_SURFACES * (len(eps) if graph == "grid_log_prob" else n),
                "onnxruntime_ms": float(np.median(ours) * 1e3),
                "torch_ms": float(np.median(theirs) * 1e3) if theirs is not None else None,
            }
        )
    return graphs, frames


def _range_check(model: DensityModel, seconds: float) -> dict[str, float] | None:
    r"""The latency of :meth:`~zoo.runtime.DensityModel.out_of_range` on one condition and on
    a frame's :data:`FRAME_SURFACES`, which a call under the ``warn`` or ``raise`` policy
    adds; ``None`` where the export records no range."""
    if model.condition_range is None:
        return None
    rng = np.random.default_rng(3)
    out = {}
    for name, batch in (("batch1_us", 1), ("frame_us", FRAME_SURFACES)):
        x = rng.standard_normal((batch, *model.condition_shape)).astype(np.float32)
        out[name] = float(np.median(timings(lambda x=x: model.out_of_range(x), seconds)) * 1e6)
    return out


def _targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    r"""Each target with the measured value and whether it is met (None where it does not
    apply or was not measured)."""
    targets = []
    log_prob = next(row for row in results["graphs"] if row["graph"] == "log_prob")
    applies = (
        results["family"] in ("gaussian", "gmm", "sged-mixture", "flow")
        and len(results["condition_shape"]) == 1
    )
    value = log_prob["batch1"]["onnxruntime"]["median_us"]
    targets.append(
        {
            "target": "batch-1 log_prob median (µs)",
            "value": value,
            "limit": TARGETS["log_prob_batch1_us"],
            "comparison": "<=",
            "met": value <= TARGETS["log_prob_batch1_us"] if applies else None,
        }
    )
    speedups = [row["batch1"]["speedup"] for row in results["graphs"]]
    value = min(speedups) if None not in speedups else None
    targets.append(
        {
            "target": "batch-1 speed-up over torch eager, worst graph (×)",
            "value": value,
            "limit": TARGETS["speedup_batch1"],
            "met": value >= TARGETS["speedup_batch1"] if value is not None else None,
            "comparison": ">=",
        }
    )
    # The flow's frame is its sampling; the others' the log density at every pixel.
    operation = "sample" if results["family"] == "flow" else "grid_log_prob"
    frame = next(f for f in results["trn_frame"] if f["operation"] == operation)
    value = frame["onnxruntime_ms"]
    targets.append(
        {
            "target": f"TRN frame, {operation} (ms)",
            "value": value,
            "limit": TARGETS["trn_frame_ms"],
            "comparison": "<=",
            "met": value <= TARGETS["trn_frame_ms"],
        }
    )
    return targets


def _rate(value: float | None) -> str:
    return "—" if value is None else f"{value:,.0f}"


def _us(entry: dict[str, float] | None) -> str:
    return "—" if entry is None else f"{entry['median_us']:,.1f} / {entry['p90_us']:,.1f}"


def bench_table(results: dict[str, Any]) -> Table:
    r"""The results of :func:`bench` as a table, frames and targets as rows below the graphs."""
    table = Table(
        title=f"{results['model_id']} ({results['family']}), {results['threads']} thread(s)"
    )
    for column in (
        "graph",
        "ORT b=1 µs",
        "torch b=1 µs",
        "speed-up",
        "ORT b=1024 /s",
        "torch b=1024 /s",
    ):
        table.add_column(column, justify="left" if column == "graph" else "right")
    for row in results["graphs"]:
        one, many = row["batch1"], row["batch1024"]
        table.add_row(
            row["graph"],
            _us(one["onnxruntime"]),
            _us(one["torch"]),
            "—" if one["speedup"] is None else f"{one['speedup']:.1f}×",
            _rate(many["onnxruntime_rows_per_s"]),
            _rate(many["torch_rows_per_s"]),
        )
    for frame in results["trn_frame"]:
        torch_ms = frame["torch_ms"]
        table.add_row(
            f"TRN {frame['operation']}",
            f"{frame['onnxruntime_ms']:.2f} ms",
            "—" if torch_ms is None else f"{torch_ms:.2f} ms",
            "—" if torch_ms is None else f"{torch_ms / frame['onnxruntime_ms']:.1f}×",
            f"{frame['evaluations']:,} values",
            "",
        )
    caption = ["b=1: median / p90 latency; b=1024: rows per second"]
    check = results.get("range_check")
    if check is not None:
        caption.append(
            f"range check, added to each call under the warn and raise policies: "
            f"{check['batch1_us']:.1f} µs (b=1), {check['frame_us']:.1f} µs "
            f"({FRAME_SURFACES} conditions)"
        )
    for target in results["targets"]:
        sign = {"<=": "≤", ">=": "≥"}[target["comparison"]]
        met = {True: "met", False: "NOT met", None: "n/a"}[target["met"]]
        value = "—" if target["value"] is None else f"{target['value']:.3g}"
        caption.append(f"{target['target']}: {value} ({sign} {target['limit']:g}: {met})")
    if results["torch_skipped"]:
        caption.append(f"torch column skipped: {results['torch_skipped']}")
    table.caption = "\n".join(caption)
    return table
