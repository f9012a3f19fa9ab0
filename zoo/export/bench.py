r"""``zoo bench``: the runtime against the bare session and torch eager, one thread each.

For every graph: latency at batch 1 (median and 90th percentile) and throughput at batch
1,024 of three callers on the same inputs, in alternating rounds: :class:`~zoo.runtime.
DensityModel` (every check on), the graph's bare ``InferenceSession.run`` (no checks), and
torch eager. Beside them the floor: an identity graph's batch-1 call through IO binding in the
same session options, the least any onnxruntime call costs here. Then a terrain-relative-
navigation frame: 50 landmark similarity surfaces, the log density at every pixel of each
(``grid_log_prob``), and for the flow also 1,000 samples of each (the paper dismissed its flow
because sampling it was slower than real time); and the resident memory a fresh process gains
by loading the model. The torch column needs the run folder the manifest names, with the
weights that were exported; without it, or without torch, it is left out.

:func:`thread_sweep` times one model shared by 1, 2 and 4 threads.
"""

__all__ = [
    "FRAME_SAMPLES",
    "FRAME_SURFACES",
    "SURFACE",
    "TARGETS",
    "bench",
    "bench_table",
    "loaded_memory",
    "thread_sweep",
    "thread_table",
]

import contextlib
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from rich.table import Table

import zoo
from zoo.runtime.condition_range import MARGIN
from zoo.errors import InputError
from zoo.core.files import sha256_file
from zoo.core.run_folder import exported_run
from zoo.core.machine import describe_machine
from zoo.runtime import DensityModel, timings

BENCH_FORMAT = "aleatoric-zoo/bench/2"
BATCHES = (1, 1024)
GRAPHS = ("log_prob", "set_log_prob", "encoded_set_log_prob", "sample", "params", "bin_probs")
r"""The graphs timed, where the model has them: ``set_log_prob`` and ``encoded_set_log_prob``
with one residual per condition, as a filter's landmark with one hypothesis."""
THREADS = (1, 2, 4)
r"""The threads of :func:`thread_sweep`."""
FRAME_SURFACES = 50
r"""Landmark surfaces in a TRN frame."""
SURFACE = (32, 32)
r"""The pixels of a surface for vector-conditioned models; image models use their image."""
FRAME_SAMPLES = 1000
r"""Samples per surface of the flow's TRN frame."""
ROUNDS = 5
r"""Alternating rounds of onnxruntime and torch calls in each measurement."""
TARGETS = {
    "overhead_batch1_us": 5.0,
    "log_prob_batch1_us": 50.0,
    "speedup_batch1": 3.0,
    "trn_frame_ms": 20.0,
}
r"""The runtime's batch-1 latency above the bare session in ``log_prob``, ``set_log_prob``
and ``encoded_set_log_prob`` (µs, worst of them), batch-1 ``log_prob`` latency of the
gaussian, gmm, sged-mixture and flow families on vector conditions (µs), onnxruntime's
speed-up over torch eager at batch 1, and the TRN frame (ms)."""


def _torch_model(export: Path, manifest: dict[str, Any]) -> tuple[Any, str]:
    r"""The torch model an export came from, or None and why not."""
    folder = exported_run(export, manifest)
    weights = folder / "model.safetensors" if folder else None
    if weights is None or not weights.is_file():
        return None, f"the run folder {folder} is not here"
    if sha256_file(weights) != manifest["run"].get("model_sha256"):
        return None, f"the weights in {folder} changed since the export"
    try:
        import torch

        from zoo.training.checkpoint import load_model
    except ImportError:
        return None, "torch is not installed"
    try:
        return load_model(folder), f"torch {torch.__version__} eager"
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


def _held_out_conditions(model: DensityModel, rows: int = 256) -> np.ndarray | None:
    r"""Up to ``rows`` conditions inside the training range, so that the range check runs as
    in use: the test split of the model's dataset where it is here, else the conditions of the
    export's ``log_prob`` test data (drawn about the training mean, pixel by pixel: unlike
    images of the data, and so outside an image model's range); those the range passes, or
    ``None``."""
    from zoo.data import Dataset

    try:
        split = Dataset.open(model.manifest["dataset"]["identifier"], verify=False).split("test")
        try:
            x = np.stack([split[index][0] for index in range(min(rows, len(split)))])
        finally:
            split.close()
    except (InputError, KeyError, OSError, ValueError):
        x = _test_data_conditions(model)
    if x is None:
        return None
    x = np.ascontiguousarray(x, dtype=np.float32)
    if model.condition_range is not None:
        x = x[model.out_of_range(x) <= MARGIN]
    return x if len(x) else None


