r"""Model cards: a trained (and exported) model described in Markdown, every number from its files.

A card has the Hugging Face layout — YAML front matter with ``license``, ``library_name``,
``tags``, ``datasets`` and a ``model-index`` of the measured metrics — then the sections of
Mitchell et al.: model details, intended use, factors, metrics, evaluation data, training data,
and caveats, and for an export its graphs and their measured speed. It reads the run's
``config.json``, ``train_log.jsonl``, ``model.safetensors`` and ``metrics.json`` (``zoo eval``),
and the export's ``manifest.json`` and ``bench.json`` (``zoo bench``); it types no number.

References:
    | Model Cards for Model Reporting (Mitchell et al., 2019)
    | https://arxiv.org/abs/1810.03993
"""

__all__ = ["model_card", "write_model_card"]

import json
import math
import struct
from pathlib import Path
from typing import Any

from zoo.core.files import partial_path
from zoo.core.run_folder import LOG, METRICS, MODEL, load_config, training_finished
from zoo.errors import InputError
from zoo.runtime.model import MANIFEST, check_manifest
from zoo.trn import training_offsets_caveat

README = "README.md"
r"""The card's name in an export folder, which makes the folder a model repository."""

BENCH = "bench.json"


def _details(family: str, config: dict[str, Any], training: dict[str, Any]) -> list[str]:
    r"""The card's lines on the family and its training: an ensemble's members instead."""
    if family == "ensemble":
        members = ", ".join(
            f"`{member['model_id']}` (seed {member['seed']}, weight {weight:.3f})"
            for member, weight in zip(
                training["members"], config["hyperparameters"]["weights"], strict=True
            )
        )
        return [
            f"- Family: `{family}` of {len(training['members'])} members, {training['weights']} "
            f"weights: {members}",
            f"- Not trained itself: its members' runs combined by `zoo ensemble`, aleatoric-zoo "
            f"{config['code_version']}",
        ]
    return [
        f"- Family: `{family}`; hyper-parameters: "
        + ", ".join(f"{k} = {v}" for k, v in config["hyperparameters"].items()),
        f"- Training: AdamW, peak rate {training['learning_rate']:g}, batch "
        f"{training['batch_size']}, weight decay {training['weight_decay']:g}, at most "
        f"{training['max_epochs']} epochs, seed {config['seed']}, aleatoric-zoo "
        f"{config['code_version']}",
    ]


_FAMILY_TEXT = {
    "fixed-gaussian": "one Gaussian, with a uniform background if fitted with one, for every "
    "condition: the current practice the learned families are compared with",
    "gaussian": "a Gaussian whose mean and LDL covariance a network predicts from the condition",
    "gmm": "a Gaussian mixture density network with LDL covariances, softmax weights and an "
    "optional uniform background over the residual bounds",
    "discretized": "a categorical distribution over a grid of bins on the residual bounds, its "
    "logits from a sub-pixel convolutional decoder",
    "sged-mixture": "a mixture density network of multivariate skewed generalised error "
    "distributions, each with its own location, scales, rotation, skews and shape p, softmax "
    "weights and an optional uniform background over the residual bounds",
    "flow": "a conditional normalising flow (RealNVP affine or rational-quadratic spline "
    "couplings; stacked monotone splines at K = 1)",
    "ensemble": "a deep ensemble, the weighted mixture of its members' densities, whose "
    "disagreement is its epistemic score",
}


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read {path}: {error}") from None


def _parameters(path: Path) -> int:
    r"""The number of weights in a safetensors file, from its JSON header alone."""
    with open(path, "rb") as file:
        (length,) = struct.unpack("<Q", file.read(8))
        header = json.loads(file.read(length))
    return sum(math.prod(t["shape"]) for name, t in header.items() if name != "__metadata__")


def _log(run: Path) -> list[dict[str, Any]]:
    try:
        return [json.loads(line) for line in (run / LOG).read_text().splitlines() if line]
    except FileNotFoundError:
        return []


def _metric(value: float | None, se: float | None = None, digits: int = 4) -> str:
    if value is None:
        return "not measured"
    text = f"{value:.{digits}f}"
    return text + (f" ± {se:.{digits}f}" if se is not None else "")


