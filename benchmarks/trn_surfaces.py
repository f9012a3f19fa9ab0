"""TRN surfaces per second: per core (CPU time), by stage, and with 1 and 2 build workers.

The per-core rate is rows per CPU second of `SurfaceSimulator.draw` in this process
(`time.process_time`), which other jobs on a shared machine disturb far less than wall time;
the stage table splits it into terrain, camera, NCC and matching. The worker rows time
`build_dataset` end to end (simulation, gzip HDF5 writing, checksums, manifest) by wall clock,
and also report the CPU seconds the workers used. With --data, the class mix and residual
statistics of a built dataset are added. Prints tables and writes
benchmarks/results/trn_surfaces.json.

    python benchmarks/trn_surfaces.py [--rows 4096] [--build-rows 24000] [--repeats 3]
        [--data trn-synthetic@1.0.0]
"""

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import scipy
from rich.console import Console
from rich.table import Table

from zoo.core.machine import describe_machine
from zoo.data import Dataset, build_dataset
from zoo.data.recipe import parse_recipe
from zoo.trn import SurfaceSimulator, TRNConfig, ncc_surface, recentre, refine
from zoo.trn.camera import capture
from zoo.trn.matching import classify, second_peak
from zoo.trn.source import _BLOCK as BLOCK

TARGET_PER_CORE = 2_000
TARGET_SPEEDUP = 1.8


def machine() -> dict:
    return {
        **describe_machine(),
        "load_average": list(os.getloadavg()),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "h5py": h5py.__version__,
        "hdf5": h5py.version.hdf5_version,
    }


def per_core(simulator: SurfaceSimulator, rows: int, repeats: int) -> float:
    """Best rows per CPU second of drawing `rows` surfaces."""
    simulator.draw(np.random.default_rng(0), 64)
    best = 0.0
    for repeat in range(repeats):
        rng = np.random.default_rng(1 + repeat)
        start = time.process_time()
        simulator.draw(rng, rows)
        best = max(best, rows / (time.process_time() - start))
    return best


