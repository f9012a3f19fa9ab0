"""Estimators at embedded speed: each filter's update and whole frame, per family and landmarks.

Every shipped TRN family flies the first frames of the benchmark flight (`flights/benchmark.toml`,
one seed) in its own closed loop with the particle filter, the Gaussian-sum filter at a cap of
M = 1, 4 and 8 components, and the robust EKF (the last two for the families with a params
graph), at L = 10, 30 and 60 landmarks a frame, on one thread. Per run it records the median
over the frames after the first of the times `zoo.estimators.fly.fly_model` measures: encoding
the surfaces into the frame's likelihood, the grid fix, and the filter's update (prediction,
proposal and update, with the likelihood calls inside it); the frame is their sum. It writes
`benchmarks/results/estimator_speed.json` and `estimator_speed.png` (ms per frame against
landmarks), and prints the table of issue 42's targets.

    OMP_NUM_THREADS=1 python benchmarks/estimator_speed.py
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.files import write_json  # noqa: E402
from zoo.core.machine import describe_machine  # noqa: E402
from zoo.errors import InputError  # noqa: E402
from zoo.estimators import FilterSettings, Flight, load_flight_recipe  # noqa: E402
from zoo.estimators.fix import FixSearch  # noqa: E402
from zoo.estimators.fly import fly_model  # noqa: E402
from zoo.estimators.landmark_mixtures import check_params  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402

MODELS = (
    "gmm.trn-loop",
    "fixed-gaussian.trn-loop",
    "sged-mixture.trn-synthetic",
    "flow.trn-synthetic",
    "flow-loop.trn-synthetic",
)
LANDMARKS = (10, 30, 60)
COMPONENTS = (1, 4, 8)
STAGES = ("encode_ms", "fix_ms", "update_ms", "likelihood_ms")


def has_params(model: DensityModel) -> bool:
    try:
        check_params(model)
    except InputError:
        return False
    return True


def runs(model: DensityModel) -> list[tuple[str, int | None]]:
    r"""The filters a model flies with: the particle filter, and with a params graph the
    Gaussian-sum filter at each cap and the EKF."""
    filters: list[tuple[str, int | None]] = [("particle", None)]
    if has_params(model):
        filters += [("gsf", m) for m in COMPONENTS] + [("ekf", None)]
    return filters


def timed(flight: Flight, model: DensityModel, kind: str, components: int | None) -> dict:
    settings = FilterSettings() if components is None else FilterSettings(components=components)
    run = fly_model(flight, model, settings, FixSearch.for_matcher(flight.config), filter=kind)
    seen = run.landmarks[1:] > 0
    medians = {stage: float(np.median(getattr(run, stage)[1:][seen])) for stage in STAGES}
    frame = (run.encode_ms + run.fix_ms + run.update_ms)[1:][seen]
    return {**medians, "frame_ms": float(np.median(frame)), "frames": int(seen.sum())}


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4.5), sharey=True)
    for axis, (kind, components) in zip(
        axes, [("particle", None), ("gsf", 8), ("ekf", None)], strict=True
    ):
        for name in MODELS:
            rows = [
                r for r in results
                if r["model"] == name and r["filter"] == kind and r["components"] == components
            ]  # fmt: skip
            if rows:
                axis.plot([r["landmarks"] for r in rows], [r["frame_ms"] for r in rows], "o-",
                          label=name)  # fmt: skip
        axis.set_title(kind if components is None else f"{kind}, M = {components}")
        axis.set_xlabel("landmarks a frame")
        axis.set_yscale("log")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("ms a frame (encode + fix + update), one thread")
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=Path("flights/benchmark.toml"))
    parser.add_argument("--seed", type=int, default=7374)
    parser.add_argument("--frames", type=int, default=21, help="frames a run, the first not timed")
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/estimator_speed.json")
    )
    args = parser.parse_args()
    console = Console(width=160)
    models = {name: DensityModel.load(name) for name in MODELS}
    base = load_flight_recipe(args.recipe)
    results = []
    for landmarks in LANDMARKS:
        recipe = dataclasses.replace(
            base,
            seed=args.seed,
            frames=args.frames,
            landmarks=dataclasses.replace(base.landmarks, per_frame=landmarks),
        )
        flight = Flight.from_recipe(recipe)
        for name, model in models.items():
            for kind, components in runs(model):
                entry = timed(flight, model, kind, components)
                results.append({"model": name, "filter": kind, "components": components,
                                "landmarks": landmarks, **entry})  # fmt: skip
                console.print(f"L = {landmarks}: {name} {kind} M = {components}: "
                              f"{entry['frame_ms']:.1f} ms a frame")  # fmt: skip

    table = Table(title="median ms a frame, one thread (encode · fix · update = frame)")
    for column in ("model", "filter", "M", "L", "encode", "fix", "update", "frame"):
        table.add_column(column, justify="left" if column in ("model", "filter") else "right")
    for r in results:
        table.add_row(
            r["model"], r["filter"], "" if r["components"] is None else str(r["components"]),
            str(r["landmarks"]), f"{r['encode_ms']:.2f}", f"{r['fix_ms']:.2f}",
            f"{r['update_ms']:.2f}", f"{r['frame_ms']:.2f}",
        )  # fmt: skip
    console.print(table)

    def update(model: str, kind: str, components: int | None = None) -> float:
        return next(
            r["update_ms"] for r in results
            if r["model"] == model and r["filter"] == kind and r["components"] == components
            and r["landmarks"] == 30
        )  # fmt: skip

    particle = update("gmm.trn-loop", "particle")
    gsf, ekf = update("gmm.trn-loop", "gsf", 8), update("gmm.trn-loop", "ekf")
    frames = {
        name: max(r["frame_ms"] for r in results if r["model"] == name and r["landmarks"] == 30)
        for name in MODELS
    }
    targets = {
        "gsf_update_ms_le_1.5": {"value": gsf, "met": gsf <= 1.5},
        "ekf_update_ms_le_0.5": {"value": ekf, "met": ekf <= 0.5},
        "gsf_le_quarter_particle": {"value": gsf / particle, "met": gsf <= 0.25 * particle},
        "ekf_le_quarter_particle": {"value": ekf / particle, "met": ekf <= 0.25 * particle},
        "particle_update_ms_le_6": {"value": particle, "met": particle <= 6},
        "frames_ms": {
            name: {"value": ms, "met": ms <= (100 if name.startswith("flow") else 20)}
            for name, ms in frames.items()
        },
    }
    console.print(targets)
    write_json(args.json, {
        "command": "python benchmarks/estimator_speed.py",
        "machine": describe_machine(),
        "recipe": str(args.recipe), "seed": args.seed, "frames": args.frames,
        "results": results, "targets": targets,
    })  # fmt: skip
    plot(results, args.json.with_suffix(".png"))
    console.print(f"wrote {args.json} and {args.json.with_suffix('.png')}")


if __name__ == "__main__":
    main()