def _model_index(model_id: str, dataset: str, metrics: dict[str, Any] | None) -> list[str]:
    lines = ["model-index:", f"- name: {model_id}", "  results:"]
    lines += [
        "  - task: {type: conditional-density-estimation, name: Conditional density estimation}",
        f"    dataset: {{type: {dataset.split('@')[0]}, name: {dataset}, split: "
        f"{metrics['split'] if metrics else 'test'}}}",
        "    metrics:",
    ]
    if metrics is None:
        return lines[:-1]
    nll = metrics["nll"]
    values = [("nll", nll["nll_finite"], "NLL (nats)")]
    if nll.get("gap") is not None:
        values.append(("nll_gap", nll["gap"], "NLL minus the true density's NLL (nats)"))
    if metrics.get("hellinger"):
        values.append(("hellinger", metrics["hellinger"]["mean"], "Hellinger distance"))
    lines += [
        f"    - {{type: {kind}, value: {value:.6g}, name: {json.dumps(name)}}}"
        for kind, value, name in values
    ]
    return lines


def _factors(metrics: dict[str, Any] | None) -> list[str]:
    r"""The NLL by each label's value, where the test rows are labelled."""
    factors = (metrics or {}).get("factors")
    if not factors:
        return [
            "The density depends on the condition only; the test rows carry no labels to break "
            "its results down by."
        ]
    lines = ["The NLL (nats) of the test rows of each label's value:", ""]
    for label, values in factors.items():
        lines += [f"| {label} | rows | NLL |", "| --- | ---: | ---: |"]
        lines += [
            f"| {name} | {row['rows']:,} | {_metric(row['nll_finite'], row['nll_finite_se'])} |"
            for name, row in values.items()
        ]
        lines.append("")
    return lines[:-1]


