"""Every model in the loop of simulated TRN flights: fix and filter errors, lost track, timing.

Flies each exported model (by default every family trained on `--dataset`, trn-synthetic or
trn-loop, with that dataset's fixed Gaussian + uniform background as current practice) over the
benchmark flight with several seeds (each seed a different procedural map, path, odometry and
camera), with `zoo.estimators.fly_model`: a particle filter of 1,000 particles and the per-frame
fix over 30 landmarks a frame. Pools the frames of all seeds per model and reports CEP50, p90,
RMSE, the fraction of frames beyond 3x the best model's median, lost track (filter error beyond
the search radius), 95%-ellipse coverage and NEES, and the time per frame on one core
(onnxruntime and numpy on one thread; the likelihood call, the filter update, the fix and both
together). It also flies the best learned model with a plain bootstrap filter (no proposal about
the fix) and with progressive correction, to measure what the proposal buys, and times the
flight simulator itself, and the fix error of an oracle that averages the true inliers (the
floor of any density that weighs inliers alike). Prints the tables and writes
benchmarks/results/flight.json, and the first seed's tracks, errors and their CDFs in
benchmarks/results/flight/. The filter's proposal settings (`FilterSettings`) were chosen on the
first 40 frames of seed 7373, which the default seeds leave out. With `--estimator gtsam` each
model with Gaussian params also fixes every frame by Levenberg-Marquardt on GTSAM factors from
the same matches (a row of its own).

With `--estimator gsf` (and `--estimator ekf`) each model with params also flies the loop
with the Gaussian-sum filter (the robust EKF), a row `<model> · gsf` beside its particle filter.

`--suite stress` flies instead every flight of flights/stress/ (a water crossing, sparse
landmarks, strong drift, a bad start, repetitive fields and a photograph of the Moon as the
map, which needs scikit-image) with three seeds of each recipe's own, every model of
`STRESS_MODELS` that is exported: per flight and model the errors, lost track, coverage and
NEES, the windows' true offsets, and after each textureless stretch the frames to re-acquire
and the filter's re-acquisition events; a learned model is judged against the fixed Gaussian +
background of its own dataset and, a trn-loop model, against the best learned trn-synthetic
model that held track on that flight. It writes benchmarks/results/flight_stress.json.

    python benchmarks/flight.py [--seeds 7374 7375 7376] [--frames 200] [--models DIR ...]
        [--dataset trn-synthetic] [--estimator gtsam|gsf|ekf ...] [--json FILE]
    python benchmarks/flight.py --suite stress [--stress-seeds 3] [--models DIR ...]
        [--estimator gsf|ekf ...]
"""

import os

# One core: onnxruntime is asked for one thread by the runtime, numpy's BLAS here.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from importlib.metadata import version  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.errors import InputError, MissingExtra  # noqa: E402
from zoo.estimators import FilterSettings, Flight, load_flight_recipe  # noqa: E402
from zoo.estimators.fix import FixSearch  # noqa: E402
from zoo.estimators.flight_plots import plot_flight  # noqa: E402
from zoo.estimators.fly import (  # noqa: E402
    UNFAMILIAR_POWER,
    fly_model,
    frame_fixers,
    split_estimators,
    summarise,
)
from zoo.estimators.landmark_mixtures import check_params  # noqa: E402
from zoo.estimators.navigation import error_summary  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402

FAMILIES = ("fixed-gaussian", "gaussian", "gmm", "discretized", "flow", "sged-mixture")
CAPS = (1, 2, 4, 8, 16)
TARGETS = {
    "fix_cep50_reduction": 0.50,
    "filter_cep50_reduction": 0.30,
    "coverage_95": (0.85, 0.99),
    "frame_ms": 20.0,
    "flow_frame_ms": 100.0,
    "simulator_frames_per_cpu_s": 20.0,
    "other_fix_cep50_within": 0.10,
    "other_fix_ms": 10.0,
    "gsf_cep50_within": 0.10,
    "gsf_update_ms": 3.0,
    "sharp_line_within": 1.05,
}


