"""Training that streams its split from the shards: memory, epoch time, and torchrun ranks.

1. Epoch time on trn-synthetic@1.0.0 (100,000 surfaces, 0.74 GB of float32 train + val rows):
   the gaussian family for 3 epochs loaded in memory (the default below the 1 GB budget), and
   streamed (`--memory-budget 0`) read in the training process and by one reading worker
   (`--loader-workers 1`), in --rounds rounds of the three in turn. Seconds per epoch: the
   median of every run's epochs after its first, from the train logs; and each run's peak
   resident memory (the training process, and the largest reading worker).
2. Memory on trn-million@1.0.0 (1,000,000 surfaces, 6.7 GB): one streamed epoch of each family
   in --families (the gaussian by default), with its peak resident memory per process.
3. Two torchrun ranks against one process on the same global batches, the gaussian for 2
   epochs, in memory and streamed (one process given the two ranks' `--streams 2`), on
   trn-tiny@1.0.0 (6 steps an epoch) and trn-synthetic@1.0.0 (196): the largest gap of their
   train and validation NLL, and the shards each rank reads (the plan of `zoo.data.stream`).

Each training runs alone in a child process with one thread. Prints the tables and writes
benchmarks/results/streaming.json.

    python benchmarks/streaming.py [--parts epoch memory torchrun] [--families F ...] [--rounds 2]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.core.run_folder import LOG  # noqa: E402
from zoo.data import Dataset, build_dataset, load_recipe  # noqa: E402
from zoo.data.stream import stream_shards  # noqa: E402

RUNS = Path("benchmarks/runs/streaming")
TARGETS = {"epoch_ratio": 1.15, "peak_gb": 2.0}


def child(arguments: list[str]) -> None:
    """Trains in this process and prints its peak resident memory, and its workers'."""
    from zoo.cli import run as run_command

    start = time.perf_counter()
    try:
        code = run_command(["train", *arguments])
    finally:
        peak = {
            "wall_seconds": time.perf_counter() - start,
            "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
            "worker_peak_gb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6,
        }
        print("PEAK " + json.dumps(peak), flush=True)
    sys.exit(code)


def run(dataset: str, family: str, out: Path, *options: str) -> dict:
    """One training in a child process: its epochs' seconds and its peak memory."""
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, __file__, "--child", dataset, "--family", family,
               "--out", str(out), *options]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    peak = json.loads(done.stdout.split("PEAK ")[-1])
    log = [json.loads(line) for line in (out / LOG).read_text().splitlines()]
    ends = [entry["seconds"] for entry in log]
    seconds = [b - a for a, b in zip([0.0, *ends], ends, strict=False)]
    return {"epochs": log, "epoch_seconds": seconds, **peak}


def epoch_part(console: Console, rounds: int) -> dict:
    variants = {
        "in memory": (),
        "streamed": ("--memory-budget", "0"),
        "streamed, 1 reading worker": ("--memory-budget", "0", "--loader-workers", "1"),
    }
    results: dict = {name: [] for name in variants}
    # Rounds of every variant in turn, so that a slow spell of a shared host falls on all.
    for round_ in range(rounds):
        for name, options in variants.items():
            out = RUNS / f"epoch.{len(options)}.{round_}"
            results[name].append(
                run("trn-synthetic@1.0.0", "gaussian", out, "--max-epochs", "3", *options)
            )
    table = Table(title=f"trn-synthetic@1.0.0, gaussian, {rounds} rounds of 3 epochs, one thread")
    for column in ("input", "s / epoch", "vs in memory", "peak GB", "worker peak GB"):
        table.add_column(column, justify="left" if column == "input" else "right")
    summary = {}
    for name, runs in results.items():
        # The first epoch of a run warms up the allocator and caches: the later ones count.
        later = [s for r in runs for s in r["epoch_seconds"][1:]]
        summary[name] = {
            "seconds_per_epoch": statistics.median(later),
            "epoch_seconds": later,
            "peak_gb": max(r["peak_gb"] for r in runs),
            "worker_peak_gb": max(r["worker_peak_gb"] for r in runs),
            "runs": runs,
        }
    memory = summary["in memory"]["seconds_per_epoch"]
    for name, result in summary.items():
        result["ratio"] = result["seconds_per_epoch"] / memory
        table.add_row(
            name,
            f"{result['seconds_per_epoch']:.1f}",
            f"{result['ratio']:.3f}",
            f"{result['peak_gb']:.2f}",
            f"{result['worker_peak_gb']:.2f}",
        )
    console.print(table)
    return summary


