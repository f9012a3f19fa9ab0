"""Whether a TRN density reads the surface or its recipe: NLL and fix error against the offset.

In the loop a filter places each landmark's search window at its prediction, so the landmark's
true offset from the window centre is the filter's prediction error, which after a stretch
without texture reaches the search radius. This benchmark draws surfaces with
`SurfaceSimulator.draw_at` at chosen radial offsets r (0 to 16 px, the search radius, in a
random direction per frame, plus a sub-pixel jitter), with the trn-synthetic simulator
otherwise, and scores every model on them:

- NLL per match class (inlier, outlier, multi-peak) and offset, with standard errors; a bounded
  model's NLL is over the rows within its bounds, and the share beyond them is reported;
- the per-frame fix error (`frame_fix` over a frame of LANDMARKS surfaces that share one
  offset, the search centred on the window centre, as the loop's fix is) per offset.

Each model sees the surfaces cropped to its own condition side (41 for trn-synthetic's and
trn-loop@2.0.0's, 65 for trn-loop@1.0.0's); every crop holds the same surface about the same
peak. A model that learned where
its recipe put the truth, rather than reading the surface, scores correct matches worse the
farther they lie from the centre. Writes benchmarks/results/offset_sweep.json and .png.

    python benchmarks/offset_sweep.py [--models DIR ...] [--frames 60] [--seed 0]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import track  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.files import read_toml  # noqa: E402
from zoo.core.machine import describe_machine  # noqa: E402
from zoo.estimators import LandmarkLikelihood  # noqa: E402
from zoo.estimators.fix import FixSearch, frame_fix  # noqa: E402
from zoo.runtime import DensityModel  # noqa: E402
from zoo.trn import CLASSES, SurfaceSimulator, TRNConfig  # noqa: E402

OFFSETS = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0)
LANDMARKS = 10
RECIPE = Path("datasets/trn-synthetic.toml")
DEFAULT_MODELS = ("fixed-gaussian", "gmm")
TARGET = {"within_nats": 0.2, "up_to_px": 12.0}


def surfaces(frames: int, seed: int) -> dict:
    """Per offset, `frames` frames of LANDMARKS surfaces cropped to 65 x 65, their residuals,
    classes and the frame's offset vector."""
    table = read_toml(RECIPE, "recipe")["simulator"]
    config = TRNConfig.from_mapping({**table, "max_offset": 16.0})
    simulator = SurfaceSimulator(config)
    rng = np.random.default_rng(seed)
    drawn = {}
    for radius in track(OFFSETS, description="surfaces"):
        angle = rng.uniform(0, 2 * np.pi, frames)
        # A sub-pixel jitter: at whole-pixel offsets the peak's refinement errs least, which
        # would flatter the centre bin.
        offset = radius * np.stack([np.sin(angle), np.cos(angle)], axis=1)
        offset = np.clip(offset + rng.uniform(-0.5, 0.5, offset.shape), -16.0, 16.0)
        draw = simulator.draw_at(rng, np.repeat(offset, LANDMARKS, axis=0))
        drawn[radius] = {
            "condition": draw.condition,
            "residual": draw.residual,
            "match_class": draw.match_class,
            "offset": offset,
        }
    return drawn


def crop(condition: np.ndarray, side: int) -> np.ndarray:
    """The centre `side` x `side` of re-centred surfaces: the same crop about the same peak."""
    margin = (condition.shape[-1] - side) // 2
    return condition[:, margin : margin + side, margin : margin + side]


