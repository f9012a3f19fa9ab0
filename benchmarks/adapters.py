"""The Stone Soup and GTSAM adapters against zoo.estimators, on the benchmark flight's frames.

1. The cost of one particle update (1,000 particles, a frame's 30 landmarks): Stone Soup's
   `ParticleUpdater` through `LearnedMeasurementModel` against `ParticleFilter.update`, both
   resampling systematically below an effective sample size of N / 2, on the same frames and
   particles in one run; and the encoding of the frame's surfaces, which both do once.
2. A Stone Soup bootstrap particle filter (`ParticlePredictor` with the odometry as a control
   input, `ParticleUpdater`, `ESSResampler`) flown in the loop of the benchmark flight with
   the gmm, next to `zoo.estimators.fly_model` on the same flight.
3. The GTSAM per-frame fix (`zoo.estimators.gtsam.landmark_fix`: params graph, factors and
   Levenberg–Marquardt) against the grid fix on the same frames, for each Gaussian family:
   errors, time per frame, distance between the two fixes; and Levenberg–Marquardt started at
   the predicted position instead of the landmarks' median own fix, which measures what its
   local minima cost.

The frames are observed with windows placed 0.5 px (std) from the truth, about where a filter
one frame after a fix would place them. onnxruntime on one thread, numpy on one core.

    python benchmarks/adapters.py [--seed 7374] [--frames 100] [--models DIR ...]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from importlib.metadata import version  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402
from stonesoup.models.control.linear import LinearControlModel  # noqa: E402
from stonesoup.models.transition.linear import (  # noqa: E402
    CombinedLinearGaussianTransitionModel,
    RandomWalk,
)
from stonesoup.predictor.particle import ParticlePredictor  # noqa: E402
from stonesoup.resampler.particle import ESSResampler  # noqa: E402
from stonesoup.types.array import StateVectors  # noqa: E402
from stonesoup.types.detection import Detection  # noqa: E402
from stonesoup.types.hypothesis import SingleHypothesis  # noqa: E402
from stonesoup.types.prediction import ParticleStatePrediction  # noqa: E402
from stonesoup.types.state import ParticleState, State  # noqa: E402
from stonesoup.updater.particle import ParticleUpdater  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.estimators import (  # noqa: E402
    FilterSettings,
    Flight,
    LandmarkLikelihood,
    ParticleFilter,
    frame_fix,
    load_flight_recipe,
)
from zoo.estimators import gtsam as adapter  # noqa: E402
from zoo.estimators.fix import FixSearch  # noqa: E402
from zoo.estimators.fly import fly_model  # noqa: E402
from zoo.estimators.navigation import error_summary, radial_errors  # noqa: E402
from zoo.estimators.stonesoup import LearnedMeasurementModel  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402

FAMILIES = ("fixed-gaussian", "gaussian", "gmm")
TARGETS = {"update_cost_ratio": 2.0, "gtsam_cep50_within": 0.10, "gtsam_frame_ms": 10.0}
PREDICTION_STD = 0.5


def frames(flight: Flight, count: int) -> list:
    """(frame, predicted position, observation) of the first `count` frames with landmarks."""
    rng = np.random.default_rng(0)
    out = []
    for frame in range(min(count, len(flight.truth))):
        predicted = flight.truth[frame] + rng.normal(0, PREDICTION_STD, 2)
        observation = flight.observe(frame, predicted)
        if len(observation.landmarks):
            out.append((frame, predicted, observation))
    return out


def update_costs(flight: Flight, model: DensityModel, observed: list, particles: int) -> dict:
    """Milliseconds per update and per encoding, zoo against Stone Soup, alternating per frame
    so that both see the same machine load."""
    likelihood = LandmarkLikelihood(model)
    times = {"zoo_update": [], "stonesoup_update": [], "zoo_encode": [], "stonesoup_encode": []}
    largest = 0.0
    for frame, _, observation in observed:
        rng = np.random.default_rng(frame)
        cloud = flight.truth[frame] + rng.normal(0, PREDICTION_STD, (particles, 2))
        uniform = np.full(particles, -np.log(particles))

        started = time.perf_counter()
        frame_likelihood = likelihood.frame(
            observation.conditions, observation.landmarks, observation.matches
        )
        encoded = time.perf_counter()
        pf = ParticleFilter(cloud.copy(), uniform.copy(), np.random.default_rng(1))
        started_update = time.perf_counter()
        pf.update(frame_likelihood)
        finished = time.perf_counter()
        times["zoo_encode"].append(encoded - started)
        times["zoo_update"].append(finished - started_update)

        started = time.perf_counter()
        measurement_model = LearnedMeasurementModel.for_landmarks(
            model, observation.conditions, observation.landmarks
        )
        encoded = time.perf_counter()
        matches = observation.matches.reshape(-1, 1)
        detection = Detection(matches, measurement_model=measurement_model)
        prediction = ParticleStatePrediction(StateVectors(cloud.T), log_weight=uniform.copy())
        updater = ParticleUpdater(None, resampler=ESSResampler())
        started_update = time.perf_counter()
        posterior = updater.update(SingleHypothesis(prediction, detection))
        finished = time.perf_counter()
        times["stonesoup_encode"].append(encoded - started)
        times["stonesoup_update"].append(finished - started_update)

        # The same weights, before either resamples.
        want = frame_likelihood(cloud)
        got = measurement_model.logpdf(detection, prediction)
        largest = max(largest, float(np.abs(got - want).max()))
        del posterior
    medians = {name: 1e3 * float(np.median(values)) for name, values in times.items()}
    return {
        **{f"{name}_ms": value for name, value in medians.items()},
        "update_cost_ratio": medians["stonesoup_update"] / medians["zoo_update"],
        "largest_log_likelihood_difference": largest,
        "frames": len(observed),
        "particles": particles,
    }


def stonesoup_flight(flight: Flight, model: DensityModel, particles: int, seed: int) -> dict:
    """A Stone Soup bootstrap filter in the flight's loop: errors and milliseconds per frame."""
    np.random.seed(seed)  # Stone Soup's resamplers draw from numpy's global state.
    rng = np.random.default_rng(seed)
    odometry = flight.recipe.odometry
    variance = odometry.noise**2 + odometry.bias**2 + odometry.bias_walk**2
    rate = flight.recipe.camera.frame_rate
    walk = RandomWalk(variance * rate)  # variance per second, so per frame at 1 / rate s
    predictor = ParticlePredictor(
        CombinedLinearGaussianTransitionModel([walk, walk]),
        control_model=LinearControlModel(control_matrix=np.eye(2)),
    )
    updater = ParticleUpdater(None, resampler=ESSResampler())
    start = datetime.datetime(2026, 1, 1)
    cloud = flight.start + rng.normal(0, flight.start_std, (particles, 2))
    state = ParticleState(
        StateVectors(cloud.T), log_weight=np.full(particles, -np.log(particles)), timestamp=start
    )
    estimates, milliseconds = [], []
    for frame in range(len(flight.truth)):
        started = time.perf_counter()
        timestamp = start + datetime.timedelta(seconds=frame / rate)
        if frame > 0:
            control = State(flight.odometry[frame - 1].reshape(2, 1))
            state = predictor.predict(state, timestamp=timestamp, control_input=control)
        predicted = np.asarray(state.mean, dtype=np.float64).ravel()
        predicting = time.perf_counter() - started
        observation = flight.observe(frame, predicted)
        started = time.perf_counter()
        if len(observation.landmarks):
            measurement_model = LearnedMeasurementModel.for_landmarks(
                model, observation.conditions, observation.landmarks
            )
            detection = Detection(
                observation.matches.reshape(-1, 1),
                timestamp=timestamp,
                measurement_model=measurement_model,
            )
            prediction = ParticleStatePrediction(
                state.state_vector, log_weight=state.log_weight, timestamp=timestamp
            )
            state = updater.update(SingleHypothesis(prediction, detection))
        milliseconds.append(1e3 * (predicting + time.perf_counter() - started))
        estimates.append(np.asarray(state.mean, dtype=np.float64).ravel())
    errors = radial_errors(np.array(estimates), flight.truth)
    return {"filter": error_summary(errors), "frame_ms": float(np.median(milliseconds))}


