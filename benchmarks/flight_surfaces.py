"""Whether a flight's surfaces are a dataset's: each model's NLL on the matches a flight makes
against its NLL on its dataset's test rows.

A flight keeps the most textured templates of its map as landmarks (`[landmarks] keep`), where
a `trn-surface` dataset cuts random patches: the flight's surfaces may be sharper than the ones
a model was trained on. This benchmark matches every frame of a flight recipe's own seed (7373
for the benchmark flight, left out of `benchmarks/flight.py`'s seeds) with the windows placed at
the truth plus a filter's error (N(0, 0.05 px) per axis, the filters' CEP50 there), scores each
model on those matches cropped to its own condition side, and on its own dataset's test split,
and gives the class mix and the NLL per match class of both, each model beside the fixed
Gaussian + background of its dataset (the test split where that dataset is built under
`--data-root`). Writes benchmarks/results/flight_surfaces.json.

    python benchmarks/flight_surfaces.py --models DIR ... [--recipe flights/benchmark.toml]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from offset_sweep import crop  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data.dataset import Dataset  # noqa: E402
from zoo.estimators import Flight, load_flight_recipe  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402
from zoo.trn import CLASSES  # noqa: E402

FILTER_ERROR = 0.05
SIDE = 65


def flight_matches(recipe_path: Path, seed: int) -> dict:
    """Every frame's matches, windows at the truth plus a filter's error, cropped to SIDE."""
    recipe = load_flight_recipe(recipe_path)
    flight = Flight.from_recipe(recipe)
    rng = np.random.default_rng(seed)
    parts = {"condition": [], "residual": [], "match_class": []}
    for frame in range(len(flight.truth)):
        predicted = flight.truth[frame] + rng.normal(0.0, FILTER_ERROR, 2)
        observation = flight.observe(frame, predicted, SIDE)
        parts["condition"].append(observation.conditions)
        parts["residual"].append(observation.truth_residual)
        parts["match_class"].append(observation.match_class)
    return {key: np.concatenate(value) for key, value in parts.items()}


def test_rows(model: DensityModel, data_root: Path) -> dict | None:
    """The test split of the model's own dataset; None where it is not built."""
    identifier = model.manifest["dataset"]["identifier"]
    name, version = identifier.split("@")
    folder = data_root / name / version
    if not (folder / "manifest.json").is_file():
        return None
    rows = Dataset.open(folder).split("test").load(labels=True)
    return {key: rows[key] for key in ("condition", "residual", "match_class")}


def per_class(model: DensityModel, rows: dict) -> dict:
    """NLL ± SE and row count per match class, the conditions cropped to the model's side."""
    condition = crop(rows["condition"], model.condition_shape[0])
    log_prob = np.concatenate(
        [
            model.log_prob(condition[i : i + 1024], rows["residual"][i : i + 1024])
            for i in range(0, len(condition), 1024)
        ]
    ).astype(np.float64)
    result = {}
    for index, name in enumerate(CLASSES):
        values = -log_prob[(rows["match_class"] == index) & np.isfinite(log_prob)]
        result[name] = {
            "rows": int((rows["match_class"] == index).sum()),
            "nll": float(values.mean()) if values.size else None,
            "se": float(values.std(ddof=1) / np.sqrt(values.size)) if values.size > 1 else None,
        }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, nargs="+", required=True)
    parser.add_argument("--recipe", type=Path, default=Path("flights/benchmark.toml"))
    parser.add_argument("--seed", type=int, default=0, help="of the windows' filter error")
    parser.add_argument("--data-root", type=Path, default=Path("datasets"))
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/flight_surfaces.json")
    )
    args = parser.parse_args()
    console = Console(width=160)
    flown = flight_matches(args.recipe, args.seed)
    mix = {name: float(np.mean(flown["match_class"] == i)) for i, name in enumerate(CLASSES)}
    results = {}
    for folder in args.models:
        model = DensityModel.load(folder, out_of_range="ignore")
        name = f"{model.model_id} ({model.manifest['dataset']['identifier']})"
        test = test_rows(model, args.data_root)
        results[name] = {"flight": per_class(model, flown), "test": None, "test_mix": None}
        if test is not None:
            results[name]["test"] = per_class(model, test)
            results[name]["test_mix"] = {
                c: float(np.mean(test["match_class"] == i)) for i, c in enumerate(CLASSES)
            }
    out = Table(title=f"NLL per match class: {args.recipe} frames against the test split")
    for column in ("model", "inlier: flight", "inlier: test", "outlier: flight",
                   "outlier: test", "multi-peak: flight", "multi-peak: test"):  # fmt: skip
        out.add_column(column, justify="left" if column == "model" else "right")
    for name, row in results.items():
        cells = []
        for match_class in CLASSES:
            for where in ("flight", "test"):
                cell = (row[where] or {}).get(match_class, {})
                if cell.get("nll") is None:
                    cells.append("—")
                else:
                    cells.append(f"{cell['nll']:.3f} ± {cell['se']:.3f}")
        out.add_row(name, *cells)
    console.print(out)
    console.print(f"flight class mix: {mix} over {len(flown['residual'])} matches")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "command": " ".join(["python", *sys.argv]),
        "machine": describe_machine(),
        "recipe": str(args.recipe),
        "filter_error_px": FILTER_ERROR,
        "flight_matches": len(flown["residual"]),
        "flight_mix": mix,
        "models": results,
    }
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
