"""A load test of one model shared by threads: every output against the serial one.

For each model and scoring graph (`log_prob`, `set_log_prob`, `encoded_set_log_prob`,
`params`), 4 threads each make 20,000 calls on one `DensityModel`, cycling in their own order
through a pool of inputs of two batch sizes (so that bound calls and the checked path
interleave), and every output is compared bit for bit with the serial output of the same
input. Reports the calls, the mismatches and errors (both must be 0) and the calls a second.
Writes benchmarks/results/thread_load.json.

    python benchmarks/thread_load.py [MODEL ...] [--threads 4] [--calls 20000]
"""

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.export.bench import _held_out_conditions, _inputs
from zoo.runtime import DensityModel

RESULTS = Path(__file__).parent / "results"
DEFAULT = ("sged-mixture.scalar-k2", "gmm.trn-synthetic")
POOL = 16


def calls_of(model: DensityModel, graph: str, x: np.ndarray, eps: np.ndarray):
    """The call of ``graph`` on one pool entry, returning its outputs' bytes."""
    if graph == "log_prob":
        return lambda: model.log_prob(x, eps).tobytes()
    if graph == "set_log_prob":
        sets = np.stack([eps, -eps], 1)
        return lambda: model.set_log_prob(x, sets).tobytes()
    if graph == "encoded_set_log_prob":
        features, sets = model.encode(x), np.stack([eps, -eps], 1)
        return lambda: model.encoded_set_log_prob(features, sets).tobytes()
    return lambda: b"".join(value.tobytes() for value in model.params(x).values())


def load_test(model: DensityModel, graph: str, threads: int, calls: int) -> dict:
    rng = np.random.default_rng(7)
    conditions = _held_out_conditions(model)
    pool = [calls_of(model, graph, *_inputs(model, rows, rng, conditions))
            for rows in (1, 3) * (POOL // 2)]  # fmt: skip
    serial = [call() for call in pool]
    mismatches, errors, done = [0] * threads, [], [0] * threads

    def work(index: int) -> None:
        order = np.random.default_rng(index).integers(len(pool), size=calls)
        try:
            for entry in order:
                if pool[entry]() != serial[entry]:
                    mismatches[index] += 1
                done[index] += 1
        except Exception as error:  # noqa: BLE001 - the load test reports what a thread raised
            errors.append(f"{type(error).__name__}: {error}")

    workers = [threading.Thread(target=work, args=(i,)) for i in range(threads)]
    started = time.perf_counter()
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    seconds = time.perf_counter() - started
    return {
        "graph": graph,
        "threads": threads,
        "calls": sum(done),
        "mismatches": sum(mismatches),
        "errors": errors[:5],
        "calls_per_s": sum(done) / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", default=list(DEFAULT))
    parser.add_argument("--threads", type=int, default=4)
    parser.add_argument("--calls", type=int, default=20_000)
    parser.add_argument("--json", type=Path, default=RESULTS / "thread_load.json")
    args = parser.parse_args()
    rows = []
    for name in args.models:
        model = DensityModel.load(name)
        for graph in ("log_prob", "set_log_prob", "encoded_set_log_prob", "params"):
            if graph in model.graphs:
                rows.append({"model": model.model_id,
                             **load_test(model, graph, args.threads, args.calls)})  # fmt: skip
    table = Table(title=f"{args.threads} threads × {args.calls:,} calls on one model")
    for column in ("model", "graph", "calls", "mismatches", "errors", "calls / s"):
        table.add_column(column, justify="left" if column in ("model", "graph") else "right")
    for row in rows:
        table.add_row(row["model"], row["graph"], f"{row['calls']:,}", str(row["mismatches"]),
                      str(len(row["errors"])), f"{row['calls_per_s']:,.0f}")  # fmt: skip
    Console().print(table)
    results = {"machine": describe_machine(), "command": "python benchmarks/thread_load.py",
               "rows": rows}  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