def pooled(per_seed: list[dict], name: str, best_fix: float, best_filter: float) -> dict:
    """One model's statistics over the frames of every seed."""
    models = [seed["models"][name] for seed in per_seed]
    fix = np.concatenate([m["series"]["fix_error"] for m in models])
    filtered = np.concatenate([m["series"]["filter_error"] for m in models])
    frames = [m["filter"]["frames"] for m in models]

    def frame_weighted(key):
        return float(np.average([m["filter"][key] for m in models], weights=frames))

    times = {
        part: {
            "median": float(np.median([m["time_ms"][part]["median"] for m in models])),
            "p90": float(np.max([m["time_ms"][part]["p90"] for m in models])),
        }
        for part in ("likelihood", "update", "fix", "frame")
    }
    return {
        "fix": error_summary(fix, best_fix),
        "filter": {
            **error_summary(filtered, best_filter),
            "lost_frames": sum(m["filter"]["lost_frames"] for m in models),
            "lost_episodes": sum(m["filter"]["lost_episodes"] for m in models),
            "coverage_95": frame_weighted("coverage_95"),
            "nees_mean": frame_weighted("nees_mean"),
        },
        "time_ms": times,
        "non_inlier_fraction": float(np.mean([m["non_inlier_fraction"] for m in models])),
        "unfamiliar_fraction": (
            None
            if any(m.get("unfamiliar_fraction") is None for m in models)
            else float(np.mean([m["unfamiliar_fraction"]["mean"] for m in models]))
        ),
        "other_fixes": {
            other: {
                **error_summary(
                    np.concatenate([m["other_fixes"][other]["series"] for m in models]), best_fix
                ),
                "time_ms": {
                    "median": float(
                        np.median([m["other_fixes"][other]["time_ms"]["median"] for m in models])
                    ),  # fmt: skip
                    "p90": float(
                        np.max([m["other_fixes"][other]["time_ms"]["p90"] for m in models])
                    ),  # fmt: skip
                },
                "from_grid_fix_median": float(
                    np.median([m["other_fixes"][other]["from_grid_fix"]["median"] for m in models])
                ),  # fmt: skip
            }
            for other in models[0]["other_fixes"]
        },
    }


def pooled_rows(per_seed: list[dict], names) -> tuple[dict, float]:
    """Every model's statistics over the frames of every seed (`pooled`), each measured
    against the best fix and filter medians among them; and that best fix median."""

    def medians(series: str) -> list[float]:
        return [
            float(np.median(np.concatenate([s["models"][n]["series"][series] for s in per_seed])))
            for n in names
        ]

    best_fix, best_filter = min(medians("fix_error")), min(medians("filter_error"))
    return {name: pooled(per_seed, name, best_fix, best_filter) for name in names}, best_fix


def load_models(folders) -> dict:
    """The exported models by model id; a second model of the same id (another version of its
    dataset) by its id and dataset."""
    models = {}
    for folder in folders:
        model = DensityModel.load(folder)
        name = model.model_id
        if name in models:
            name = f"{name} ({model.manifest['dataset']['identifier']})"
        models[name] = model
    return models


def fly_seeds(recipe, seeds, models, settings, console, figures=None, estimators=()) -> list:
    """Every model over the flight of each seed, with the other per-frame fixes of
    `estimators` for the models that suit them, and each filter of `estimators` (gsf, ekf)
    flown in a loop of its own, as `<model> · <filter>`, for the models with params; the
    per-seed results of `summarise`, and the first seed's figures in `figures` if given."""
    fixes, filters = split_estimators(estimators)
    results = []
    for seed in seeds:
        flight = Flight.from_recipe(dataclasses.replace(recipe, seed=seed))
        search = FixSearch.for_matcher(flight.config)
        runs = {}
        for name, model in models.items():
            kinds = ["particle", *(kind for kind in filters if has_params(model))]
            for kind in kinds:
                key = name if kind == "particle" else f"{name} · {kind}"
                started = time.perf_counter()
                others = [e for e in fixes if suits(model, e)] if kind == "particle" else []
                runs[key] = fly_model(flight, model, settings, search, estimators=others,
                                      filter=kind)  # fmt: skip
                console.print(f"seed {seed}: {key} in {time.perf_counter() - started:.1f} s")
        results.append(summarise(flight, runs, settings, search))
        if figures is not None and seed == seeds[0]:
            figures.mkdir(parents=True, exist_ok=True)
            plot_flight(flight, results[-1], figures)
    return results


