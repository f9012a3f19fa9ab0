"""Deep ensembles on TRN surfaces: what five seeds buy in NLL, and whether their disagreement
finds a terrain the members never saw.

1. Accuracy: five gmm seeds on trn-synthetic@1.0.0 (8 components and a background, 40 epochs,
   the Table II row's settings: `zoo train trn-synthetic@1.0.0 --family gmm --components 8
   --background --max-epochs 40 --seed S`), seed 0 in runs/gmm.trn-synthetic and seeds 1-4 in
   benchmarks/runs/gmm.trn-synthetic.seed{1..4}. The equal-weight ensemble's test NLL against
   the best member's, paired row by row, and `zoo eval`'s epistemic score per match class and
   terrain.
2. Held-out terrain: five gmm seeds with the same settings on trn-no-water@1.0.0 (the same
   simulator without its water terrain, 30,000 training surfaces), in
   benchmarks/runs/gmm.trn-no-water.seed{0..4}. Their ensemble's epistemic score (the mutual
   information between member and residual) of every trn-synthetic@1.0.0 test surface: the
   AUROC of water against the five terrains it saw. Beside it, the same for the ensemble of
   part 1, which saw water (how much of the score is the terrain's own ambiguity), and the
   runtime's out-of-range score of the training conditions' range (`zoo.runtime.condition_range`),
   and a distance in the members' feature space that no export holds: each member's
   Mahalanobis distance of a surface's encoder features to the Gaussian of its first 15,000
   training surfaces' features, averaged over the members (Lee et al., 2018).

Prints the tables and writes benchmarks/results/ensembles_trn.json.

    python benchmarks/ensembles_trn.py
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data import Dataset  # noqa: E402
from zoo.metrics import auroc  # noqa: E402
from zoo.runtime.condition_range import ConditionRange  # noqa: E402
from zoo.training.checkpoint import load_model  # noqa: E402
from zoo.training.ensemble import make_ensemble  # noqa: E402
from zoo.training.evaluate import epistemic_scores, evaluate_run, numpy_log_prob  # noqa: E402

TARGETS = {"nll_standard_errors": 3.0, "held_out_auroc": 0.85}
HELD_OUT = "water"


def paired(model: np.ndarray, reference: np.ndarray) -> dict:
    """The reference's NLL minus the model's, row by row from their log densities: its mean,
    standard error, and the mean in standard errors."""
    difference = model - reference
    se = difference.std(ddof=1) / math.sqrt(len(difference))
    return {"difference": float(difference.mean()), "se": float(se),
            "standard_errors": float(difference.mean() / se)}  # fmt: skip


def ensemble(members: list[Path], folder: Path) -> Path:
    """The equal-weight ensemble of the members, remade in `folder`."""
    shutil.rmtree(folder, ignore_errors=True)
    return make_ensemble(members, folder).folder


def accuracy(members: list[Path], folder: Path, test: dict) -> dict:
    """Each member's and the ensemble's test NLL, the ensemble paired with the best member,
    and `zoo eval` of the ensemble (its epistemic score by class and terrain)."""
    log_prob = {
        f"seed {i}": numpy_log_prob(load_model(run))(test["condition"], test["residual"])
        for i, run in enumerate(members)
    }
    run = ensemble(members, folder)
    log_prob["ensemble"] = numpy_log_prob(load_model(run))(test["condition"], test["residual"])
    nll = {name: float(-lp.mean()) for name, lp in log_prob.items()}
    se = {name: float(lp.std(ddof=1) / math.sqrt(len(lp))) for name, lp in log_prob.items()}
    best = min((name for name in nll if name != "ensemble"), key=nll.get)
    metrics = evaluate_run(run, plots=False)
    return {
        "nll": nll,
        "nll_se": se,
        "best_member": best,
        "ensemble_below_best": paired(log_prob["ensemble"], log_prob[best]),
        "epistemic": metrics["epistemic"],
        "factors": metrics["factors"],
        "run": str(run),
    }


def held_out(run: Path, terrain: np.ndarray, water: int, scores: np.ndarray) -> dict:
    """The AUROC of a score, water surfaces against the others, and its mean per terrain."""
    return {
        "run": str(run),
        "auroc": auroc(scores[terrain != water], scores[terrain == water]),
        "mean_water": float(scores[terrain == water].mean()),
        "mean_seen": float(scores[terrain != water].mean()),
    }


@torch.no_grad()
def feature_distance(model, train: np.ndarray, test: np.ndarray, rows: int = 15000) -> np.ndarray:
    """Each member's Mahalanobis distance of a surface's encoder features to the Gaussian of
    its training surfaces' features, averaged over the members (Lee et al., 2018)."""

    def features(member, x: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(x)
        return (
            torch.cat([member.encode(x[i : i + 1000]) for i in range(0, len(x), 1000)])
            .double()
            .numpy()
        )

    distances = []
    for member in model.members:
        seen, ours = features(member, train[:rows]), features(member, test)
        mean = seen.mean(0)
        precision = np.linalg.inv(np.cov(seen, rowvar=False) + 1e-6 * np.eye(seen.shape[1]))
        distances.append(np.einsum("ni,ij,nj->n", ours - mean, precision, ours - mean))
    return np.mean(distances, 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    parser.add_argument("--seed0", type=Path, default=Path("runs/gmm.trn-synthetic"))
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/ensembles_trn.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    console = Console(width=150)

    seen = [args.seed0] + [args.runs / f"gmm.trn-synthetic.seed{s}" for s in range(1, 5)]
    unseen = [args.runs / f"gmm.trn-no-water.seed{s}" for s in range(5)]
    data = Dataset.open("trn-synthetic@1.0.0")
    test = data.split("test").load(labels=True)
    terrain, water = test["terrain"], data.label_names["terrain"].index(HELD_OUT)

    result = accuracy(seen, args.runs / "ensemble.trn-synthetic", test)
    table = Table(title="trn-synthetic@1.0.0 test NLL, gmm (8 components + background), nats")
    for column in ("model", "NLL", "± SE"):
        table.add_column(column, justify="left" if column == "model" else "right")
    for name, value in result["nll"].items():
        table.add_row(name, f"{value:.4f}", f"{result['nll_se'][name]:.4f}")
    console.print(table)
    below = result["ensemble_below_best"]
    console.print(
        f"ensemble below the best member ({result['best_member']}): {below['difference']:.4f} "
        f"± {below['se']:.4f} nats, {below['standard_errors']:.1f} SE"
    )

    no_water = ensemble(unseen, args.runs / "ensemble.trn-no-water")
    model = load_model(no_water)
    scores = {
        "epistemic, members without water": (
            no_water,
            epistemic_scores(model, test["condition"], args.samples),
        ),  # fmt: skip
        "epistemic, members with water": (
            Path(result["run"]),
            np.load(Path(result["run"]) / "epistemic.npy"),
        ),
    }
    split = Dataset.open("trn-no-water@1.0.0", verify=False).split("train")
    limits = ConditionRange.from_batches((b["condition"] for b in split.batches()), image=True)
    split.close()
    scores["out-of-range score, without water"] = (no_water, limits.excess(test["condition"]))
    train = Dataset.open("trn-no-water@1.0.0").split("train").load()["condition"]
    scores["feature distance, without water (not exported)"] = (
        no_water,
        feature_distance(model, train, test["condition"]),
    )
    detection = {name: held_out(run, terrain, water, s) for name, (run, s) in scores.items()}
    by_terrain = {
        name: {
            terrain_name: float(s[terrain == value].mean())
            for value, terrain_name in enumerate(data.label_names["terrain"])
        }
        for name, (_, s) in scores.items()
    }
    table = Table(
        title="held-out terrain: trn-synthetic@1.0.0 test surfaces, water against the rest"
    )
    for column in ("score", "AUROC", "mean, water", "mean, seen terrains"):
        table.add_column(column, justify="left" if column == "score" else "right")
    for name, row in detection.items():
        table.add_row(name, f"{row['auroc']:.3f}", f"{row['mean_water']:.4f}",
                      f"{row['mean_seen']:.4f}")  # fmt: skip
    console.print(table)
    table = Table(title="mean score per terrain")
    table.add_column("score")
    for terrain_name in data.label_names["terrain"]:
        table.add_column(terrain_name, justify="right")
    for name, row in by_terrain.items():
        table.add_row(name, *(f"{value:.4f}" for value in row.values()))
    console.print(table)

    detected = detection["epistemic, members without water"]["auroc"]
    targets = [
        {
            "target": "five-seed gmm ensemble on trn-synthetic: test NLL below the best member's",
            "value": below["standard_errors"],
            "unit": "standard errors",
            "limit": TARGETS["nll_standard_errors"],
            "met": below["standard_errors"] > TARGETS["nll_standard_errors"],
        },
        {
            "target": "epistemic score, members without water: AUROC of water surfaces",
            "value": detected,
            "limit": TARGETS["held_out_auroc"],
            "met": detected >= TARGETS["held_out_auroc"],
        },
    ]
    for target in targets:
        verdict = "met " if target["met"] else "MISS"
        console.print(f"{verdict} {target['target']}: {target['value']:.3f}")
    results = {
        "machine": describe_machine(),
        "members": {
            "trn-synthetic": [str(r) for r in seen],
            "trn-no-water": [str(r) for r in unseen],
        },
        "samples": args.samples,
        "accuracy": result,
        "held_out_terrain": {
            "terrain": HELD_OUT,
            "detection": detection,
            "by_terrain": by_terrain,
        },
        "targets": targets,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
