"""The runtime's out-of-range flag: held-out conditions against conditions beyond the training.

For each export, the held-out test conditions of its dataset (which should not be flagged)
against conditions moved out of the training data:

- vector conditions: each test row with one feature moved beyond its training range, by a
  uniform fraction of the range's width (up to one width), on either side;
- image conditions: the test images at 255 times their scale (pixels in bytes rather than
  NCC values), offset by 0.5, at twice their contrast, and flipped in sign.

Reports, per set, the fraction flagged (score > MARGIN) and the AUROC of the score
(`DensityModel.out_of_range`) between the held-out conditions and that set; and, with
`--flight`, the fraction of a flight's surfaces flagged (new maps of the training terrains).
Writes benchmarks/results/out_of_range.json.

    python benchmarks/out_of_range.py [--models DIR ...] [--flight flights/benchmark.toml]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data import Dataset  # noqa: E402
from zoo.estimators import Flight, load_flight_recipe  # noqa: E402
from zoo.metrics import auroc  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402
from zoo.runtime.condition_range import MARGIN  # noqa: E402

TARGETS = {"vector_auroc": 0.95}
FLIGHT_FRAMES = 40


def moved(model: DensityModel, x: np.ndarray, rng: np.random.Generator) -> dict:
    """The conditions moved out of the training data, by name."""
    if len(model.condition_shape) >= 2:
        return {
            "255 x scale": x * 255.0,
            "offset +0.5": x + 0.5,
            "2 x contrast": 2.0 * (x - x.mean(axis=(1, 2), keepdims=True)),
            "sign flipped": -x,
        }
    limits = model.condition_range
    lower, upper = np.asarray(limits.lower), np.asarray(limits.upper)
    flat = x.reshape(len(x), -1).copy()
    feature = rng.integers(0, flat.shape[1], len(flat))
    width = (upper - lower)[feature]
    beyond = rng.uniform(0, 1, len(flat)) * width
    side = rng.random(len(flat)) < 0.5
    flat[np.arange(len(flat)), feature] = np.where(
        side, lower[feature] - beyond, upper[feature] + beyond
    )
    return {"one feature beyond the range": flat.reshape(x.shape)}


def flight_surfaces(recipe: Path) -> np.ndarray:
    """The surfaces of the first frames of a flight, windows placed at the truth."""
    flight = Flight.from_recipe(load_flight_recipe(recipe))
    frames = min(FLIGHT_FRAMES, len(flight.truth))
    return np.concatenate([flight.observe(f, flight.truth[f]).conditions for f in range(frames)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models",
        type=Path,
        nargs="+",
        default=[Path("export/gmm.scalar-k2"), Path("export/gmm.trn-synthetic")],
    )
    parser.add_argument("--flight", type=Path, action="append", default=[])
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/out_of_range.json"))
    args = parser.parse_args()
    console = Console(width=150)
    rng = np.random.default_rng(0)

    results = {}
    for folder in args.models:
        model = DensityModel.load(folder, out_of_range="ignore")
        identifier = model.manifest["dataset"]["identifier"]
        test = Dataset.open(identifier).split("test").load()["condition"]
        inside = model.out_of_range(test)
        rows = {
            "held-out test conditions": {
                "conditions": len(test),
                "flagged": float((inside > MARGIN).mean()),
                "auroc": None,
            }
        }
        for name, x in moved(model, test, rng).items():
            outside = model.out_of_range(x)
            rows[name] = {
                "conditions": len(x),
                "flagged": float((outside > MARGIN).mean()),
                "auroc": auroc(inside, outside),
            }
        if len(model.condition_shape) >= 2:
            for recipe in args.flight:
                surfaces = flight_surfaces(recipe)
                score = model.out_of_range(surfaces)
                rows[f"flight {recipe.stem}, first {FLIGHT_FRAMES} frames"] = {
                    "conditions": len(surfaces),
                    "flagged": float((score > MARGIN).mean()),
                    "auroc": auroc(inside, score),
                }
        results[model.model_id] = {
            "dataset": identifier,
            "training_rows": model.condition_range.rows,
            "sets": rows,
        }

    table = Table(title=f"out-of-range flag (score > {MARGIN} range widths)")
    for column in ("model", "conditions", "n", "flagged", "AUROC vs held-out"):
        table.add_column(column, justify="left" if column in ("model", "conditions") else "right")
    for model_id, result in results.items():
        for name, row in result["sets"].items():
            value = "—" if row["auroc"] is None else f"{row['auroc']:.4f}"
            table.add_row(model_id, name, str(row["conditions"]), f"{row['flagged']:.2%}", value)
    console.print(table)
    vector = [
        row["auroc"]
        for result in results.values()
        for name, row in result["sets"].items()
        if name == "one feature beyond the range"
    ]
    targets = [
        {
            "target": "AUROC of vector conditions beyond the training range",
            "value": min(vector) if vector else None,
            "limit": TARGETS["vector_auroc"],
            "met": bool(vector) and min(vector) >= TARGETS["vector_auroc"],
        }
    ]
    for target in targets:
        console.print(
            f"{'met ' if target['met'] else 'MISS'} {target['target']}: {target['value']}"
        )
    out = {"margin": MARGIN, "machine": describe_machine(), "models": results, "targets": targets}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