def has_params(model) -> bool:
    """Whether `model` can drive the Gaussian-sum filter and the EKF."""
    try:
        check_params(model)
    except InputError:
        return False
    return True


def filter_rows(rows: dict) -> dict:
    """Each filter row (`<model> · <filter>`) beside its model's particle filter (the CEP50
    ratio, the lost-track episodes of both, the update's time of both) and against the EKF
    with the fixed Gaussian + background of its dataset, today's practice."""
    compared = {}
    for key, row in rows.items():
        if " · " not in key:
            continue
        name, kind = key.split(" · ")
        particle = rows[name]
        practice = rows.get(f"fixed-gaussian.{name.split('.', 1)[1]} · ekf")
        compared[key] = {
            "model": name,
            "filter": kind,
            "cep50": row["filter"]["cep50"],
            "particle_cep50": particle["filter"]["cep50"],
            "cep50_ratio": row["filter"]["cep50"] / particle["filter"]["cep50"],
            "p90": row["filter"]["p90"],
            "particle_p90": particle["filter"]["p90"],
            "lost_episodes": row["filter"]["lost_episodes"],
            "particle_lost_episodes": particle["filter"]["lost_episodes"],
            "coverage_95": row["filter"]["coverage_95"],
            "nees_mean": row["filter"]["nees_mean"],
            "update_ms": row["time_ms"]["update"]["median"],
            "particle_update_ms": particle["time_ms"]["update"]["median"],
            "below_ekf_practice": None
            if practice is None
            else 1 - row["filter"]["cep50"] / practice["filter"]["cep50"],
        }
    return compared


def filter_table(title: str, compared: dict) -> Table:
    out = Table(title=title)
    columns = ("filter", "CEP50", "PF CEP50", "ratio", "p90", "PF p90", "lost", "PF lost",
               "95% cover", "NEES", "update ms", "PF update ms", "below EKF practice")  # fmt: skip
    for column in columns:
        out.add_column(column, justify="left" if column == "filter" else "right")
    for key, c in compared.items():
        out.add_row(
            key, f"{c['cep50']:.4f}", f"{c['particle_cep50']:.4f}", f"{c['cep50_ratio']:.2f}",
            f"{c['p90']:.4f}", f"{c['particle_p90']:.4f}", str(c["lost_episodes"]),
            str(c["particle_lost_episodes"]), f"{c['coverage_95']:.1%}",
            f"{c['nees_mean']:.2f}", f"{c['update_ms']:.1f}", f"{c['particle_update_ms']:.1f}",
            "—" if c["below_ekf_practice"] is None else f"{c['below_ekf_practice']:.1%}",
        )  # fmt: skip
    return out


def suits(model, estimator) -> bool:
    """Whether the other per-frame fix `estimator` can be made for `model`."""
    try:
        frame_fixers(model, [estimator])
    except MissingExtra:
        raise
    except InputError:
        return False
    return True


def inlier_mean_floor(recipe, seeds) -> dict:
    """The fix error of an oracle that knows which matches are inliers and averages their
    positions: |mean of the inliers' true residuals| per frame, with windows 0.03 px from the
    truth (about where the filters place them). No density that weighs inliers alike can beat
    it; what a learned density gains beyond it comes from weighing each inlier by its own
    precision."""
    errors, inliers = [], []
    for seed in seeds:
        flight = Flight.from_recipe(dataclasses.replace(recipe, seed=seed))
        rng = np.random.default_rng(0)
        for frame in range(len(flight.truth)):
            predicted = flight.truth[frame] + rng.normal(0, 0.03, 2)
            observation = flight.observe(frame, predicted)
            inlier = observation.match_class == 0
            inliers.append(int(inlier.sum()))
            if inlier.any():
                mean = observation.truth_residual[inlier].astype(np.float64).mean(axis=0)
                errors.append(float(np.hypot(*mean)))
    return {**error_summary(np.array(errors)), "inliers_per_frame": float(np.mean(inliers))}


