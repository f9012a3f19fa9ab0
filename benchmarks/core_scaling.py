"""How much faster two processes finish twice the work than one process finishes it once, for
work that lives in a core's own cache: the ceiling of any two-worker speed-up on this machine.

Each workload runs for a fixed number of iterations in one process, then in two processes at
once; the speed-up is 2 t_1 / t_2, and the CPU seconds per iteration show whether a core got
slower while the other worked (shared caches, memory bandwidth, a clock that drops with load, or
virtual cores that share a physical one). The workloads: a pure Python integer loop, a 64 x 64
FFT cross-correlation (the NCC of a TRN surface, working set 100 KB), and a 2 MiB numpy sum that
fits in L2. Prints a table and writes benchmarks/results/core_scaling.json.

    python benchmarks/core_scaling.py [--seconds 5]
"""

import argparse
import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine


def python_loop() -> None:
    total = 0
    for i in range(20_000):
        total += i * i % 7


WINDOW, TEMPLATE = np.random.default_rng(0).standard_normal((2, 64, 64))
ARRAY = np.ones(2**18)


def fft_correlation() -> None:
    np.fft.irfft2(np.fft.rfft2(WINDOW) * np.conj(np.fft.rfft2(TEMPLATE)), s=(64, 64))


def array_sum() -> None:
    ARRAY.sum()


WORKLOADS = {"python loop": python_loop, "fft 64x64": fft_correlation, "sum 2 MiB": array_sum}


def run(name: str, iterations: int) -> tuple[float, float]:
    r"""Wall and CPU seconds of ``iterations`` calls of a workload in this process."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = WORKLOADS[name]
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(iterations):
        work()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="of one process, roughly")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/core_scaling.json"))
    args = parser.parse_args()

    context = multiprocessing.get_context("spawn")
    results = []
    with context.Pool(2) as pool:
        for name in WORKLOADS:
            calibration = pool.apply(run, (name, 100))[0] / 100
            iterations = max(1, int(args.seconds / calibration))
            one = pool.apply(run, (name, iterations))
            start = time.perf_counter()
            pair = pool.starmap(run, [(name, iterations)] * 2)
            both = time.perf_counter() - start
            results.append(
                {
                    "workload": name,
                    "iterations": iterations,
                    "one_process_seconds": one[0],
                    "two_processes_seconds": both,
                    "speedup": 2 * one[0] / both,
                    "cpu_us_per_iteration_alone": one[1] / iterations * 1e6,
                    "cpu_us_per_iteration_in_pair": sum(c for _, c in pair) / 2 / iterations * 1e6,
                }
            )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"machine": describe_machine(), "results": results}, indent=2))

    table = Table(title="two processes against one, on work that stays in a core's cache")
    for column in ("workload", "speed-up", "CPU µs / iteration alone", "in a pair"):
        table.add_column(column)
    for row in results:
        table.add_row(
            row["workload"],
            f"{row['speedup']:.2f}x",
            f"{row['cpu_us_per_iteration_alone']:.1f}",
            f"{row['cpu_us_per_iteration_in_pair']:.1f}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