def stages(simulator: SurfaceSimulator, rows: int, repeats: int) -> dict[str, float]:
    """CPU microseconds per row of each stage, in the simulator's blocks, best of repeats."""
    config, block = simulator.config, BLOCK
    T, W, P = config.template_size, config.window_size, config.patch_size
    corner, centre = (P - T) // 2, simulator.condition_shape[0] // 2
    names = ("terrain", "camera", "ncc", "matching")
    best = dict.fromkeys(names, np.inf)
    for repeat in range(repeats):
        rng = np.random.default_rng(100 + repeat)
        spent = np.zeros(len(names))
        for _ in range(rows // block):
            clock = [time.process_time()]
            kinds = rng.choice(len(simulator.terrain_names), block, p=simulator.terrain_weights)
            reference, scene = simulator._patches(rng, kinds)
            clock.append(time.process_time())
            offset = rng.uniform(-config.max_offset, config.max_offset, (block, 2))
            angle = np.radians(rng.uniform(-config.rotation, config.rotation, block))
            scale = 1 + rng.uniform(-config.scale, config.scale, block)
            window = capture(rng, scene, W, offset, angle, scale, config.effects)
            clock.append(time.process_time())
            surface = ncc_surface(reference[:, corner : corner + T, corner : corner + T], window)
            clock.append(time.process_time())
            condition, peak = recentre(surface, simulator.condition_shape[0])
            residual = (W - T) / 2 + offset - peak - refine(condition)
            classify(residual, condition[:, centre, centre], second_peak(surface, peak))
            clock.append(time.process_time())
            spent += np.diff(clock)
        for name, value in zip(names, spent, strict=True):
            best[name] = min(best[name], 1e6 * value / (rows // block * block))
    return best


def build(rows: int, workers: int, repeats: int) -> dict[str, float]:
    """Best wall time of building `rows` rows in 12 shards, and the CPU time it used."""
    shard_rows = -(-rows // 10)
    data = {
        "name": "bench",
        "version": "1.0.0",
        "source": "trn-surface",
        "seed": 1,
        "shard_rows": shard_rows,
        "splits": {"train": 10 * shard_rows, "val": shard_rows, "test": shard_rows},
    }
    best = {"seconds": np.inf}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            recipe = parse_recipe(data, folder=Path(tmp))
            cpu = _cpu_seconds()
            start = time.perf_counter()
            build_dataset(recipe, root=Path(tmp), workers=workers, progress=False)
            seconds = time.perf_counter() - start
            if seconds < best["seconds"]:
                best = {"seconds": seconds, "cpu_seconds": _cpu_seconds() - cpu}
    total = 12 * shard_rows
    return {
        "rows": total,
        **best,
        "rows_per_s": total / best["seconds"],
        "rows_per_cpu_s": total / best["cpu_seconds"],
    }


def statistics(ref: str) -> dict:
    """Class mix and residual statistics over every row of a built TRN dataset."""
    data = Dataset.open(ref)
    residual, label, terrain = [], [], []
    for split in ("train", "val", "test"):
        for path in data.split(split).files:
            with h5py.File(path, "r") as file:
                residual.append(file["residual"][()])
                label.append(file["labels/match_class"][()])
                terrain.append(file["labels/terrain"][()])
    residual, label, terrain = (np.concatenate(x) for x in (residual, label, terrain))
    radius = np.hypot(*residual.T)
    classes, terrains = data.label_names["match_class"], data.label_names["terrain"]
    false = residual[label == classes.index("outlier")]
    inlier = radius[label == classes.index("inlier")]
    return {
        "dataset": data.identifier,
        "rows": len(label),
        "class_mix": {name: float(np.mean(label == i)) for i, name in enumerate(classes)},
        "within_1px": float(np.mean(radius <= 1)),
        "within_2px": float(np.mean(radius <= 2)),
        "inlier_median_px": float(np.median(inlier)),
        "inlier_p90_px": float(np.quantile(inlier, 0.9)),
        "outlier_median_px": float(np.median(np.hypot(*false.T))),
        "outlier_rms_px": np.sqrt(np.mean(false**2, axis=0)).tolist(),
        "residual_std_px": residual.std(axis=0).tolist(),
        "kurtosis": (np.mean(residual**4, axis=0) / np.mean(residual**2, axis=0) ** 2).tolist(),
        "outlier_fraction_by_terrain": {
            name: float(np.mean(label[terrain == i] == classes.index("outlier")))
            for i, name in enumerate(terrains)
        },
    }


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=4096, help="rows per per-core measurement")
    parser.add_argument("--build-rows", type=int, default=24_000, help="rows per build")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument("--data", help="a built trn-surface dataset to describe too")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/trn_surfaces.json"))
    args = parser.parse_args()

    config = TRNConfig()
    simulator = SurfaceSimulator(config)
    rate = per_core(simulator, args.rows, args.repeats)
    breakdown = stages(simulator, args.rows, args.repeats)
    builds = {workers: build(args.build_rows, workers, args.repeats) for workers in (1, 2)}
    speedup = builds[1]["seconds"] / builds[2]["seconds"]

    console = Console()
    geometry = f"{config.template_size} px template, {config.window_size} px window"
    table = Table(title=f"TRN surfaces ({geometry}, {config.patch_size} px map patch)")
    for column in ("measurement", "rows", "rows / CPU s", "rows / s (wall)", "target"):
        table.add_column(column, justify="left" if column == "measurement" else "right")
    table.add_row(
        "simulate, 1 process", f"{args.rows:,}", f"{rate:,.0f}", "", f"≥ {TARGET_PER_CORE:,}"
    )
    for workers, result in builds.items():
        table.add_row(
            f"zoo build-data, {workers} worker{'s' * (workers > 1)}",
            f"{result['rows']:,}",
            f"{result['rows_per_cpu_s']:,.0f}",
            f"{result['rows_per_s']:,.0f}",
            f"2 workers ≥ {TARGET_SPEEDUP}× 1" if workers == 2 else "",
        )
    console.print(table)
    console.print(f"2-worker speed-up (wall): {speedup:.2f}×")
    stage_table = Table(title=f"CPU µs per row by stage (blocks of {BLOCK} rows)")
    for key in breakdown:
        stage_table.add_column(key, justify="right")
    stage_table.add_row(*(f"{value:.0f}" for value in breakdown.values()))
    console.print(stage_table)
    described = statistics(args.data) if args.data else None
    if described:
        mix = ", ".join(f"{k} {v:.1%}" for k, v in described["class_mix"].items())
        rms = ", ".join(f"{v:.2f}" for v in described["outlier_rms_px"])
        kurtosis = ", ".join(f"{v:.1f}" for v in described["kurtosis"])
        lines = [
            f"{described['dataset']}, {described['rows']:,} rows: {mix}",
            f"within 1 px {described['within_1px']:.1%}, within 2 px "
            f"{described['within_2px']:.1%}; inlier |eps| median "
            f"{described['inlier_median_px']:.3f} px, 90% {described['inlier_p90_px']:.3f} px",
            f"outlier |eps| median {described['outlier_median_px']:.2f} px, RMS ({rms}) px; "
            f"kurtosis ({kurtosis})",
            "outliers by terrain: "
            + ", ".join(
                f"{k} {v:.1%}" for k, v in described["outlier_fraction_by_terrain"].items()
            ),
        ]
        console.print("\n".join(lines))
    info = machine()
    console.print(
        f"machine: {info['cpu']}, {info['cores']} cores, load average "
        f"{', '.join(f'{x:.1f}' for x in info['load_average'])}"
    )
    results = {
        "machine": info,
        "config": {"template_size": config.template_size, "window_size": config.window_size},
        "per_core_rows_per_cpu_s": rate,
        "stages_cpu_us_per_row": breakdown,
        "builds": {str(workers): result for workers, result in builds.items()},
        "speedup_2_workers": speedup,
        "targets": {"per_core": TARGET_PER_CORE, "speedup": TARGET_SPEEDUP},
        "dataset": described,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