def simulator_speed(recipe, frames: int) -> dict:
    """Frames per CPU second of `Flight.observe` at the recipe's landmarks per frame."""
    flight = Flight.from_recipe(recipe)
    rng = np.random.default_rng(0)
    frames = min(frames, len(flight.truth))
    landmarks = 0
    started = time.process_time()
    for frame in range(frames):
        predicted = flight.truth[frame] + rng.normal(0, 0.5, 2)
        landmarks += len(flight.observe(frame, predicted).landmarks)
    seconds = time.process_time() - started
    return {
        "frames": frames,
        "landmarks_per_frame": landmarks / frames,
        "cpu_seconds": seconds,
        "frames_per_cpu_s": frames / seconds,
    }


def table(title: str, rows: dict) -> Table:
    out = Table(title=title)
    columns = (
        "model", "fix CEP50", "fix p90", "filter CEP50", "filter p90", "RMSE", ">3x best",
        "lost", "95% cover", "NEES", "lik. ms", "update ms", "frame ms",
    )  # fmt: skip
    for column in columns:
        out.add_column(column, justify="left" if column == "model" else "right")
    for name, row in rows.items():
        fix, filtered, times = row["fix"], row["filter"], row["time_ms"]
        out.add_row(
            name,
            f"{fix['cep50']:.4f}",
            f"{fix['p90']:.4f}",
            f"{filtered['cep50']:.4f}",
            f"{filtered['p90']:.4f}",
            f"{filtered['rmse']:.3f}",
            f"{filtered['beyond_3x_best']:.1%}",
            str(filtered["lost_episodes"]),
            f"{filtered['coverage_95']:.1%}",
            f"{filtered['nees_mean']:.2f}",
            f"{times['likelihood']['median']:.1f}",
            f"{times['update']['median']:.1f}",
            f"{times['frame']['median']:.1f}",
        )
        for other, fixed in row.get("other_fixes", {}).items():
            out.add_row(f"{name} · {other}", f"{fixed['cep50']:.4f}", f"{fixed['p90']:.4f}",
                        *[""] * 9, f"{fixed['time_ms']['median']:.1f}")  # fmt: skip
    return out


def moon_map(recipe_folder: Path) -> None:
    """Writes the moon flight's map, scikit-image's photograph of the Moon's surface, beside
    its recipe, once."""
    path = recipe_folder / "moon.npy"
    if path.exists():
        return
    try:
        import skimage.data
    except ImportError:
        raise SystemExit(
            "the moon flight's map is scikit-image's photograph: pip install scikit-image"
        ) from None
    np.save(path, skimage.data.moon())


def reacquisition_summary(per_seed: list[dict], name: str) -> dict:
    """A model's textureless stretches over every seed: how many, the frames each took to
    re-acquire, how many never did, and the re-acquisition events of its filter."""
    stretches = [s for seed in per_seed for s in seed["models"][name]["textureless"]]
    frames = [s["frames"] for s in stretches if s["frames"] is not None]
    events = [e for seed in per_seed for e in seed["models"][name]["reacquisitions"]]
    offsets = [seed["models"][name]["window_offset"] for seed in per_seed]
    return {
        "stretches": len(stretches),
        "never_reacquired": sum(s["frames"] is None for s in stretches),
        "frames_mean": float(np.mean(frames)) if frames else None,
        "frames_max": max(frames) if frames else None,
        "drift_max": max((s["drift"] for s in stretches), default=None),
        "events": len(events),
        "window_offset_max": max(o["max"] for o in offsets),
        "window_offset_p99": max(o["p99"] for o in offsets),
    }


STRESS_MODELS = tuple(
    Path("export") / f"{family}.{dataset}"
    for dataset in ("trn-loop", "trn-synthetic")
    for family in ("fixed-gaussian", "gmm", "sged-mixture")
)


