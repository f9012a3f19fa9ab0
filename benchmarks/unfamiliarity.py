"""Whether the unfamiliarity score knows what a model has not seen: AUROC and histograms.

Three tests, each an AUROC of `DensityModel.unfamiliarity` (higher on the unfamiliar rows):

- held-out terrain: a twin of a shipped model (its family and settings) trained on its
  dataset's recipe without water (`trn-loop-no-water`, `trn-no-water`) scores the shipped
  model's dataset's test surfaces: water against the five terrains it saw. Beside the shipped
  score (COMPONENTS Gaussians), the same features under mixtures of 1 (Mahalanobis), 4, 8 and
  16 Gaussians, fitted by the library's own `fit_feature_densities`, and the out-of-range
  excess as a baseline; and why it misses (`why_water`: the class mix, supervised classifiers
  as an upper bound, a Gaussian of the surfaces' summary statistics);
- photographs: each shipped TRN model scores the matches of the Moon stress flight (a real
  photograph as the map) against those of the benchmark flight (procedural terrain), windows at
  the truth plus a filter's error as `flight_surfaces.py` places them;
- offsets: each shipped TRN model scores surfaces drawn at true offsets beyond 4 px against
  those within (`offset_sweep.py`'s surfaces): outside the ±4 px models' training regime.

And the score's cost at batch 1 beside a `params` call, and per frame of 30 landmarks. Writes
benchmarks/results/unfamiliarity.json and unfamiliarity_*.png.

    python benchmarks/unfamiliarity.py \
        --held-out export/gmm.trn-loop-no-water=trn-loop@3.0.0 \
        export/gmm.trn-no-water=trn-synthetic@1.0.0 --models pretrained/gmm.trn-loop/2.1.0 ...

With `--cards`, the AUROCs go into each model's card: its export's README.md and
cards/models/<model-id>.md.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from flight import moon_map  # noqa: E402
from flight_surfaces import flight_matches  # noqa: E402
from offset_sweep import crop, surfaces  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402
from sklearn.metrics import roc_auc_score  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data.dataset import Dataset  # noqa: E402
from zoo.export.unfamiliarity import (  # noqa: E402
    COMPONENTS,
    encoded,
    fit_feature_densities,
    score,
    strided_rows,
)
from zoo.registry.card import replace_unfamiliarity_section  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402
from zoo.runtime.condition_range import summary_features  # noqa: E402
from zoo.runtime.model import timings  # noqa: E402

SWEEP = (1, 4, 8, 16)
FRAME_LANDMARKS = 30
TARGETS = {
    "held_out_water": 0.95,
    "photographs": 0.90,
    "batch1_ratio_to_params": 1.5,
    "frame_added_ms": 2.0,
}
RESULTS = Path("benchmarks/results")


def scores(model: DensityModel, conditions: np.ndarray) -> np.ndarray:
    side = model.condition_shape[0]
    x = crop(conditions, side) if conditions.shape[-1] != side else conditions
    return np.concatenate(
        [model.unfamiliarity(x[i : i + 1024]) for i in range(0, len(x), 1024)]
    ).astype(np.float64)


def auroc(familiar: np.ndarray, unfamiliar: np.ndarray) -> float:
    labels = np.r_[np.zeros(len(familiar)), np.ones(len(unfamiliar))]
    return float(roc_auc_score(labels, np.r_[familiar, unfamiliar]))


def histogram(path: Path, title: str, groups: dict, threshold: float | None) -> None:
    figure, axes = plt.subplots(figsize=(6.4, 3.6))
    values = np.concatenate(list(groups.values()))
    bins = np.quantile(values, np.linspace(0, 0.995, 61))
    for name, group in groups.items():
        axes.hist(np.clip(group, None, bins[-1]), bins=bins, density=True, alpha=0.55, label=name)
    if threshold is not None:
        axes.axvline(threshold, color="k", linestyle="--", label="threshold (val q99)")
    axes.set_xlabel("unfamiliarity score (negative log feature density)")
    axes.set_ylabel("density")
    axes.set_title(title, fontsize=10)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


@dataclasses.dataclass
class TwinRows:
    """What the held-out tests read of a twin, once: the test split of the dataset it scores
    (with its labels), its own training conditions (strided as the export's fit strides them),
    and both encoded."""

    twin: DensityModel
    scored: str
    test: dict
    train: np.ndarray
    test_features: np.ndarray
    train_features: np.ndarray

    @classmethod
    def read(cls, twin: DensityModel, scored: str, data_root: Path) -> "TwinRows":
        name, version = scored.split("@")
        test = Dataset.open(data_root / name / version).split("test").load(labels=True)
        own_name, own_version = twin.manifest["dataset"]["identifier"].split("@")
        own = Dataset.open(data_root / own_name / own_version).split("train")
        try:
            rows = strided_rows((b["condition"] for b in own.batches()), len(own))
            train = np.concatenate(list(rows))
        finally:
            own.close()
        return cls(
            twin,
            scored,
            test,
            train,
            encoded(twin.encode, iter([test["condition"]])),
            encoded(twin.encode, iter([train])),
        )

    @property
    def water(self) -> np.ndarray:
        return self.test["terrain"] == 4


def held_out(rows: TwinRows, console: Console) -> dict:
    """Water against the seen terrains on the test split of the dataset the twin scores (a
    model trained on that dataset's recipe without water); and the mixture sweep."""
    twin, water = rows.twin, rows.water
    shipped = score_of(twin, rows.test_features)
    excess = twin.out_of_range(rows.test["condition"])
    sweep = {}
    for components in SWEEP:
        densities = fit_feature_densities(
            rows.train_features, [rows.train_features.shape[1]], components
        )
        values = score(densities, rows.test_features)
        sweep[str(components)] = auroc(values[~water], values[water])
        console.print(
            f"{twin.model_id} on {rows.scored}, water held out, {components} Gaussians: "
            f"AUROC {sweep[str(components)]:.3f}"
        )
    threshold = twin.unfamiliarity_threshold
    histogram(
        RESULTS / f"unfamiliarity_held_out_{rows.scored.split('@')[0]}.png",
        f"{twin.model_id}: {rows.scored} test surfaces, water never seen",
        {"seen terrains": shipped[~water], "water (held out)": shipped[water]},
        threshold,
    )
    return {
        "twin": str(twin.folder),
        "scored": rows.scored,
        "rows": {"seen": int((~water).sum()), "water": int(water.sum())},
        "auroc": auroc(shipped[~water], shipped[water]),
        "auroc_out_of_range_excess": auroc(excess[~water], excess[water]),
        "auroc_by_components": sweep,
        "flagged": {
            "seen": float((shipped[~water] > threshold).mean()),
            "water": float((shipped[water] > threshold).mean()),
        },
    }


def summary_statistics(conditions: np.ndarray) -> np.ndarray:
    """Each surface's mean, standard deviation and maximum (the range check's features but the
    padding's constant minimum)."""
    return summary_features(conditions.astype(np.float32), True)[:, [0, 1, 3]]


def gaussian_scores(train: np.ndarray, *tests: np.ndarray) -> list[np.ndarray]:
    """The negative log density of each test row under a Gaussian fitted to `train`."""
    densities = fit_feature_densities(train.astype(np.float64), [train.shape[1]], 1)
    return [score(densities, test.astype(np.float64)) for test in tests]


def why_water(rows: TwinRows, procedural: np.ndarray, photo: np.ndarray) -> dict:
    """Why a density of the twin's features misses held-out water: the surfaces' class mix, the
    score of water's outliers against the seen terrains' outliers, what a supervised classifier
    finds (three-fold cross-validated on the test split; an upper bound no unsupervised score
    has), and a Gaussian of the surfaces' summary statistics on water and on the photographs."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import cross_val_predict

    test, features, water = rows.test, rows.test_features, rows.water
    outlier = test["match_class"] == 1
    shipped = score_of(rows.twin, features)
    standard = (features - features.mean(0)) / (features.std(0) + 1e-6)
    pixels = test["condition"].reshape(len(water), -1)
    classifiers = {
        "features, logistic regression": (LogisticRegression(max_iter=2000), standard),
        "features, gradient boosting": (HistGradientBoostingClassifier(random_state=0), features),
        "pixels, gradient boosting": (HistGradientBoostingClassifier(random_state=0), pixels),
    }
    supervised = {
        label: float(
            roc_auc_score(
                water, cross_val_predict(c, x, water, cv=3, method="predict_proba")[:, 1]
            )
        )
        for label, (c, x) in classifiers.items()
    }
    side = rows.twin.condition_shape[0]
    statistics, familiar, unfamiliar = gaussian_scores(
        summary_statistics(rows.train),
        summary_statistics(test["condition"]),
        summary_statistics(crop(procedural, side)),
        summary_statistics(crop(photo, side)),
    )
    return {
        "outlier_share": {
            "water": float(outlier[water].mean()),
            "seen": float(outlier[~water].mean()),
        },
        "auroc_water_outliers_against_seen_outliers": auroc(
            shipped[outlier & ~water], shipped[outlier & water]
        ),
        "supervised_auroc": supervised,
        "summary_statistics_auroc": {
            "water": auroc(statistics[~water], statistics[water]),
            "photographs": auroc(familiar, unfamiliar),
        },
    }


def score_of(model: DensityModel, features: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [
            model.encoded_unfamiliarity(features[i : i + 1024])
            for i in range(0, len(features), 1024)
        ]
    ).astype(np.float64)


def flown_surfaces(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark flight's matches (a procedural map) and the Moon flight's (a photograph),
    windows at the truth plus a filter's error."""
    moon_map(Path("flights/stress"))
    procedural = flight_matches(Path("flights/benchmark.toml"), seed)["condition"]
    return procedural, flight_matches(Path("flights/stress/moon.toml"), seed)["condition"]


def photographs(models: list[DensityModel], procedural: np.ndarray, photo: np.ndarray) -> dict:
    """The Moon flight's matches against the benchmark flight's, per model."""
    results = {}
    for model in models:
        familiar, unfamiliar = scores(model, procedural), scores(model, photo)
        threshold = model.unfamiliarity_threshold
        results[model.model_id] = {
            "rows": {"procedural": len(familiar), "photograph": len(unfamiliar)},
            "auroc": auroc(familiar, unfamiliar),
            "flagged": {
                "procedural": float((familiar > threshold).mean()),
                "photograph": float((unfamiliar > threshold).mean()),
            },
        }
        name = model.model_id.replace(".", "_")
        histogram(
            RESULTS / f"unfamiliarity_photographs_{name}.png",
            f"{model.model_id}: benchmark flight against the Moon photograph",
            {"procedural map": familiar, "photograph (Moon)": unfamiliar},
            threshold,
        )
    return results


def offsets(models: list[DensityModel], frames: int, seed: int) -> dict:
    """Surfaces at true offsets beyond 4 px against those within, per model."""
    drawn = surfaces(frames, seed)
    results = {}
    for model in models:
        by_radius = {r: scores(model, rows["condition"]) for r, rows in drawn.items()}
        within = np.concatenate([v for r, v in by_radius.items() if r <= 4.0])
        beyond = np.concatenate([v for r, v in by_radius.items() if r > 4.0])
        results[model.model_id] = {
            "auroc": auroc(within, beyond),
            "median_by_offset": {f"{r:g}": float(np.median(v)) for r, v in by_radius.items()},
            "threshold": model.unfamiliarity_threshold,
        }
    return results


def costs(models: list[DensityModel]) -> dict:
    """Median µs, one thread, of a batch-1 `unfamiliarity` beside a batch-1 `params` (`encode`
    for a family without params), and of what a frame adds: `encoded_unfamiliarity` of
    FRAME_LANDMARKS encoded surfaces."""
    results = {}
    for model in models:
        side = model.condition_shape[0]
        one = np.full((1, side, side), -0.5, np.float32)
        one[0, side // 2, side // 2] = 1.0
        frame = np.repeat(one, FRAME_LANDMARKS, axis=0)
        features = model.encode(frame)
        reference = "params" if "params" in model.graphs else "encode"
        calls = {
            reference: (getattr(model, reference), one),
            "unfamiliarity": (model.unfamiliarity, one),
            "frame_encoded_unfamiliarity": (model.encoded_unfamiliarity, features),
        }
        times = {
            name: float(np.median(timings(functools.partial(call, argument), seconds=1.0))) * 1e6
            for name, (call, argument) in calls.items()
        }
        results[model.model_id] = {
            "median_us": times,
            "reference": reference,
            "ratio_to_reference": times["unfamiliarity"] / times[reference],
            "frame_landmarks": FRAME_LANDMARKS,
        }
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--held-out",
        nargs="+",
        required=True,
        metavar="EXPORT=DATASET",
        help="a model trained without water, and the dataset (name@version) whose test "
        "surfaces it scores: the shipped model of its family on that dataset",
    )
    parser.add_argument("--models", type=Path, nargs="+", required=True, help="TRN exports")
    parser.add_argument("--data-root", type=Path, default=Path("datasets"))
    parser.add_argument("--frames", type=int, default=60, help="per offset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=RESULTS / "unfamiliarity.json")
    parser.add_argument(
        "--cards",
        action="store_true",
        help="write the AUROCs into each model's README.md and cards/models/<model-id>.md",
    )
    args = parser.parse_args()
    console = Console(width=140)
    procedural, photo_surfaces = flown_surfaces(args.seed)
    held = {}
    for pair in args.held_out:
        folder, scored = pair.split("=")
        twin = DensityModel.load(folder, out_of_range="ignore")
        rows = TwinRows.read(twin, scored, args.data_root)
        held[f"{twin.family}.{scored.split('@')[0]}"] = {
            **held_out(rows, console),
            "why": why_water(rows, procedural, photo_surfaces),
        }
    models = [DensityModel.load(path, out_of_range="ignore") for path in args.models]
    photo = photographs(models, procedural, photo_surfaces)
    offset = offsets(models, args.frames, args.seed)
    cost = costs(models)
    table = Table(title="unfamiliarity AUROC (higher on the unfamiliar rows)")
    for column in ("model", "test", "AUROC", "flagged familiar", "flagged unfamiliar"):
        table.add_column(column, justify="left" if column in ("model", "test") else "right")
    for rows, test, familiar, unfamiliar in (
        (held, "water held out (twin)", "seen", "water"),
        (photo, "photograph", "procedural", "photograph"),
    ):
        for name, row in rows.items():
            flags = row["flagged"]
            table.add_row(
                name,
                test,
                f"{row['auroc']:.3f}",
                f"{flags[familiar]:.1%}",
                f"{flags[unfamiliar]:.1%}",
            )
    for name, row in offset.items():
        table.add_row(name, "offset > 4 px", f"{row['auroc']:.3f}", "", "")
    console.print(table)
    timing = Table(title="cost, one thread, median µs")
    for column in ("model", "reference", "reference µs", "unfamiliarity µs", "ratio", "frame µs"):
        timing.add_column(column, justify="left" if column in ("model", "reference") else "right")
    for name, row in cost.items():
        times = row["median_us"]
        timing.add_row(
            name,
            row["reference"],
            f"{times[row['reference']]:.1f}",
            f"{times['unfamiliarity']:.1f}",
            f"{row['ratio_to_reference']:.2f}",
            f"{times['frame_encoded_unfamiliarity']:.1f}",
        )
    console.print(timing)
    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": describe_machine(),
        "components": COMPONENTS,
        "held_out_terrain": held,
        "photographs": photo,
        "offsets_beyond_4px": offset,
        "cost": cost,
        "targets": TARGETS,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"wrote {args.json}")
    if args.cards:
        for model in models:
            for path in write_cards(model, held, photo, offset):
                console.print(f"wrote {path}")


def write_cards(model: DensityModel, held: dict, photo: dict, offset: dict) -> list[Path]:
    """The model's AUROCs in its card's unfamiliarity section: its export's README.md and
    cards/models/<model-id>.md. The offsets test only for a model trained within 4 px."""
    name = model.model_id
    aurocs = {}
    if name in held:
        aurocs["held_out"] = held[name]["auroc"]
    aurocs["photographs"] = photo[name]["auroc"]
    geometry = model.manifest["dataset"].get("geometry") or {}
    if geometry.get("max_offset", 16.0) <= 4.0:
        aurocs["offsets"] = offset[name]["auroc"]
    written = []
    for path in (model.folder / "README.md", Path("cards/models") / f"{name}.md"):
        if path.is_file():
            path.write_text(
                replace_unfamiliarity_section(path.read_text(), model.manifest, aurocs)
            )
            written.append(path)
    return written


if __name__ == "__main__":
    main()