def model_card(run: Path, export: Path | None = None) -> str:
    r"""The Markdown model card of a run folder, and of its export folder if given.

    Arguments:
        run: A folder written by ``zoo train``, scored by ``zoo eval`` for its metrics.
        export: The run's export folder, for its graphs and ``zoo bench`` speed.

    Raises:
        InputError: ``run`` is not a trained run, its training has not finished, or ``export``
            is not this run's export.
    """
    run = Path(run)
    config = load_config(run)
    if not training_finished(run):
        raise InputError(
            f"{run} has not finished training; continue it with zoo train --resume --out {run}"
        )
    model_id, family = config["model_id"], config["family"]
    dataset = config["dataset"]["identifier"]
    metrics = _read_json(run / METRICS)
    log = _log(run)
    trained = [row for row in log if "val_nll" in row]
    manifest = bench = None
    if export is not None:
        export = Path(export)
        manifest = _read_json(export / MANIFEST)
        if manifest is None:
            raise InputError(f"{export} is not an export folder (no {MANIFEST})")
        check_manifest(manifest, str(export / MANIFEST))
        if manifest["model_id"] != model_id:
            raise InputError(f"{export} holds {manifest['model_id']}, not {model_id}")
        bench = _read_json(export / BENCH)

    spec, training = config["spec"], config["training"]
    shape = "×".join(map(str, spec["condition_shape"]))
    bounds = ", ".join(
        f"[{lo:g}, {hi:g}]" for lo, hi in zip(spec["lower"], spec["upper"], strict=True)
    )
    name, version = dataset.split("@")
    lines = [
        "---",
        "license: mit",
        "library_name: aleatoric-zoo",
        f"tags: [aleatoric-uncertainty, conditional-density-estimation, {family}"
        + (", onnx]" if manifest else "]"),
        f"datasets: [{dataset}]",
        *_model_index(model_id, dataset, metrics),
        "---",
        "",
        f"# {model_id}",
        "",
        f"A learned conditional density p(ε | x) of {spec['K']}-dimensional residuals given "
        f"{shape} conditions: {_FAMILY_TEXT.get(family, family)}.",
        "",
        "## Model details",
        "",
        *_details(family, config, training),
        f"- Weights: {_parameters(run / MODEL):,} in `{MODEL}` (safetensors)",
    ]
    parent = config.get("init")
    if parent:
        version = f"@{parent['version']}" if parent["version"] else ""
        lines.append(
            f"- Fine-tuned from `{parent['model_id']}{version}` (weights sha256 "
            f"`{parent['sha256'][:12]}…`), its input standardisation "
            f"{'kept' if parent['standardisation'] == 'keep' else 'refitted to this data'}"
        )
    if trained and family == "ensemble":
        lines.append(f"- Validation NLL {trained[-1]['val_nll']:.4f} nats")
    elif trained:
        best = min(trained, key=lambda row: row["val_nll"])
        lines.append(
            f"- Trained {trained[-1]['epoch']} epochs in {trained[-1]['seconds'] / 60:.1f} "
            f"minutes; best validation NLL {best['val_nll']:.4f} nats at epoch {best['epoch']}"
        )
    lines += [
        "",
        "## Intended use",
        "",
        f"The likelihood of residuals of the system `{name}` models, inside an estimator: "
        "particle-filter weights, a per-frame fix, a GMM-aware Kalman filter. Out of scope: "
        f"conditions unlike the training data's, and residuals outside the bounds {bounds} "
        "(a bounded family gives them zero density; the others extrapolate untested).",
        "",
        "## Factors",
        "",
        *_factors(metrics),
        "",
        "## Metrics",
        "",
    ]
    if metrics is None:
        lines.append(f"Not measured: run `zoo eval {run}` for `{METRICS}`.")
    else:
        nll = metrics["nll"]
        lines += [
            f"On the {metrics['split']} split of {dataset}, {nll['rows']:,} rows:",
            "",
            "| metric | value |",
            "| --- | ---: |",
            f"| NLL (nats) | {_metric(nll['nll_finite'], nll['nll_finite_se'])} |",
        ]
        if nll["out_of_bounds_fraction"] > 0:
            lines.append(f"| rows outside the bounds | {nll['out_of_bounds_fraction']:.4%} |")
        if nll.get("gap") is not None:
            lines.append(f"| NLL − true NLL (paired) | {_metric(nll['gap'], nll['gap_se'])} |")
        if metrics.get("hellinger"):
            hellinger = metrics["hellinger"]
            lines.append(
                f"| Hellinger to the truth | {_metric(hellinger['mean'], hellinger['se'])} |"
            )
        if metrics.get("marginal_hellinger"):
            marginal = metrics["marginal_hellinger"]
            lines.append(
                f"| marginal Hellinger (floor of the rows' own noise) | "
                f"{_metric(marginal['value'])} ({_metric(marginal['floor'])}) |"
            )
        if metrics.get("calibration"):
            calibration = metrics["calibration"]
            bins = "×".join(map(str, calibration["bins"]))
            lines.append(
                f"| calibration error on {bins} bins (floor of a model that is right) | "
                f"{_metric(calibration['ece'])} ({_metric(calibration['ece_floor'])}) |"
            )
    lines += [
        "",
        "## Evaluation and training data",
        "",
        f"`{dataset}`: trained on its train split, early-stopped on its validation split, "
        f"scored on its test split; its datasheet is `cards/datasets/{name}-{version}.md` "
        f"(recipe hash `{config['dataset']['recipe_hash'][:16]}…`).",
        "",
        "## Caveats",
        "",
        "Synthetic data: the density is as good as the simulator is like the user's system. "
        "The standard errors are those of the test rows, not of the training's randomness "
        "(one seed). The calibration and the marginal Hellinger distance take each row's bin "
        "probabilities from the model's own samples.",
    ]
    caveat = training_offsets_caveat((manifest or {}).get("dataset", {}).get("geometry") or {})
    if caveat is not None:
        lines += ["", f"In the loop: {caveat} (`benchmarks/flight.py --suite stress`)."]
    if manifest is not None:
        lines += ["", "## Export", "", f"ONNX opset {manifest['opset']}, `zoo.runtime`:", ""]
        lines += ["| graph | sha256 | parity |", "| --- | --- | --- |"]
        for entry in manifest["graphs"].values():
            parity = entry.get("parity", {})
            reference = parity.get("criterion", {}).get("reference", "torch").split()[-1]
            parity = f"reproduces {reference}" if parity.get("ok") else "unchecked"
            lines.append(f"| `{entry['file']}` | `{entry['sha256'][:16]}…` | {parity} |")
        if bench is not None:
            lines += [
                "",
                f"`zoo bench` on {bench['machine']['cpu']}, {bench['threads']} thread, "
                f"onnxruntime {bench['onnxruntime']}:",
                "",
            ]
            lines += [
                "| graph | batch 1 median µs | batch 1,024 rows/s |",
                "| --- | ---: | ---: |",
            ]
            for row in bench["graphs"]:
                latency = row["batch1"]["onnxruntime"]["median_us"]
                rate = row.get("batch1024", {}).get("onnxruntime_rows_per_s")
                lines.append(
                    f"| `{row['graph']}` | {latency:.1f} | "
                    + (f"{rate:,.0f} |" if rate is not None else "|")
                )
        lines += unfamiliarity_section(manifest)
    return "\n".join(lines) + "\n"