def stress(args, console) -> None:
    """Flies every model over each flight of flights/stress/ with three seeds of its own and
    writes benchmarks/results/flight_stress.json; a learned model is judged against the fixed
    Gaussian + background of its own dataset."""
    recipes = sorted(Path("flights/stress").glob("*.toml"))
    moon_map(Path("flights/stress"))
    folders = args.models or [folder for folder in STRESS_MODELS if folder.is_dir()]
    models = load_models(folders)
    settings = FilterSettings(particles=args.particles, unfamiliar_power=args.unfamiliar_power)
    flights, targets = {}, []
    for path in recipes:
        recipe = load_flight_recipe(path)
        if args.frames is not None:
            recipe = dataclasses.replace(recipe, frames=args.frames)
        seeds = [recipe.seed + k for k in range(args.stress_seeds)]
        per_seed = fly_seeds(recipe, seeds, models, settings, console, estimators=args.estimator)
        rows, _ = pooled_rows(per_seed, list(per_seed[0]["models"]))
        for name, row in rows.items():
            row["reacquisition"] = reacquisition_summary(per_seed, name)
        filters = filter_rows(rows)
        flights[recipe.name] = {
            "recipe": str(path),
            "seeds": seeds,
            "models": rows,
            "filters_vs_particle": filters,
        }
        console.print(table(f"{recipe.name}: seeds {seeds}, {recipe.frames} frames", rows))
        console.print(reacquisition_table(recipe.name, rows))
        if filters:
            console.print(filter_table(f"{recipe.name}: beside the particle filter", filters))
        for key, compared in filters.items():
            # No lost track where the particle filter keeps it.
            targets.append(
                {
                    "flight": recipe.name,
                    "model": key,
                    "values": compared,
                    "met": {
                        "lost": compared["lost_episodes"] == 0
                        or compared["particle_lost_episodes"] > 0
                    },
                }
            )
        sharp = sharp_line(rows)
        for name, row in rows.items():
            if " · " in name:
                continue
            family, dataset = name.split(".", 1)
            baseline = rows.get(f"fixed-gaussian.{dataset}")
            if family == "fixed-gaussian" or baseline is None:
                continue
            versus = sharp if dataset == "trn-loop" else None
            targets.append(stress_targets(recipe.name, name, row, baseline, versus))
    for target in targets:
        verdict = "met " if all(target["met"].values()) else "MISS"
        missed = [key for key, met in target["met"].items() if not met]
        console.print(f"{verdict} {target['flight']}: {target['model']} {' '.join(missed)}")
    results = {
        "suite": "stress",
        "command": " ".join(["python", *sys.argv]),
        "filter": dataclasses.asdict(settings),
        "machine": {**describe_machine(), "load_average": list(os.getloadavg())},
        "flights": flights,
        "targets": targets,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


def sharp_line(rows: dict) -> tuple[str, dict] | None:
    """The learned trn-synthetic model (±4 px offsets) of the lowest filter CEP50 among those
    that held track on the flight, if any: what a loop model is to match where it holds."""
    held = {
        name: row
        for name, row in rows.items()
        if name.endswith(".trn-synthetic")
        and not name.startswith("fixed-gaussian.")
        and row["filter"]["lost_episodes"] == 0
    }
    if not held:
        return None
    best = min(held, key=lambda name: held[name]["filter"]["cep50"])
    return best, held[best]


def stress_targets(
    flight: str, name: str, row: dict, baseline: dict, sharp: tuple[str, dict] | None = None
) -> dict:
    """The stress flight's targets for a learned model against its baseline and, for a loop
    model, against the sharp line's best where it held track (`sharp`, CEP50 within 5%)."""
    ours, theirs = row["reacquisition"], baseline["reacquisition"]
    low, high = TARGETS["coverage_95"]
    # Re-acquiring no later: never more stretches left unrecovered, and no slower on average.
    later = ours["never_reacquired"] > theirs["never_reacquired"] or (
        ours["frames_mean"] is not None
        and theirs["frames_mean"] is not None
        and ours["frames_mean"] > theirs["frames_mean"]
    )
    target = {
        "flight": flight,
        "model": name,
        "values": {
            "filter_cep50": [row["filter"]["cep50"], baseline["filter"]["cep50"]],
            "filter_p90": [row["filter"]["p90"], baseline["filter"]["p90"]],
            "reacquisition_frames_mean": [ours["frames_mean"], theirs["frames_mean"]],
            "never_reacquired": [ours["never_reacquired"], theirs["never_reacquired"]],
            "lost_episodes": row["filter"]["lost_episodes"],
            "coverage_95": row["filter"]["coverage_95"],
        },
        "met": {
            "cep50": row["filter"]["cep50"] <= baseline["filter"]["cep50"],
            "p90": row["filter"]["p90"] <= baseline["filter"]["p90"],
            "reacquisition": not later,
            "lost": row["filter"]["lost_episodes"] == 0,
            "coverage": low <= row["filter"]["coverage_95"] <= high,
        },
    }
    if sharp is not None:
        other, theirs = sharp
        target["values"]["sharp_line"] = [other, theirs["filter"]["cep50"]]
        limit = TARGETS["sharp_line_within"] * theirs["filter"]["cep50"]
        target["met"]["cep50_vs_sharp_line"] = row["filter"]["cep50"] <= limit
    return target


def reacquisition_table(flight: str, rows: dict) -> Table:
    out = Table(title=f"{flight}: textureless stretches and re-acquisition")
    columns = ("model", "stretches", "frames to re-acquire (mean / max)", "never", "max drift",
               "events", "window offset p99 / max")  # fmt: skip
    for column in columns:
        out.add_column(column, justify="left" if column == "model" else "right")
    for name, row in rows.items():
        r = row["reacquisition"]

        def number(value, digits=1):
            return "—" if value is None else f"{value:.{digits}f}"

        out.add_row(
            name,
            str(r["stretches"]),
            f"{number(r['frames_mean'])} / {number(r['frames_max'], 0)}",
            str(r["never_reacquired"]),
            number(r["drift_max"], 2),
            str(r["events"]),
            f"{r['window_offset_p99']:.1f} / {r['window_offset_max']:.1f}",
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=("benchmark", "stress"), default="benchmark")
    parser.add_argument("--stress-seeds", type=int, default=3, help="seeds per stress flight")
    parser.add_argument("--dataset", default="trn-synthetic",
                        help="the dataset whose exported families fly the benchmark flight, "
                        "against its fixed Gaussian + background")  # fmt: skip
    parser.add_argument("--recipe", type=Path, default=Path("flights/benchmark.toml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[7374, 7375, 7376])
    parser.add_argument("--frames", type=int, default=None, help="override the recipe's")
    parser.add_argument(
        "--models",
        type=Path,
        nargs="+",
        default=None,
        help="export folders [every export/<family>.<dataset> there is]",
    )
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument(
        "--unfamiliar-power",
        type=float,
        default=UNFAMILIAR_POWER,
        help="the power of landmarks beyond a model's unfamiliarity threshold (1: none)",
    )
    parser.add_argument(
        "--estimator",
        action="append",
        default=[],
        help="also fix with gtsam, or fly each model with params in a loop of gsf (the "
        "Gaussian-sum filter) or ekf beside the particle filter",
    )
    parser.add_argument("--json", type=Path, default=None, help="[benchmarks/results/"
                        "flight.json, or flight_stress.json for the stress suite]")  # fmt: skip
    args = parser.parse_args()
    console = Console(width=180)
    if args.suite == "stress":
        args.json = args.json or Path("benchmarks/results/flight_stress.json")
        stress(args, console)
        return
    args.json = args.json or Path("benchmarks/results/flight.json")

    recipe = load_flight_recipe(args.recipe)
    if args.frames is not None:
        recipe = dataclasses.replace(recipe, frames=args.frames)
    folders = args.models or [
        folder
        for folder in (Path("export") / f"{family}.{args.dataset}" for family in FAMILIES)
        if folder.is_dir()
    ]
    models = load_models(folders)
    settings = FilterSettings(particles=args.particles, unfamiliar_power=args.unfamiliar_power)

    figures = args.json.with_suffix("")
    per_seed = fly_seeds(recipe, args.seeds, models, settings, console, figures, args.estimator)
    rows, best_fix = pooled_rows(per_seed, list(per_seed[0]["models"]))
    filters = filter_rows(rows)
    dead_reckoning = error_summary(
        np.concatenate([s["dead_reckoning"]["series"] for s in per_seed])
    )
    console.print(f"dead reckoning: CEP50 {dead_reckoning['cep50']:.2f} px")

    baseline_name = f"fixed-gaussian.{args.dataset}"
    learned = [name for name in rows if name != baseline_name and " · " not in name]
    best = min(learned, key=lambda name: rows[name]["fix"]["cep50"])
    baseline = rows[baseline_name]
    reductions = {
        name: {
            "fix_cep50": 1 - rows[name]["fix"]["cep50"] / baseline["fix"]["cep50"],
            "filter_cep50": 1 - rows[name]["filter"]["cep50"] / baseline["filter"]["cep50"],
        }
        for name in learned
    }

    # What the proposal about the fix buys: the best model with a plain bootstrap filter and
    # with progressive correction (tempering) in its place.
    variants = {
        "proposal about the fix (default)": settings,
        "plain bootstrap, roughening only": dataclasses.replace(settings, proposal_fraction=0.0),
        "progressive correction, 4 stages": dataclasses.replace(
            settings, proposal_fraction=0.0, stages=4
        ),
    }
    ablation = {}
    for label, variant in variants.items():
        if variant == settings:
            ablation[label] = {**rows[best], "other_fixes": {}}
            continue
        runs = fly_seeds(recipe, args.seeds, {best: models[best]}, variant, console)
        errors = np.concatenate([s["models"][best]["series"]["filter_error"] for s in runs])
        ablation[label] = pooled(runs, best, best_fix, float(np.median(errors)))

    # The Gaussian-sum filter's component cap M against its error and time, with the gmm.
    caps = {}
    gmm = f"gmm.{args.dataset}"
    if "gsf" in args.estimator and gmm in models:
        for cap in CAPS:
            variant = dataclasses.replace(settings, components=cap)
            runs = fly_seeds(recipe, args.seeds, {gmm: models[gmm]}, variant, console, None,
                             ["gsf"])  # fmt: skip
            errors = np.concatenate(
                [s["models"][f"{gmm} · gsf"]["series"]["filter_error"] for s in runs]
            )
            caps[cap] = pooled(runs, f"{gmm} · gsf", best_fix, float(np.median(errors)))

    simulator = simulator_speed(recipe, 100)
    floor = inlier_mean_floor(recipe, args.seeds)
    console.print(
        f"inlier-mean oracle fix: CEP50 {floor['cep50']:.4f}, p90 {floor['p90']:.4f} px over "
        f"{floor['inliers_per_frame']:.1f} inliers a frame"
    )
    flow = [name for name in learned if name.startswith("flow.")]
    fast = [name for name in learned if name.split(".")[0] in ("gaussian", "gmm", "discretized")]
    coverage = [rows[name]["filter"]["coverage_95"] for name in learned]
    low, high = TARGETS["coverage_95"]
    targets = [
        {
            "target": f"fix CEP50 reduction of the best learned model ({best}) vs {baseline_name}",
            "value": reductions[best]["fix_cep50"],
            "limit": TARGETS["fix_cep50_reduction"],
            "met": reductions[best]["fix_cep50"] >= TARGETS["fix_cep50_reduction"],
        },
        {
            "target": f"filter CEP50 reduction of {best} vs {baseline_name}",
            "value": reductions[best]["filter_cep50"],
            "limit": TARGETS["filter_cep50_reduction"],
            "met": reductions[best]["filter_cep50"] >= TARGETS["filter_cep50_reduction"],
        },
        {
            "target": "lost-track episodes with the learned densities, all flights",
            "value": sum(rows[name]["filter"]["lost_episodes"] for name in learned),
            "limit": 0,
            "met": all(rows[name]["filter"]["lost_episodes"] == 0 for name in learned),
        },
        {
            "target": "95% ellipse coverage of the learned densities' filters",
            "value": [min(coverage), max(coverage)],
            "limit": list(TARGETS["coverage_95"]),
            "met": all(
                TARGETS["coverage_95"][0] <= c <= TARGETS["coverage_95"][1] for c in coverage
            ),
        },
        {
            "target": "frame time (filter update + fix), gaussian / gmm / discretized, ms",
            "value": {name: rows[name]["time_ms"]["frame"]["median"] for name in fast},
            "limit": TARGETS["frame_ms"],
            "met": all(rows[n]["time_ms"]["frame"]["median"] <= TARGETS["frame_ms"] for n in fast),
        },
        {
            "target": "flight simulator frames per CPU second at 30 landmarks",
            "value": simulator["frames_per_cpu_s"],
            "limit": TARGETS["simulator_frames_per_cpu_s"],
            "met": simulator["frames_per_cpu_s"] >= TARGETS["simulator_frames_per_cpu_s"],
        },
    ]

    if flow:  # A target for the flow only where one flew.
        targets.append(
            {
                "target": "frame time (filter update + fix), flow, ms",
                "value": {name: rows[name]["time_ms"]["frame"]["median"] for name in flow},
                "limit": TARGETS["flow_frame_ms"],
                "met": all(
                    rows[n]["time_ms"]["frame"]["median"] <= TARGETS["flow_frame_ms"] for n in flow
                ),
            }
        )
    gsf = filters.get(f"gmm.{args.dataset} · gsf")
    if gsf is not None:  # Targets for the Gaussian-sum filter only where it flew the gmm.
        targets += [
            {
                "target": f"gsf filter CEP50 of gmm.{args.dataset} above its particle filter's",
                "value": gsf["cep50_ratio"] - 1,
                "limit": TARGETS["gsf_cep50_within"],
                "met": gsf["cep50_ratio"] - 1 <= TARGETS["gsf_cep50_within"],
            },
            {
                "target": f"gsf update of gmm.{args.dataset}, ms per frame",
                "value": gsf["update_ms"],
                "limit": TARGETS["gsf_update_ms"],
                "met": gsf["update_ms"] <= TARGETS["gsf_update_ms"],
            },
            {
                "target": f"95% ellipse coverage of gmm.{args.dataset}'s gsf",
                "value": gsf["coverage_95"],
                "limit": list(TARGETS["coverage_95"]),
                "met": low <= gsf["coverage_95"] <= high,
            },
        ]
    for name, row in rows.items():
        for other, fixed in row["other_fixes"].items():
            excess = fixed["cep50"] / row["fix"]["cep50"] - 1
            targets += [
                {
                    "target": f"{other} fix CEP50 of {name} above its grid fix's",
                    "value": excess,
                    "limit": TARGETS["other_fix_cep50_within"],
                    "met": excess <= TARGETS["other_fix_cep50_within"],
                },
                {
                    "target": f"{other} fix of {name}, ms per frame",
                    "value": fixed["time_ms"]["median"],
                    "limit": TARGETS["other_fix_ms"],
                    "met": fixed["time_ms"]["median"] <= TARGETS["other_fix_ms"],
                },
            ]

    console.print(table(f"{recipe.name}: seeds {args.seeds}, {recipe.frames} frames each", rows))
    console.print(table(f"{best}: the filter's variants", ablation))
    if filters:
        console.print(filter_table("the Gaussian filters beside the particle filter", filters))
    if caps:
        console.print(
            table(f"{gmm} · gsf: the component cap M", {f"M = {m}": r for m, r in caps.items()})
        )
    for target in targets:
        console.print(
            f"{'met ' if target['met'] else 'MISS'} {target['target']}: {target['value']}"
        )
    results = {
        "recipe": str(args.recipe),
        "seeds": args.seeds,
        "frames_per_seed": recipe.frames,
        "landmarks_per_frame": recipe.landmarks.per_frame,
        "filter": dataclasses.asdict(settings),
        "machine": {
            **describe_machine(),
            "numpy": np.__version__,
            "onnxruntime": version("onnxruntime"),
            "load_average": list(os.getloadavg()),
        },
        "models": rows,
        "dead_reckoning": dead_reckoning,
        "reductions_vs_baseline": reductions,
        "filters_vs_particle": filters,
        "gsf_component_caps": caps,
        "best_learned": best,
        "filter_variants": ablation,
        "simulator": simulator,
        "inlier_mean_oracle_fix": floor,
        "targets": targets,
        "per_seed": [
            {
                name: {k: v for k, v in m.items() if k != "series"}
                for name, m in s["models"].items()
            }
            for s in per_seed
        ],
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
