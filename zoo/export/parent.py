r"""The parent a fine-tuning names (``zoo train --init``): a run folder, an export folder or a
registry name.

An export holds no checkpoint, but every graph keeps the model's parameters and buffers as
initializers under their ``state_dict`` names (prefixed ``model.``). They are read back from the
graphs, the batch norms the export folded into their convolutions become the identity
(:func:`zoo.training.initial.identity_batch_norms`), and the model is checked against the
export's own test data, so weights that do not reproduce the graph's outputs are never trained
on.
"""

__all__ = ["load_parent"]

from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from zoo.errors import InputError
from zoo.export.parity import RELATIVE, TOLERANCE
from zoo.export.test_data import read_test_data
from zoo.models import DataSpec, family_class
from zoo.models import DensityModel as TorchModel
from zoo.runtime import DensityModel
from zoo.training.initial import (
    STANDARDISATION_BUFFERS,
    Parent,
    check_trainable,
    identity_batch_norms,
    run_parent,
)
from zoo.training.scoring import is_run_folder


def load_parent(reference: str | Path, registry: str | None = None) -> Parent:
    r"""Reads the model ``zoo train --init`` names.

    Arguments:
        reference: A run folder, an export folder or a registry name ``NAME[@VERSION]``.
        registry: The registry a name is looked up in.

    Raises:
        InputError: The model cannot be read, is an ensemble or a fixed Gaussian, or its
            graphs' weights do not reproduce its test data.
    """
    path = Path(reference)
    if is_run_folder(path):
        return run_parent(path)
    # Loading checks every graph and the weights against the manifest's sha256 first.
    exported = DensityModel.load(reference, registry=registry)
    folder, manifest = exported.folder, exported.manifest
    family = manifest["family"]
    if family == "ensemble":
        raise InputError(f"--init {reference} is an ensemble: fine-tune one of its members")
    check_trainable(family_class(family), reference)
    model, folded = _from_graphs(folder, manifest)
    record = {
        "model": str(reference),
        "model_id": manifest["model_id"],
        "family": family,
        "version": None if folder.resolve() == path.resolve() else folder.name,
        "sha256": manifest["weights"]["sha256"],
    }
    return Parent(model, record, folded)


def _from_graphs(folder: Path, manifest: dict[str, Any]) -> tuple[TorchModel, tuple[str, ...]]:
    r"""The torch model an export's graphs hold, with its folded batch norms as the identity,
    checked against the log_prob graph's test data; and those batch norms' names."""
    bounds = manifest["bounds"]
    spec = DataSpec(
        K=manifest["K"],
        condition_shape=tuple(manifest["condition_shape"]),
        lower=tuple(bounds["lower"]),
        upper=tuple(bounds["upper"]),
    )
    family = manifest["family"]
    try:
        model = family_class(family)(spec, **manifest["hyperparameters"])
    except (TypeError, ValueError) as error:
        raise InputError(f"{folder}: cannot build its {family} model: {error}") from None
    wanted = model.state_dict()
    found: dict[str, torch.Tensor] = {}
    # The log_prob graph holds every weight the density uses, and its test data check them.
    graph = manifest["graphs"]["log_prob"]
    proto = onnx.load(str(folder / graph["file"]), load_external_data=True)
    for initializer in proto.graph.initializer:
        key = initializer.name.removeprefix("model.")
        if key in wanted:
            found[key] = torch.from_numpy(numpy_helper.to_array(initializer).copy())
    folded = identity_batch_norms(model, found)
    # A standardisation the family does not use (the discretized family's residual one) is in
    # no graph; its initial value is kept, and the test data below show it unused.
    found |= {key: wanted[key] for key in STANDARDISATION_BUFFERS if key not in found}
    missing = [key for key in wanted if key not in found or found[key].shape != wanted[key].shape]
    if missing:
        raise InputError(
            f"{folder}: its graphs do not hold the weights {missing[0]!r} of its family "
            f"({len(missing)} missing, folded by the export): fine-tune its run folder instead"
        )
    model.load_state_dict(found)
    model.eval()
    inputs, outputs = read_test_data(folder / graph["test_data"])
    with torch.no_grad():
        got = model.log_prob(
            torch.from_numpy(inputs["condition"].copy()),
            torch.from_numpy(inputs["residual"].copy()),
        ).numpy()
    want = outputs["log_prob"]
    finite = np.isfinite(want)
    close = np.abs(got[finite] - want[finite]) <= TOLERANCE + RELATIVE * np.abs(want[finite])
    if not (np.array_equal(np.isfinite(got), finite) and close.all()):
        raise InputError(
            f"{folder}: the weights read from its graphs do not reproduce its log_prob test "
            "data; fine-tune its run folder instead"
        )
    return model, folded