def zoo_flight(flight: Flight, model: DensityModel, particles: int) -> dict:
    """`fly_model` on the same flight: the filter's errors and its milliseconds per frame."""
    search = FixSearch.for_matcher(flight.config)
    run = fly_model(flight, model, FilterSettings(particles=particles), search)
    errors = radial_errors(run.filter_estimate, flight.truth)
    frame_ms = run.encode_ms + run.fix_ms + run.update_ms
    return {"filter": error_summary(errors), "frame_ms": float(np.median(frame_ms))}


def fixes(flight: Flight, model: DensityModel, observed: list) -> dict:
    """The grid fix and the GTSAM fix on the same frames: errors, milliseconds, agreement."""
    likelihood = LandmarkLikelihood(model)
    search = FixSearch.for_matcher(flight.config)
    rows = {"grid": [], "gtsam": [], "gtsam_from_prediction": []}
    times = {name: [] for name in rows}
    iterations = []
    for _, predicted, observation in observed:
        arrays = (observation.conditions, observation.landmarks, observation.matches)
        started = time.perf_counter()
        grid = frame_fix(likelihood.frame(*arrays), predicted, search)
        times["grid"].append(time.perf_counter() - started)
        started = time.perf_counter()
        graph = adapter.landmark_fix(model, *arrays)
        times["gtsam"].append(time.perf_counter() - started)
        started = time.perf_counter()
        local = adapter.graph_fix(adapter.frame_factors(model, *arrays), predicted)
        times["gtsam_from_prediction"].append(time.perf_counter() - started)
        rows["grid"].append(grid.position)
        rows["gtsam"].append(graph.position)
        rows["gtsam_from_prediction"].append(local.position)
        iterations.append(graph.iterations)
    truth = flight.truth[[frame for frame, _, _ in observed]]
    grid = np.array(rows["grid"])
    out = {}
    for name, positions in rows.items():
        positions = np.array(positions)
        from_grid = radial_errors(positions, grid)
        out[name] = {
            **error_summary(radial_errors(positions, truth)),
            "frame_ms": 1e3 * float(np.median(times[name])),
            "from_grid_fix": {
                "median": float(np.median(from_grid)),
                "p90": float(np.percentile(from_grid, 90)),
                "beyond_0.1px": float((from_grid > 0.1).mean()),
            },
        }
    out["gtsam"]["iterations"] = {"median": float(np.median(iterations)), "max": max(iterations)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=Path("flights/benchmark.toml"))
    parser.add_argument("--seed", type=int, default=7374)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument(
        "--models",
        type=Path,
        nargs="+",
        default=[Path("export") / f"{family}.trn-synthetic" for family in FAMILIES],
    )
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/adapters.json"))
    args = parser.parse_args()
    console = Console(width=160)

    recipe = load_flight_recipe(args.recipe)
    recipe = dataclasses.replace(recipe, seed=args.seed, frames=args.frames)
    flight = Flight.from_recipe(recipe)
    models = {}
    for folder in args.models:
        model = DensityModel.load(folder)
        models[model.model_id] = model
    observed = frames(flight, args.frames)
    gmm = next(name for name in models if name.startswith("gmm."))

    costs = {name: update_costs(flight, model, observed, args.particles)
             for name, model in models.items()}  # fmt: skip
    flights = {
        "stonesoup bootstrap": stonesoup_flight(flight, models[gmm], args.particles, args.seed),
        "zoo.estimators": zoo_flight(flight, models[gmm], args.particles),
    }
    fixed = {name: fixes(flight, model, observed) for name, model in models.items()}

    update_table = Table(title=f"one particle update: {args.particles} particles, "
                               f"{recipe.landmarks.per_frame} landmarks, ms (median)")  # fmt: skip
    for column in ("model", "zoo update", "Stone Soup update", "ratio", "zoo encode",
                   "Stone Soup encode", "max |Δ log L|"):  # fmt: skip
        update_table.add_column(column, justify="left" if column == "model" else "right")
    for name, cost in costs.items():
        update_table.add_row(
            name,
            f"{cost['zoo_update_ms']:.2f}",
            f"{cost['stonesoup_update_ms']:.2f}",
            f"{cost['update_cost_ratio']:.2f}",
            f"{cost['zoo_encode_ms']:.2f}",
            f"{cost['stonesoup_encode_ms']:.2f}",
            f"{cost['largest_log_likelihood_difference']:.1e}",
        )
    flight_table = Table(title=f"{gmm} in the loop, seed {args.seed}, {recipe.frames} frames")
    for column in ("filter", "CEP50", "p90", "RMSE", "frame ms"):
        flight_table.add_column(column, justify="left" if column == "filter" else "right")
    for name, row in flights.items():
        summary = row["filter"]
        flight_table.add_row(name, f"{summary['cep50']:.4f}", f"{summary['p90']:.4f}",
                             f"{summary['rmse']:.4f}", f"{row['frame_ms']:.1f}")  # fmt: skip
    fix_table = Table(title="per-frame fixes on the same frames")
    for column in ("model", "fix", "CEP50", "p90", "ms", "from grid (median)", "> 0.1 px"):
        fix_table.add_column(column, justify="left" if column in ("model", "fix") else "right")
    for name, rows in fixed.items():
        for fix_name, row in rows.items():
            fix_table.add_row(
                name,
                fix_name,
                f"{row['cep50']:.4f}",
                f"{row['p90']:.4f}",
                f"{row['frame_ms']:.2f}",
                f"{row['from_grid_fix']['median']:.4f}",
                f"{row['from_grid_fix']['beyond_0.1px']:.1%}",
            )

    worst_ratio = max(cost["update_cost_ratio"] for cost in costs.values())
    gmm_fix = fixed[gmm]
    excess = gmm_fix["gtsam"]["cep50"] / gmm_fix["grid"]["cep50"] - 1
    targets = [
        {
            "target": "Stone Soup update cost / zoo.estimators update cost",
            "value": worst_ratio,
            "limit": TARGETS["update_cost_ratio"],
            "met": worst_ratio <= TARGETS["update_cost_ratio"],
        },
        {
            "target": f"GTSAM fix CEP50 of {gmm} above its grid fix's",
            "value": excess,
            "limit": TARGETS["gtsam_cep50_within"],
            "met": excess <= TARGETS["gtsam_cep50_within"],
        },
        {
            "target": f"GTSAM fix of {gmm}, ms per frame",
            "value": gmm_fix["gtsam"]["frame_ms"],
            "limit": TARGETS["gtsam_frame_ms"],
            "met": gmm_fix["gtsam"]["frame_ms"] <= TARGETS["gtsam_frame_ms"],
        },
    ]
    for table in (update_table, flight_table, fix_table):
        console.print(table)
    for target in targets:
        console.print(
            f"{'met ' if target['met'] else 'MISS'} {target['target']}: {target['value']:.3f}"
        )
    results = {
        "recipe": str(args.recipe),
        "seed": args.seed,
        "frames": recipe.frames,
        "frames_with_landmarks": len(observed),
        "landmarks_per_frame": recipe.landmarks.per_frame,
        "prediction_std_px": PREDICTION_STD,
        "machine": {
            **describe_machine(),
            "onnxruntime": version("onnxruntime"),
            "stonesoup": version("stonesoup"),
            "gtsam": version("gtsam"),
            "load_average": list(os.getloadavg()),
        },
        "update_costs": costs,
        "flights": flights,
        "fixes": fixed,
        "targets": targets,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
