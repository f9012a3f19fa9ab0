"""How much tempering unfamiliar landmarks buys: a sweep of the power and the threshold.

Flies one model's particle filter over the benchmark flight (seeds 7374-7376) and three stress
flights (the Moon photograph, the repetitive fields, the water crossing; three seeds each of
their own) with `FilterSettings.unfamiliar_power` β in POWERS, a landmark being unfamiliar
beyond the validation quantile QUANTILES of its export's score (q99 is the export's own
threshold). Per flight and setting: filter CEP50 (pooled over the seeds), mean 95% coverage,
and the mean fraction of a frame's landmarks flagged. Writes benchmarks/results/tempering.json.

    python benchmarks/tempering.py [--model pretrained/gmm.trn-loop/2.1.0]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from flight import moon_map  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.estimators import FilterSettings, Flight, load_flight_recipe  # noqa: E402
from zoo.estimators.fix import FixSearch  # noqa: E402
from zoo.estimators.fly import fly_model, summarise  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402

FLIGHTS = {
    "benchmark": (Path("flights/benchmark.toml"), [7374, 7375, 7376]),
    "moon": (Path("flights/stress/moon.toml"), None),
    "repetitive": (Path("flights/stress/repetitive.toml"), None),
    "water": (Path("flights/stress/water.toml"), None),
}
POWERS = (1.0, 0.5, 0.25, 0.1)
QUANTILES = ("q99", "q95")


def fly(model: DensityModel, path: Path, seeds: list[int] | None, power: float) -> dict:
    recipe = load_flight_recipe(path)
    seeds = seeds or [recipe.seed + k for k in range(3)]
    errors, coverage, flagged = [], [], []
    for seed in seeds:
        flight = Flight.from_recipe(dataclasses.replace(recipe, seed=seed))
        search = FixSearch.for_matcher(flight.config)
        settings = FilterSettings(unfamiliar_power=power)
        result = summarise(
            flight, {"m": fly_model(flight, model, settings, search)}, settings, search
        )
        row = result["models"]["m"]
        errors.append(np.asarray(row["series"]["filter_error"]))
        coverage.append(row["filter"]["coverage_95"])
        flagged.append(row["unfamiliar_fraction"]["mean"])
    return {
        "seeds": seeds,
        "filter_cep50": float(np.median(np.concatenate(errors))),
        "coverage_95": float(np.mean(coverage)),
        "unfamiliar_fraction": float(np.mean(flagged)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="pretrained/gmm.trn-loop/2.1.0")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/tempering.json"))
    args = parser.parse_args()
    console = Console(width=140)
    moon_map(Path("flights/stress"))
    results = {}
    for quantile in QUANTILES:
        for power in POWERS:
            if power == 1.0 and quantile != QUANTILES[0]:
                continue  # nothing is tempered: the threshold does not matter
            model = DensityModel.load(args.model, out_of_range="ignore")
            entry = model.manifest["unfamiliarity"]
            entry["threshold"] = entry["quantiles"]["val"][quantile]
            for name, (path, seeds) in FLIGHTS.items():
                row = fly(model, path, seeds, power)
                results[f"{name} {quantile} {power:g}"] = {
                    "flight": name,
                    "quantile": quantile,
                    "power": power,
                    **row,
                }
                console.print(f"{name}, beyond val {quantile}, β = {power:g}: {row}")
    table = Table(title=f"{args.model}: tempering unfamiliar landmarks, particle filter")
    for column in ("flight", "beyond", "β", "CEP50 px", "95% cover", "flagged"):
        table.add_column(column, justify="left" if column in ("flight", "beyond") else "right")
    for row in sorted(results.values(), key=lambda r: (r["flight"], r["quantile"], -r["power"])):
        table.add_row(
            row["flight"],
            f"val {row['quantile']}",
            f"{row['power']:g}",
            f"{row['filter_cep50']:.4f}",
            f"{row['coverage_95']:.1%}",
            f"{row['unfamiliar_fraction']:.1%}",
        )
    console.print(table)
    args.json.write_text(
        json.dumps(
            {
                "command": " ".join([Path(sys.executable).name, *sys.argv]),
                "machine": describe_machine(),
                "model": args.model,
                "results": results,
            },
            indent=2,
        )
        + "\n"
    )
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