def _test_data_conditions(model: DensityModel) -> np.ndarray | None:
    r"""The conditions of the export's ``log_prob`` test data, or ``None`` (none shipped, or
    onnx, which reads them, is not installed)."""
    entry = model.manifest["graphs"]["log_prob"].get("test_data")
    if entry is None:
        return None
    try:
        from zoo.export.test_data import read_test_data
    except ImportError:
        return None
    return read_test_data(model.folder / entry)[0].get("condition")


def _inputs(
    model: DensityModel, batch: int, rng: np.random.Generator, conditions: np.ndarray | None
) -> tuple[np.ndarray, ...]:
    r"""``batch`` conditions, drawn from ``conditions`` (inside the training range, so that
    the range check runs as in use) or else standard normal, and residuals in the bounds."""
    if conditions is not None:
        x = conditions[rng.integers(len(conditions), size=batch)]
    else:
        x = rng.standard_normal((batch, *model.condition_shape)).astype(np.float32)
    eps = model.lower + (model.upper - model.lower) * rng.random((batch, model.K))
    return x, eps.astype(np.float32)


def _feed(
    graph: str, model: DensityModel, x: np.ndarray, eps: np.ndarray, n: int
) -> dict[str, np.ndarray] | None:
    r"""The bare session's inputs of a graph, as the runtime passes them; ``None`` where the
    runtime computes more than one graph's run (the MV-SGED mixture samples from its
    params)."""
    if graph == "sample":
        if model.samples_from_params:
            return None
        names = [spec["name"] for spec in model.noise_spec]
        return {"condition": x, **dict(zip(names, model.noise(len(x), n, 0), strict=True))}
    if graph in ("params", "bin_probs"):
        return {"condition": x}
    if graph == "set_log_prob":
        return {"condition": x, "residual": eps[:, None]}
    if graph == "encoded_set_log_prob":
        return {"features": model.encode(x), "residual": eps[:, None]}
    return {"condition": x, "residual": eps}


def _calls(
    graph: str, model: DensityModel, network: Any, x: np.ndarray, eps: np.ndarray, n: int = 1
) -> tuple[Callable[[], object], Callable[[], object] | None, Callable[[], object] | None]:
    r"""The runtime's, the bare session's and torch's calls of a graph on the same inputs."""
    rng = np.random.default_rng(0)
    feed = _feed(graph, model, x, eps, n)
    runtime = {
        "log_prob": lambda: model.log_prob(x, eps),
        "grid_log_prob": lambda: model.grid_log_prob(x, eps),
        "set_log_prob": lambda: model.set_log_prob(x, feed["residual"]),
        "encoded_set_log_prob": lambda: model.encoded_set_log_prob(
            feed["features"], feed["residual"]
        ),
        "sample": lambda: model.sample(x, n, rng),
        "params": lambda: model.params(x),
        "bin_probs": lambda: model.bin_probs(x),
    }[graph]
    bare = None
    if feed is not None:
        session = model.sessions[graph]
        outputs = [output.name for output in session.get_outputs()]

        def bare() -> object:
            return session.run(outputs, feed)

    if network is None:
        return runtime, bare, None
    import torch

    def eager() -> object:
        with torch.inference_mode():
            tx, te = torch.from_numpy(x), torch.from_numpy(eps)
            if graph == "log_prob":
                return network.log_prob(tx, te)
            if graph == "grid_log_prob":
                return network.grid_log_prob(tx, te)
            if graph == "set_log_prob":
                return network.set_log_prob(tx, te[:, None])
            if graph == "encoded_set_log_prob":
                return network.encoded_set_log_prob(network.encode(tx), te[:, None])
            if graph == "sample":
                return network.sample(tx, n)
            return getattr(network, graph)(tx)

    return runtime, bare, eager


def _interleaved(
    calls: list[Callable[[], object] | None], seconds: float, warmup: int = 5
) -> list[np.ndarray | None]:
    r"""The call times of each of ``calls`` (``None`` for one not made), measured in
    :data:`ROUNDS` alternating rounds of ``seconds / ROUNDS`` each and pooled, so that a slow
    spell of a shared host falls on every caller alike rather than on whichever was being
    timed."""
    times: list[list[np.ndarray]] = [[] for _ in calls]
    for index in range(ROUNDS):
        first = warmup if index == 0 else 1
        for call, pooled in zip(calls, times, strict=True):
            if call is not None:
                pooled.append(timings(call, seconds / ROUNDS, warmup=first))
    return [np.concatenate(pooled) if pooled else None for pooled in times]