UNFAMILIARITY_HEADING = "## Unfamiliarity"


AUROC_TESTS = {
    "held_out": "held-out terrain: water, by a twin trained without it",
    "photographs": "photographs against procedural maps",
    "offsets": "true offsets beyond 4 px against within",
}
r"""The tests of ``benchmarks/unfamiliarity.py`` a card gives the AUROC of, by key."""


def unfamiliarity_section(
    manifest: dict[str, Any], auroc: dict[str, float] | None = None
) -> list[str]:
    r"""The card's lines on the export's unfamiliarity score: what it is, its quantiles on the
    training and validation rows and its threshold, and ``auroc``, the AUROCs
    ``benchmarks/unfamiliarity.py`` measured, by :data:`AUROC_TESTS` key; or why there is
    none."""
    lines = ["", UNFAMILIARITY_HEADING, ""]
    entry = manifest.get("unfamiliarity")
    if entry is None:
        reason = (
            "its density does not depend on its condition, so there is nothing to judge"
            if manifest["family"] == "fixed-gaussian"
            else "the export was made without its training data in place"
        )
        return [*lines, f"No unfamiliarity score: {reason}."]
    members = entry["members"]
    mixture = members[0]
    val, train = entry["quantiles"]["val"], entry["quantiles"]["train"]
    lines += [
        f"`DensityModel.unfamiliarity(x)` (graph `unfamiliarity.onnx`) scores how unlike the "
        f"training conditions a condition is: the negative log density of its encoder's "
        f"{mixture['dimensions']} standardised features under "
        + (
            "a Gaussian (their Mahalanobis distance, up to a constant)"
            if mixture["components"] == 1
            else f"a {mixture['components']}-component Gaussian mixture"
        )
        + f" fitted to {entry['rows']['train']:,} training rows"
        + (f", averaged over the {len(members)} members" if len(members) > 1 else "")
        + f". A condition is unfamiliar beyond {entry['threshold']:.4g}, the "
        f"{entry['threshold_quantile']} of {entry['rows']['val']:,} validation rows.",
        "",
        "| rows | q50 | q90 | q99 | q99.9 |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for name, q in (("train", train), ("val", val)):
        lines.append(
            f"| {name} | "
            + " | ".join(f"{q[k]:.4g}" for k in ("q50", "q90", "q99", "q99.9"))
            + " |"
        )
    if auroc:
        lines += [
            "",
            "`benchmarks/unfamiliarity.py`, AUROC of the score (1: every unfamiliar row above "
            "every familiar one; 0.5: chance):",
            "",
            "| test | AUROC |",
            "| --- | ---: |",
            *(f"| {AUROC_TESTS[key]} | {value:.3f} |" for key, value in auroc.items()),
        ]
    return lines


def replace_unfamiliarity_section(
    card: str, manifest: dict[str, Any], auroc: dict[str, float] | None = None
) -> str:
    r"""``card`` with its unfamiliarity section replaced by :func:`unfamiliarity_section`'s
    (added at the end where it has none)."""
    head, _, tail = card.partition(f"\n{UNFAMILIARITY_HEADING}\n")
    rest = tail.partition("\n## ")
    following = f"\n## {rest[2]}" if rest[1] else ""
    section = "\n".join(unfamiliarity_section(manifest, auroc)[1:])
    return head.rstrip("\n") + "\n\n" + section + "\n" + following


def write_model_card(run: Path, export: Path | None = None, out: Path | None = None) -> list[Path]:
    r"""Writes a run's card to ``out`` (default ``cards/models/<model-id>.md``) and, with an
    export, as its ``README.md``; each through a temporary file and an atomic rename.

    Returns:
        The files written.

    Raises:
        InputError: As :func:`model_card`, or a file cannot be written.
    """
    card = model_card(run, export)
    model_id = load_config(Path(run))["model_id"]
    paths = [Path(out) if out is not None else Path("cards") / "models" / f"{model_id}.md"]
    if export is not None:
        paths.append(Path(export) / README)
    for path in paths:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = partial_path(path)
            partial.write_text(card)
            partial.replace(path)
        except OSError as error:
            raise InputError(f"cannot write {path}: {error.strerror}") from None
    return paths
