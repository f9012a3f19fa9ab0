r"""``zoo ensemble``: finished runs of one dataset combined into an ensemble run, untrained.

The ensemble's run folder is like any other (``model.safetensors`` with every member's
weights, ``config.json`` naming the members' families and runs, ``train_log.jsonl`` with its
validation NLL), so ``zoo eval``, ``zoo export``, ``zoo bench`` and ``zoo fly`` take it as
they take a trained family.
"""

__all__ = ["WEIGHTS", "EnsembleResult", "fit_weights", "make_ensemble"]

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

import zoo
from zoo.core.claim import claim
from zoo.core.run_folder import CHECKPOINT_FORMAT, CONFIG, LOG, load_config, training_finished
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.models.ensemble import Ensemble
from zoo.training.checkpoint import load_model, save_model
from zoo.training.train import eval_batch

WEIGHTS = ("equal", "fitted")
r"""How the members are weighted: equally, or by EM on the validation split."""

EM_ITERATIONS = 200
EM_TOLERANCE = 1e-7


@dataclass(frozen=True)
class EnsembleResult:
    r"""Where the ensemble run is, its weights, and the validation NLL of it and its members."""

    folder: Path
    weights: list[float]
    val_nll: float
    member_val_nll: list[float]


@torch.no_grad()
def _member_log_prob(
    ensemble: Ensemble, condition: torch.Tensor, residual: torch.Tensor
) -> torch.Tensor:
    r"""The members' log densities :math:`(R, M)` of rows, float64, in batches."""
    rows = eval_batch(tuple(condition.shape[1:]))
    return torch.cat(
        [
            ensemble.member_log_prob(condition[i : i + rows], residual[i : i + rows])
            for i in range(0, len(residual), rows)
        ]
    ).double()


def fit_weights(member_log_prob: torch.Tensor) -> list[float]:
    r"""The mixture weights that maximise the likelihood of rows whose members' log densities
    are ``member_log_prob`` :math:`(R, M)`, by EM from equal weights.

    References:
        | Maximum Likelihood from Incomplete Data via the EM Algorithm (Dempster et al., 1977)
    """
    M = member_log_prob.shape[1]
    log_weight = torch.full((M,), -torch.log(torch.tensor(float(M), dtype=torch.float64)))
    previous = -torch.inf
    for _ in range(EM_ITERATIONS):
        joint = member_log_prob + log_weight
        total = torch.logsumexp(joint, -1)
        likelihood = float(total.mean())
        log_weight = torch.logsumexp(joint - total[:, None], 0) - torch.log(
            torch.tensor(float(len(total)), dtype=torch.float64)
        )
        if likelihood - previous < EM_TOLERANCE:
            break
        previous = likelihood
    return torch.exp(log_weight).tolist()


def _check_members(runs: Sequence[Path]) -> list[dict]:
    if len(runs) < 2:
        raise InputError(f"an ensemble needs at least two member runs, got {len(runs)}")
    configs = []
    for run in runs:
        config = load_config(run)
        if config["family"] == Ensemble.family:
            raise InputError(f"{run} is an ensemble; give its members instead")
        if not training_finished(run):
            raise InputError(f"{run} has not finished training; finish it with zoo train --resume")
        configs.append(config)
    first = configs[0]
    for run, config in zip(runs[1:], configs[1:], strict=True):
        ours, theirs = config["dataset"], first["dataset"]
        if ours.get("manifest_sha256") != theirs.get("manifest_sha256"):
            raise InputError(
                f"{run} was trained on {ours.get('identifier')} and {runs[0]} on "
                f"{theirs.get('identifier')}: the members of an ensemble share one dataset"
            )
        if config["spec"] != first["spec"]:
            raise InputError(f"{run} and {runs[0]} model residuals of other K or bounds")
    return configs


def make_ensemble(
    runs: Sequence[str | Path],
    out: str | Path,
    weights: str = "equal",
    model_id: str | None = None,
) -> EnsembleResult:
    r"""Combines finished runs into an ensemble run folder.

    Arguments:
        runs: Two or more finished run folders of one dataset (any families).
        out: The ensemble's run folder.
        weights: One of :data:`WEIGHTS`; ``fitted`` needs the dataset's validation split.
        model_id: Its name in cards and exports; defaults to ``ensemble.<dataset name>``.

    Raises:
        InputError: Fewer than two runs; a run that is not finished, is an ensemble, or was
            trained on another dataset or shape; ``out`` already holds a run; an unknown
            ``weights``; a dataset that cannot be read.
    """
    runs, out = [Path(run) for run in runs], Path(out)
    if weights not in WEIGHTS:
        raise InputError(f"weights must be one of {', '.join(WEIGHTS)}, got {weights!r}")
    configs = _check_members(runs)
    with claim(out, "zoo ensemble"):
        return _combine(runs, configs, out, weights, model_id)


def _combine(
    runs: list[Path], configs: list[dict], out: Path, weights: str, model_id: str | None
) -> EnsembleResult:
    if (out / CONFIG).exists():
        raise InputError(f"{out} already holds a run; choose another --out")
    members = [load_model(run) for run in runs]
    first = configs[0]
    specs = [{"family": c["family"], "hyperparameters": c["hyperparameters"]} for c in configs]
    ensemble = Ensemble(members[0].spec, specs)
    for slot, member in zip(ensemble.members, members, strict=True):
        slot.load_state_dict(member.state_dict())
    ensemble.eval()

    data = Dataset.open(first["dataset"]["folder"], verify=False)
    val = data.split("val").load()
    condition, residual = torch.from_numpy(val["condition"]), torch.from_numpy(val["residual"])
    member_log_prob = _member_log_prob(ensemble, condition, residual)
    weight = fit_weights(member_log_prob) if weights == "fitted" else [1.0 / len(runs)] * len(runs)
    ensemble.log_weight.copy_(torch.log(torch.tensor(weight)))
    val_nll = float(-torch.logsumexp(member_log_prob + ensemble.log_weight.double(), -1).mean())
    member_val_nll = (-member_log_prob.mean(0)).tolist()

    name = model_id or f"ensemble.{data.manifest['name']}"
    config = {
        "format": CHECKPOINT_FORMAT,
        "model_id": name,
        "family": Ensemble.family,
        "hyperparameters": ensemble.hyperparameters(),
        "spec": first["spec"],
        "dataset": first["dataset"],
        "training": {
            "members": [
                {"run": str(run.resolve()), "model_id": c["model_id"], "seed": c["seed"]}
                for run, c in zip(runs, configs, strict=True)
            ],
            "weights": weights,
            "max_epochs": 0,
            "patience": 0,
        },
        "seed": None,
        "code_version": zoo.__version__,
    }
    save_model(out, ensemble, config)
    with open(out / LOG, "w") as log:
        log.write(json.dumps({"epoch": 0, "val_nll": val_nll, "seconds": 0.0}) + "\n")
    return EnsembleResult(out, weight, val_nll, member_val_nll)