def _latency(times: np.ndarray | None) -> dict[str, float] | None:
    if times is None:
        return None
    return {
        "median_us": float(np.median(times) * 1e6),
        "p90_us": float(np.percentile(times, 90) * 1e6),
        "calls": len(times),
    }


def bench(
    export: str | Path,
    threads: int = 1,
    torch_eager: bool = True,
    seconds: float = 0.5,
    memory: bool = True,
    frames: bool = True,
) -> dict[str, Any]:
    r"""Times every graph of an export folder with onnxruntime and, where it can, torch eager.

    Arguments:
        export: A folder written by ``zoo export --onnx``.
        threads: Threads of onnxruntime (intra-op) and of torch.
        torch_eager: Whether to time the torch model too, when its run folder is here.
        seconds: Time spent on each engine's measurement, in :data:`ROUNDS` rounds that
            alternate with the other engine's (at least 3 calls a round).
        memory: Whether to measure the loaded model's resident memory, in a fresh process
            (:func:`loaded_memory`).
        frames: Whether to time a TRN frame's operation (:data:`FRAME_SURFACES` surfaces),
            the bench's longest step for flows.

    Returns:
        The results: ``graphs`` (latency at batch 1, throughput at batch 1,024, each for the
        runtime, the bare session and torch, and the speed-up), ``floor``, ``trn_frame``,
        ``memory`` and ``targets``.

    Raises:
        InputError: Not a loadable export folder, or a bad ``threads``.
    """
    model = DensityModel.load(export, threads=threads)
    # Random conditions lie outside most training ranges: without held-out ones the range
    # check is off, and timed on its own.
    conditions = _held_out_conditions(model)
    if conditions is None:
        model.out_of_range_policy = "ignore"
    network, torch_note = _torch_model(model.folder, model.manifest) if torch_eager else (None, "not asked for")
    with _torch_threads(threads) if network is not None else contextlib.nullcontext():
        graphs, trn_frame = _measure(model, network, seconds, conditions, frames)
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
        "conditions": "conditions inside the training range, range check on"
        if conditions is not None and not model._warned
        else "random conditions, range check off",
        "graphs": graphs,
        "floor": _floor(threads, seconds),
        "trn_frame": trn_frame,
        "range_check": _range_check(model, seconds),
        "memory": loaded_memory(model.folder, repeats=1) if memory else None,
    }
    results["targets"] = _targets(results)
    return results