def score(model: DensityModel, drawn: dict) -> dict:
    """NLL per class and fix error per offset."""
    side = model.condition_shape[0]
    likelihood = LandmarkLikelihood(model)
    search = FixSearch()
    results = {}
    for radius, rows in drawn.items():
        condition = crop(rows["condition"], side)
        residual, labels = rows["residual"], rows["match_class"]
        log_prob = model.log_prob(condition, residual).astype(np.float64)
        per_class = {}
        for index, name in enumerate(CLASSES):
            chosen = labels == index
            finite = chosen & np.isfinite(log_prob)
            values = -log_prob[finite]
            se = values.std(ddof=1) / np.sqrt(values.size) if values.size > 1 else None
            per_class[name] = {
                "rows": int(chosen.sum()),
                "beyond_bounds": int((chosen & ~np.isfinite(log_prob)).sum()),
                "nll": float(values.mean()) if values.size else None,
                "se": None if se is None else float(se),
            }
        errors = []
        for frame, offset in enumerate(rows["offset"]):
            part = slice(frame * LANDMARKS, (frame + 1) * LANDMARKS)
            # Truth at h = 0: landmark l's residual under h is residual_l - h.
            observed = likelihood.frame(condition[part], residual[part], np.zeros((LANDMARKS, 2)))
            fix = frame_fix(observed, offset, search)
            errors.append(float(np.hypot(*fix.position)))
        errors = np.array(errors)
        results[radius] = {
            "classes": per_class,
            "fix_cep50": float(np.median(errors)),
            "fix_p90": float(np.percentile(errors, 90)),
            "fix_beyond_3px": float(np.mean(errors > 3.0)),
        }
    return results


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    for name, rows in results.items():
        offsets = [float(r) for r in rows]
        for axis, match_class in zip(axes[:3], CLASSES, strict=True):
            nll = [rows[r]["classes"][match_class]["nll"] for r in rows]
            se = [rows[r]["classes"][match_class]["se"] or 0.0 for r in rows]
            axis.errorbar(offsets, nll, yerr=se, marker="o", ms=3, capsize=2, label=name)
        axes[3].plot(offsets, [rows[r]["fix_cep50"] for r in rows], marker="o", ms=3, label=name)
    for axis, match_class in zip(axes[:3], CLASSES, strict=True):
        # A model scored beyond its bounds by its Gaussian alone reaches thousands of nats.
        axis.set(title=f"{match_class}s", xlabel="true offset from window centre (px)",
                 ylabel="NLL (nats, symmetric log scale)", yscale="symlog")  # fmt: skip
    axes[3].set(title=f"per-frame fix, {LANDMARKS} landmarks", xlabel="true offset (px)",
                ylabel="fix CEP50 (px)", yscale="log")  # fmt: skip
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, nargs="+", default=None,
                        help="export folders [export/{fixed-gaussian,gmm}.{trn-synthetic,"
                        "trn-loop} that exist]")  # fmt: skip
    parser.add_argument("--frames", type=int, default=60, help="frames per offset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/offset_sweep.json"))
    args = parser.parse_args()
    console = Console(width=160)
    folders = args.models or [
        folder
        for dataset in ("trn-synthetic", "trn-loop")
        for family in DEFAULT_MODELS
        if (folder := Path("export") / f"{family}.{dataset}").is_dir()
    ]
    models = {}
    for folder in folders:
        model = DensityModel.load(folder, out_of_range="ignore")
        # Two versions of a dataset's model share its id: the dataset tells them apart.
        name = model.model_id
        if name in models:
            name = f"{name} ({model.manifest['dataset']['identifier']})"
        models[name] = model
    started = time.perf_counter()
    drawn = surfaces(args.frames, args.seed)
    simulated = time.perf_counter() - started
    results = {name: score(model, drawn) for name, model in models.items()}

    for match_class in CLASSES:
        out = Table(title=f"NLL of {match_class}s by true offset (px); ± SE")
        out.add_column("model")
        for radius in OFFSETS:
            out.add_column(f"{radius:g}", justify="right")
        for name, rows in results.items():
            cells = []
            for radius in OFFSETS:
                cell = rows[radius]["classes"][match_class]
                cells.append("—" if cell["nll"] is None else f"{cell['nll']:.2f}")
            out.add_row(name, *cells)
        console.print(out)
    out = Table(title=f"per-frame fix CEP50 (px), {LANDMARKS} landmarks a frame")
    out.add_column("model")
    for radius in OFFSETS:
        out.add_column(f"{radius:g}", justify="right")
    for name, rows in results.items():
        out.add_row(name, *(f"{rows[r]['fix_cep50']:.3f}" for r in OFFSETS))
    console.print(out)

    targets = []
    for name, rows in results.items():
        centre = rows[0.0]["classes"]["inlier"]["nll"]
        reach = [r for r in OFFSETS if r <= TARGET["up_to_px"]]
        worst = max(rows[r]["classes"]["inlier"]["nll"] - centre for r in reach)
        targets.append({"model": name, "inlier_nll_rise_to_12px": worst,
                        "met": worst <= TARGET["within_nats"]})  # fmt: skip
        console.print(f"{'met ' if targets[-1]['met'] else 'MISS'} {name}: inlier NLL rises "
                      f"{worst:+.3f} nats from the centre up to 12 px")  # fmt: skip

    args.json.parent.mkdir(parents=True, exist_ok=True)
    figure = args.json.with_suffix(".png")
    plot(results, figure)
    payload = {
        "command": " ".join(["python", *sys.argv]),
        "offsets_px": list(OFFSETS),
        "frames_per_offset": args.frames,
        "landmarks_per_frame": LANDMARKS,
        "seed": args.seed,
        "simulator": f"{RECIPE} with max_offset 16",
        "simulation_seconds": simulated,
        "machine": describe_machine(),
        "models": {name: {f"{r:g}": v for r, v in rows.items()} for name, rows in results.items()},
        "target": TARGET,
        "targets": targets,
    }
    args.json.write_text(json.dumps(payload, indent=2) + "\n")
    console.print(f"wrote {args.json} and {figure}")


if __name__ == "__main__":
    main()
