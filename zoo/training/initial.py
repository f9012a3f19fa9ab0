r"""``zoo train --init``: a training that starts from a trained model's weights.

The parent is a run folder, an export folder or a registry name. A run's weights are its
checkpoint; an export's are read back from its graphs (:func:`zoo.export.parent.load_parent`).
The export folds each batch norm of an image encoder into the convolution before it, so the
graphs hold the folded convolution and no batch norm. The batch norm is rebuilt as the identity
on the new training rows (Li et al.'s AdaBN): its running mean and variance are the moments of
its input over those rows, and its scale and shift undo them, so the model computes exactly
the parent's function in evaluation mode and nearly so in training mode, where a batch
normalises by its own moments.

References:
    | Revisiting Batch Normalization For Practical Domain Adaptation (Li et al., 2016)
    | https://arxiv.org/abs/1603.04779
"""

__all__ = [
    "STANDARDISATIONS",
    "STANDARDISATION_BUFFERS",
    "Parent",
    "check_trainable",
    "identity_batch_norms",
    "run_parent",
]

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from zoo.core.files import sha256_file
from zoo.core.run_folder import MODEL, load_config
from zoo.errors import InputError
from zoo.models import DensityModel
from zoo.training.checkpoint import load_model
from zoo.training.input import MemoryRows, StreamedRows

STANDARDISATIONS = ("keep", "refit")
r"""What a fine-tuning does with the parent's standardisation of conditions and residuals:
keep it, so the encoder sees its inputs on the scale it was trained on, or refit it to the new
training rows as a training from scratch does."""

STANDARDISATION_BUFFERS = ("condition_mean", "condition_std", "residual_mean", "residual_std")
# Training rows whose moments rebuild a folded batch norm.
_MOMENT_ROWS = 4096


@dataclass(frozen=True)
class Parent:
    r"""The model a fine-tuning starts from.

    Arguments:
        model: The parent, in eval mode.
        record: What the run's configuration and card keep of it: ``model`` (as named),
            ``model_id``, ``family``, ``version`` (a registry model's; else ``None``) and
            ``sha256`` (of its checkpoint or its ``weights.bin``).
        folded: The batch norms its export folded into their convolutions, by module name.
    """

    model: DensityModel
    record: dict[str, Any]
    folded: tuple[str, ...] = field(default=())

    def initialise(
        self,
        model: DensityModel,
        rows: MemoryRows | StreamedRows,
        standardisation: str,
        batch: int,
    ) -> None:
        r"""Gives ``model`` the parent's weights.

        Arguments:
            model: A model of the parent's family and shape, whose standardisation was fitted
                to the training rows.
            rows: The training rows, for the moments of folded batch norms.
            standardisation: One of :data:`STANDARDISATIONS`.
            batch: Rows per pass over them.
        """
        state = model.state_dict()
        fitted = {key: state[key].clone() for key in STANDARDISATION_BUFFERS}
        model.load_state_dict(self.model.state_dict())
        if standardisation == "refit":
            model.load_state_dict(fitted, strict=False)
        if self.folded:
            _rebuild_batch_norms(model, self.folded, rows, batch)


def check_trainable(family: type[DensityModel], init: str | Path) -> None:
    r"""Refuses to fine-tune a family that is fitted in closed form, not trained.

    Raises:
        InputError: The family is not trainable (the fixed Gaussian).
    """
    if not family.trainable:
        raise InputError(f"--init {init} is fitted, not trained: train the {family.family} anew")


def run_parent(run: Path) -> Parent:
    r"""The parent a run folder is: its checkpoint as it stands.

    Raises:
        InputError: The folder is not a run, or is an ensemble's.
    """
    config = load_config(run)
    if config["family"] == "ensemble":
        raise InputError(f"--init {run} is an ensemble: fine-tune one of its members")
    record = {
        "model": str(run),
        "model_id": config["model_id"],
        "family": config["family"],
        "version": None,
        "sha256": sha256_file(Path(run) / MODEL),
    }
    return Parent(load_model(run), record)


def identity_batch_norms(model: DensityModel, found: dict[str, torch.Tensor]) -> tuple[str, ...]:
    r"""The batch norms of ``model`` of which ``found`` holds nothing, as an export folds them;
    each is added to ``found`` as the identity in evaluation mode. Returns their names."""
    folded = tuple(
        name
        for name, module in model.named_modules()
        if isinstance(module, nn.BatchNorm2d)
        and not any(f"{name}.{key}" in found for key in module.state_dict())
    )
    for name in folded:
        module = model.get_submodule(name)
        identity = {
            "weight": torch.ones_like(module.weight),
            "bias": torch.zeros_like(module.bias),
            "running_mean": torch.zeros_like(module.running_mean),
            "running_var": torch.full_like(module.running_var, 1 - module.eps),
            "num_batches_tracked": torch.zeros_like(module.num_batches_tracked),
        }
        found |= {f"{name}.{key}": value for key, value in identity.items()}
    return folded


@torch.no_grad()
def _rebuild_batch_norms(
    model: DensityModel, names: tuple[str, ...], rows: MemoryRows | StreamedRows, batch: int
) -> None:
    r"""Sets each named batch norm to the identity on the first training rows: running mean
    and variance their input's moments, scale and shift undoing them."""
    modules = {name: model.get_submodule(name) for name in names}
    sums = {
        name: torch.zeros(3, m.num_features, dtype=torch.float64) for name, m in modules.items()
    }

    def hook(name: str) -> Any:
        def moments(_: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
            x = inputs[0].double()
            count = x.numel() / x.shape[1]
            sums[name] += torch.stack(
                [
                    x.sum((0, 2, 3)),
                    x.square().sum((0, 2, 3)),
                    torch.full_like(x[0, :, 0, 0], count),
                ]
            )

        return moments

    handles = [modules[name].register_forward_pre_hook(hook(name)) for name in names]
    was_training = model.training
    model.eval()
    seen = 0
    try:
        for condition, residual in rows.scored(batch):
            take = _MOMENT_ROWS - seen
            model.log_prob(condition[:take], residual[:take])
            seen += min(len(condition), take)
            if seen >= _MOMENT_ROWS:
                break
    finally:
        for handle in handles:
            handle.remove()
    for name, module in modules.items():
        total = sums[name]
        if dist.is_initialized():
            dist.all_reduce(total)
        mean = total[0] / total[2]
        variance = (total[1] / total[2] - mean.square()).clamp_min(0)
        running_var = (variance - module.eps).clamp_min(0)
        module.running_mean.copy_(mean)
        module.running_var.copy_(running_var)
        module.weight.copy_((running_var + module.eps).sqrt())
        module.bias.copy_(mean)
    model.train(was_training)