def _measure(
    model: DensityModel,
    network: Any,
    seconds: float,
    conditions: np.ndarray | None,
    frames: bool,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    r"""The graphs' rows and, with ``frames``, the TRN frames of :func:`bench`."""
    rng = np.random.default_rng(2025)
    graphs = []
    for graph in GRAPHS:
        if graph not in model.graphs and not (graph == "sample" and model.can_sample):
            continue
        row: dict[str, Any] = {"graph": graph}
        for batch in BATCHES:
            calls = _calls(graph, model, network, *_inputs(model, batch, rng, conditions))
            ours, bare, theirs = _interleaved(list(calls), seconds)
            if batch == 1:
                row["batch1"] = {
                    "onnxruntime": _latency(ours),
                    "bare": _latency(bare),
                    "overhead_us": float((np.median(ours) - np.median(bare)) * 1e6)
                    if bare is not None
                    else None,
                    "torch": _latency(theirs),
                    "speedup": float(np.median(theirs) / np.median(ours))
                    if theirs is not None
                    else None,
                }
            else:
                row[f"batch{batch}"] = {
                    "onnxruntime_rows_per_s": _rate_of(batch, ours),
                    "bare_rows_per_s": _rate_of(batch, bare),
                    "torch_rows_per_s": _rate_of(batch, theirs),
                }
        graphs.append(row)
    if not frames:
        return graphs, []

    x = _inputs(model, FRAME_SURFACES, rng, conditions)[0]
    grid = _surface_grid(model, rng)
    timed = []
    cases = [("grid_log_prob", grid, 1)]
    if model.family == "flow":
        cases.append(("sample", grid, FRAME_SAMPLES))
    for graph, eps, n in cases:
        runtime, _, eager = _calls(graph, model, network, x, eps, n)
        ours, theirs = _interleaved([runtime, eager], 2 * seconds, warmup=2)
        timed.append(
            {
                "operation": graph,
                "surfaces": FRAME_SURFACES,
                "evaluations": FRAME_SURFACES * (len(eps) if graph == "grid_log_prob" else n),
                "onnxruntime_ms": float(np.median(ours) * 1e3),
                "torch_ms": float(np.median(theirs) * 1e3) if theirs is not None else None,
            }
        )
    return graphs, timed


def _rate_of(batch: int, times: np.ndarray | None) -> float | None:
    return None if times is None else float(batch / np.median(times))


IDENTITY_GRAPH = bytes.fromhex(
    "08083a500a100a017812017922084964656e7469747912086964656e746974795a180a017812130a1108"
    "01120d0a07120562617463680a02080262180a017912130a110801120d0a07120562617463680a0208"
    "0242040a001012"
)
r"""An ONNX model (IR 8, opset 18) whose graph returns its float32 input ``x`` :math:`(B, 2)`
as ``y``: the floor's graph, serialised here so that the bench needs no onnx."""


def _floor(threads: int, seconds: float) -> dict[str, Any]:
    r"""An identity graph's batch-1 call in the runtime's session options, bare
    (``InferenceSession.run``) and through a bound call (IO binding): what no call of a graph
    goes below."""
    from zoo.runtime.binding import BoundCall
    from zoo.runtime.model import _session

    session = _session(IDENTITY_GRAPH, Path("identity.onnx"), threads, {})
    x = np.zeros((1, 2), np.float32)
    results = session.run(["y"], {"x": x})
    bound = BoundCall(session, ["x"], [x], ["y"], results)

    def through_binding() -> object:
        bound.load(x)
        return bound.run()

    bare, binding = _interleaved([lambda: session.run(["y"], {"x": x}), through_binding], seconds)
    return {"bare": _latency(bare), "bound": _latency(binding)}


_MEMORY = """
import sys
from pathlib import Path

import numpy as np
import zoo.runtime


def rss():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024


before = rss()
model = zoo.runtime.DensityModel.load(sys.argv[1], out_of_range="ignore")
x = np.zeros((1, *model.condition_shape), np.float32)
model.log_prob(x, np.zeros((1, model.K), np.float32))
print(rss() - before)
"""


def loaded_memory(folder: str | Path, repeats: int = 3) -> dict[str, Any] | None:
    r"""The resident memory a fresh process gains by loading an export (every graph) and
    calling ``log_prob`` once, after importing numpy and onnxruntime: the median of
    ``repeats`` processes, in bytes. ``None`` where ``/proc`` does not say (not Linux)."""
    if not Path("/proc/self/status").is_file():
        return None
    gains = []
    for _ in range(repeats):
        out = subprocess.run(
            [sys.executable, "-c", _MEMORY, str(folder)],
            capture_output=True,
            text=True,
            check=True,
        )
        gains.append(int(out.stdout.split()[-1]))
    return {"loaded_bytes": int(statistics.median(gains)), "processes": repeats}


def thread_sweep(
    export: str | Path,
    threads: tuple[int, ...] = THREADS,
    seconds: float = 1.0,
    batches: tuple[int, ...] = BATCHES,
) -> dict[str, Any]:
    r"""The throughput of one :class:`~zoo.runtime.DensityModel` shared by several threads:
    each thread calls ``log_prob`` for ``seconds`` on its own inputs; the rows a second of
    all threads together, per batch and thread count. onnxruntime releases the GIL while a
    graph runs, so threads overlap in the graph and queue for the Python around it.

    Arguments:
        export: An export folder or a registry model's name.
        threads: The thread counts.
        seconds: How long the threads call, per batch and count.
        batches: The batch sizes.
    """
    model = DensityModel.load(export)
    rng = np.random.default_rng(4)
    conditions = _held_out_conditions(model)
    rows = []
    for batch in batches:
        inputs = _inputs(model, batch, rng, conditions)
        for count in threads:
            calls, elapsed = _shared_calls(model, inputs, count, seconds)
            rows.append(
                {
                    "batch": batch,
                    "threads": count,
                    "calls": calls,
                    "rows_per_s": calls * batch / elapsed,
                }
            )
    return {
        "format": BENCH_FORMAT,
        "model_id": model.model_id,
        "machine": describe_machine(),
        "seconds": seconds,
        "rows": rows,
    }


def _shared_calls(
    model: DensityModel, inputs: tuple[np.ndarray, ...], count: int, seconds: float
) -> tuple[int, float]:
    r"""The ``log_prob`` calls ``count`` threads make on one model in about ``seconds``, and
    the seconds they took."""
    calls = [0] * count
    stop = threading.Event()

    def work(index: int) -> None:
        while not stop.is_set():
            model.log_prob(*inputs)
            calls[index] += 1

    workers = [threading.Thread(target=work, args=(i,)) for i in range(count)]
    started = time.perf_counter()
    for worker in workers:
        worker.start()
    time.sleep(seconds)
    stop.set()
    for worker in workers:
        worker.join()
    return sum(calls), time.perf_counter() - started


def thread_table(results: dict[str, Any]) -> Table:
    r"""The results of :func:`thread_sweep` as a table."""
    table = Table(title=f"{results['model_id']}: one model shared by threads, log_prob")
    for column in ("batch", "threads", "rows / s", "× one thread"):
        table.add_column(column, justify="right")
    single = {row["batch"]: row["rows_per_s"] for row in results["rows"] if row["threads"] == 1}
    for row in results["rows"]:
        table.add_row(
            f"{row['batch']:,}",
            str(row["threads"]),
            f"{row['rows_per_s']:,.0f}",
            f"{row['rows_per_s'] / single[row['batch']]:.2f}" if row["batch"] in single else "—",
        )
    return table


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
    overheads = [
        row["batch1"]["overhead_us"]
        for row in results["graphs"]
        if row["graph"] in ("log_prob", "set_log_prob", "encoded_set_log_prob")
    ]
    value = max(overheads)
    targets.append(
        {
            "target": "batch-1 runtime above the bare session, worst scoring graph (µs)",
            "value": value,
            "limit": TARGETS["overhead_batch1_us"],
            "comparison": "<=",
            "met": value <= TARGETS["overhead_batch1_us"],
        }
    )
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
    frame = next((f for f in results["trn_frame"] if f["operation"] == operation), None)
    value = None if frame is None else frame["onnxruntime_ms"]
    targets.append(
        {
            "target": f"TRN frame, {operation} (ms)",
            "value": value,
            "limit": TARGETS["trn_frame_ms"],
            "comparison": "<=",
            "met": value <= TARGETS["trn_frame_ms"] if value is not None else None,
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
        "runtime b=1 µs",
        "bare b=1 µs",
        "above bare µs",
        "torch b=1 µs",
        "speed-up",
        "runtime b=1024 /s",
        "bare b=1024 /s",
        "torch b=1024 /s",
    ):
        table.add_column(column, justify="left" if column == "graph" else "right")
    for row in results["graphs"]:
        one, many = row["batch1"], row["batch1024"]
        overhead = one.get("overhead_us")
        table.add_row(
            row["graph"],
            _us(one["onnxruntime"]),
            _us(one.get("bare")),
            "—" if overhead is None else f"{overhead:+.1f}",
            _us(one["torch"]),
            "—" if one["speedup"] is None else f"{one['speedup']:.1f}×",
            _rate(many["onnxruntime_rows_per_s"]),
            _rate(many.get("bare_rows_per_s")),
            _rate(many["torch_rows_per_s"]),
        )
    for frame in results["trn_frame"]:
        torch_ms = frame["torch_ms"]
        table.add_row(
            f"TRN {frame['operation']}",
            f"{frame['onnxruntime_ms']:.2f} ms",
            "",
            "",
            "—" if torch_ms is None else f"{torch_ms:.2f} ms",
            "—" if torch_ms is None else f"{torch_ms / frame['onnxruntime_ms']:.1f}×",
            f"{frame['evaluations']:,} values",
            "",
            "",
        )
    caption = [
        "b=1: median / p90 latency; b=1024: rows per second; bare: the graph's own "
        f"InferenceSession.run, without the runtime's checks; {results['conditions']}"
    ]
    floor = results.get("floor")
    if floor is not None:
        caption.append(
            "floor, an identity graph at b=1: "
            f"{floor['bare']['median_us']:.1f} µs bare, {floor['bound']['median_us']:.1f} µs "
            "through IO binding"
        )
    memory = results.get("memory")
    if memory is not None:
        caption.append(
            "resident memory of the loaded model, all graphs: "
            f"{memory['loaded_bytes'] / 2**20:.1f} MiB"
        )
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
