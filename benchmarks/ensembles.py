"""Deep ensembles: what five seeds buy on scalar-k2, equal against fitted weights, and latency.

1. Accuracy: the seeds' gmm runs (benchmarks/runs/gmm.scalar-k2.seed{0..4}, trained with the
   Table I cell's settings, `--components 16 --max-epochs 300 --patience 300
   --learning-rate 3e-3`) combined by `zoo.training.ensemble.make_ensemble` with equal weights and
   with weights fitted by EM on the validation split, scored by `zoo eval` on the test split:
   the gap to the true density, against each member's.
2. Latency: an exported ensemble of five members against one member, with `zoo.export.bench.bench`
   (batch-1 log_prob and the TRN frame of 50 surfaces). For a TRN model the members are five
   copies of one run (`--trn-run`): the cost of five members does not depend on their weights,
   and five more TRN trainings are not needed to time them.

Prints the tables and writes benchmarks/results/ensembles.json.

    python benchmarks/ensembles.py [--seeds 0 1 2 3 4] [--trn-run runs/gmm.trn-synthetic]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.export import export_run  # noqa: E402
from zoo.export.bench import bench  # noqa: E402
from zoo.training.ensemble import make_ensemble  # noqa: E402
from zoo.training.evaluate import evaluate_run  # noqa: E402

TARGETS = {"scalar_k2_gap": 0.029, "latency_ratio": 3.0}


def gap(run: Path) -> dict:
    """The test gap to the truth of a run, by `zoo eval`."""
    nll = evaluate_run(run, plots=False)["nll"]
    return {"gap": nll["gap"], "gap_se": nll["gap_se"], "nll": nll["nll"]}


def fresh(folder: Path) -> Path:
    """`folder`, emptied: an ensemble is remade from its members on every run."""
    shutil.rmtree(folder, ignore_errors=True)
    return folder


def latency(run: Path, copies: int, out: Path) -> dict:
    """`zoo bench` of one member's export and of an ensemble of `copies` of it."""
    member = export_run(run, fresh(out / "member")).folder
    ensemble = make_ensemble([run] * copies, fresh(out / "ensemble-run"))
    exported = export_run(ensemble.folder, fresh(out / "ensemble")).folder
    rows = {}
    for name, folder in (("member", member), (f"{copies} members", exported)):
        results = bench(folder, torch_eager=False, seconds=1.0)
        log_prob = next(row for row in results["graphs"] if row["graph"] == "log_prob")
        frame = next(f for f in results["trn_frame"] if f["operation"] == "grid_log_prob")
        rows[name] = {
            "log_prob_batch1_us": log_prob["batch1"]["onnxruntime"]["median_us"],
            "trn_frame_ms": frame["onnxruntime_ms"],
        }
    one, many = rows["member"], rows[f"{copies} members"]
    return {
        **rows,
        "log_prob_ratio": many["log_prob_batch1_us"] / one["log_prob_batch1_us"],
        "trn_frame_ratio": many["trn_frame_ms"] / one["trn_frame_ms"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    parser.add_argument("--trn-run", type=Path, default=Path("runs/gmm.trn-synthetic"))
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/ensembles.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    console = Console(width=150)

    members = [args.runs / f"gmm.scalar-k2.seed{seed}" for seed in args.seeds]
    accuracy = {f"seed {seed}": gap(run) for seed, run in zip(args.seeds, members, strict=True)}
    weights = {}
    for scheme in ("equal", "fitted"):
        folder = fresh(args.runs / f"ensemble.scalar-k2.{scheme}")
        result = make_ensemble(members, folder, weights=scheme)
        weights[scheme] = result.weights
        accuracy[f"ensemble, {scheme} weights"] = gap(result.folder)

    timing = {
        "scalar-k2 gmm": latency(members[0], len(members), args.runs / "latency.scalar-k2"),
        "trn-synthetic gmm": latency(args.trn_run, len(members), args.runs / "latency.trn"),
    }

    table = Table(title="scalar-k2@2.0.0, gmm (16 components): test gap to the truth, nats")
    for column in ("model", "gap", "± SE", "NLL"):
        table.add_column(column, justify="left" if column == "model" else "right")
    for name, row in accuracy.items():
        table.add_row(name, f"{row['gap']:.4f}", f"{row['gap_se']:.4f}", f"{row['nll']:.4f}")
    console.print(table)
    console.print(f"fitted weights: {', '.join(f'{w:.3f}' for w in weights['fitted'])}")
    speed = Table(title=f"latency, one thread: one member against {len(members)}")
    for column in ("model", "members", "batch-1 log_prob µs", "TRN frame ms"):
        speed.add_column(column, justify="left" if column in ("model", "members") else "right")
    for model, rows in timing.items():
        for name in ("member", f"{len(members)} members"):
            row = rows[name]
            speed.add_row(model, name, f"{row['log_prob_batch1_us']:.1f}",
                          f"{row['trn_frame_ms']:.2f}")  # fmt: skip
    console.print(speed)

    best = min(accuracy[f"seed {seed}"]["gap"] for seed in args.seeds)
    equal = accuracy["ensemble, equal weights"]["gap"]
    targets = [
        {
            "target": "five-seed gmm ensemble on scalar-k2, equal weights: test gap",
            "value": equal,
            "limit": TARGETS["scalar_k2_gap"],
            "met": equal <= TARGETS["scalar_k2_gap"],
            "best_member": best,
        }
    ]
    for model, rows in timing.items():
        for key, what in (
            ("log_prob_ratio", "batch-1 log_prob"),
            ("trn_frame_ratio", "TRN frame"),
        ):
            targets.append(
                {
                    "target": f"{model}: {what} of {len(members)} members / one member",
                    "value": rows[key],
                    "limit": TARGETS["latency_ratio"],
                    "met": rows[key] <= TARGETS["latency_ratio"],
                }
            )
    for target in targets:
        verdict = "met " if target["met"] else "MISS"
        console.print(f"{verdict} {target['target']}: {target['value']:.4f}")
    results = {
        "members": [str(run) for run in members],
        "machine": describe_machine(),
        "accuracy": accuracy,
        "weights": weights,
        "latency": timing,
        "targets": targets,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