def memory_part(console: Console, families: list[str]) -> dict:
    results = {}
    for family in families:
        out = RUNS / f"million.{family}"
        options = ("--max-epochs", "1", "--loader-workers", "1")
        results[family] = run("trn-million@1.0.0", family, out, *options)
    table = Table(title="trn-million@1.0.0 (1,000,000 surfaces), one streamed epoch")
    for column in ("family", "s / epoch", "peak GB", "worker peak GB", "val NLL"):
        table.add_column(column, justify="left" if column == "family" else "right")
    for family, result in results.items():
        table.add_row(
            family,
            f"{statistics.median(result['epoch_seconds']):.0f}",
            f"{result['peak_gb']:.2f}",
            f"{result['worker_peak_gb']:.2f}",
            f"{result['epochs'][-1]['val_nll']:.4f}",
        )
    console.print(table)
    return results


def _ranks(dataset: str, name: str, options: list[str]) -> tuple[list[dict], list[dict]]:
    """One process, then two torchrun ranks: their train logs."""
    one = run(dataset, "gaussian", RUNS / f"ranks.{name}.one", *options)["epochs"]
    out = RUNS / f"ranks.{name}.two"
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc-per-node", "2", "-m", "zoo", "train", dataset,
               "--family", "gaussian", "--out", str(out), *options]  # fmt: skip
    subprocess.run(command, capture_output=True, check=True)
    return one, [json.loads(line) for line in (out / LOG).read_text().splitlines()]


def torchrun_part(console: Console) -> dict:
    if not Path("datasets/trn-tiny/1.0.0/manifest.json").exists():
        build_dataset(load_recipe(Path("datasets/trn-tiny.toml")), progress=False)
    inputs = {"in memory": [], "streamed": ["--memory-budget", "0", "--streams", "2"]}
    table = Table(title="two torchrun ranks vs one process (gaussian, 2 epochs)")
    for column in ("dataset", "input", "steps", "train NLL, 1 process", "2 ranks", "largest gap"):
        table.add_column(column, justify="left" if column in ("dataset", "input") else "right")
    results = {}
    for dataset in ("trn-tiny@1.0.0", "trn-synthetic@1.0.0"):
        for name, options in inputs.items():
            key = f"{dataset.split('@')[0]}.{name.split()[-1]}"
            one, two = _ranks(dataset, key, ["--max-epochs", "2", *options])
            gap = max(
                abs(a[k] - b[k])
                for a, b in zip(one, two, strict=True)
                for k in ("train_nll", "val_nll")
            )
            results[key] = {"one": one, "two": two, "largest_gap": gap}
            table.add_row(
                dataset, name, str(one[-1]["step"]),
                " / ".join(f"{e['train_nll']:.6f}" for e in one),
                " / ".join(f"{e['train_nll']:.6f}" for e in two),
                f"{gap:.2g}",
            )  # fmt: skip
    shards = len(
        Dataset.open("trn-synthetic@1.0.0", verify=False).manifest["splits"]["train"]["shards"]
    )
    results["trn-synthetic_shards_by_rank"] = {
        epoch: stream_shards(shards, 2, 0, epoch) for epoch in range(2)
    }
    console.print(table)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["epoch", "memory", "torchrun"])
    parser.add_argument("--families", nargs="+", default=["gaussian"])
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the epoch part")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/streaming.json"))
    args = parser.parse_args()
    console = Console()
    new: dict = {}
    if "epoch" in args.parts:
        new["epoch"] = epoch_part(console, args.rounds)
    if "memory" in args.parts:
        new["memory"] = memory_part(console, args.families)
    if "torchrun" in args.parts:
        new["torchrun"] = torchrun_part(console)
    # Read last, so that parts measured by other invocations meanwhile are kept.
    results = json.loads(args.json.read_text()) if args.json.exists() else {}
    results["memory"] = {**results.get("memory", {}), **new.pop("memory", {})}
    results.update(new, machine=describe_machine(), targets=TARGETS)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2:])
    else:
        main()
