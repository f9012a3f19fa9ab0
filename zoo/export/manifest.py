r"""``manifest.json`` of an export folder and the metadata every graph carries.

The manifest says what the folder holds without opening a graph: the model (family, :math:`K`,
condition shape, residual bounds and support, hyper-parameters, dataset and run it came from),
and for every graph its file, sha256, inputs and outputs with their shapes (dynamic axes named
``batch``, ``grid``, ``samples``), the noise ``sample`` takes, its test data and the measured
torch/onnxruntime parity. :mod:`zoo.runtime` checks it before loading anything.
"""

__all__ = [
    "EXPORT_FORMAT",
    "MANIFEST",
    "graph_entry",
    "graph_metadata",
    "model_entry",
    "parity_table",
]

import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from rich.table import Table

import zoo
from zoo.core.run_folder import relative_run
from zoo.export.wrappers import GraphSpec, TensorSpec
from zoo.models import DensityModel
from zoo.runtime.model import EXPORT_FORMAT, MANIFEST


def _version(package: str) -> str | None:
    try:
        return version(package)
    except PackageNotFoundError:
        return None


def _tensor(tensor: TensorSpec) -> dict[str, Any]:
    return {"name": tensor.name, "shape": list(tensor.shape), "dtype": "float32"}


def _geometry(dataset: dict[str, Any]) -> dict[str, Any]:
    r"""The matching geometry of a TRN dataset (its manifest's ``geometry``: window, template,
    largest true offset), which a flight checks its search radius against; empty for other
    datasets, or where the dataset's folder is gone."""
    path = Path(dataset.get("folder", "")) / "manifest.json"
    if not dataset.get("folder") or not path.is_file():
        return {}
    geometry = json.loads(path.read_text()).get("geometry")
    return {"geometry": geometry} if geometry else {}


def model_entry(
    model: DensityModel,
    config: dict[str, Any],
    run: Path,
    out: Path,
    model_sha256: str,
    opset: int,
) -> dict[str, Any]:
    r"""The model part of the manifest (everything but ``graphs``) of run ``run`` exported to
    ``out``; a fine-tuned run's parent (``init``) is kept with it."""
    dataset = config.get("dataset", {})
    return {
        "format": EXPORT_FORMAT,
        "model_id": config["model_id"],
        "family": model.family,
        "K": model.K,
        "condition_shape": list(model.spec.condition_shape),
        "bounds": {"lower": list(model.spec.lower), "upper": list(model.spec.upper)},
        "support": "bounds" if model.bounded else "real",
        "hyperparameters": model.hyperparameters(),
        "dataset": {
            **{
                key: dataset[key]
                for key in ("identifier", "recipe_hash", "manifest_sha256")
                if key in dataset
            },
            **_geometry(dataset),
        },
        "run": {"folder": relative_run(run, out), "model_sha256": model_sha256},
        "init": _parent(config.get("init")),
        "opset": opset,
        "producer": {
            "aleatoric-zoo": zoo.__version__,
            **{name: _version(name) for name in ("torch", "onnx", "onnxscript", "onnxruntime")},
        },
    }


def _parent(init: dict[str, Any] | None) -> dict[str, Any] | None:
    r"""A fine-tuned run's parent as the manifest keeps it: a registry model by its name, a
    folder by none of its path (which names a folder of the training machine)."""
    if init is None:
        return None
    return {**init, "model": init["model"] if init["version"] else None}


def graph_metadata(entry: dict[str, Any], graph: str) -> dict[str, str]:
    r"""The strings a graph keeps in its ``metadata_props``, so that a graph copied out of its
    folder still says what it is."""
    return {
        "format": entry["format"],
        "model_id": entry["model_id"],
        "family": entry["family"],
        "graph": graph,
        "K": str(entry["K"]),
        "condition_shape": json.dumps(entry["condition_shape"]),
        "bounds": json.dumps(entry["bounds"]),
        "support": entry["support"],
        "opset": str(entry["opset"]),
    }


def graph_entry(
    spec: GraphSpec, sha256: str, size: int, test_data: str, parity: dict[str, Any]
) -> dict[str, Any]:
    r"""One graph's entry of ``graphs``."""
    entry: dict[str, Any] = {
        "file": f"{spec.name}.onnx",
        "sha256": sha256,
        "bytes": size,
        "inputs": [_tensor(tensor) for tensor in spec.inputs],
        "outputs": [_tensor(tensor) for tensor in spec.outputs],
    }
    if spec.noise:
        entry["noise"] = [
            {"name": n.name, "distribution": n.distribution, "shape": list(n.shape)}
            for n in spec.noise
        ]
    entry["test_data"] = test_data
    entry["parity"] = parity
    return entry


def parity_table(manifest: dict[str, Any]) -> Table:
    r"""The graphs of a manifest with their size and measured parity, as a table."""
    table = Table(
        title=f"{manifest['model_id']} ({manifest['family']}): ONNX opset {manifest['opset']}"
    )
    for column in ("graph", "KiB", "|ORT−torch|", "|v| < 10", "ORT err", "torch err", "−inf"):
        table.add_column(column, justify="left" if column == "graph" else "right")
    for graph in manifest["graphs"].values():
        parity = graph["parity"]
        table.add_row(
            graph["file"].removesuffix(".onnx"),
            f"{graph['bytes'] / 1024:,.0f}",
            *(
                f"{parity[key]:.2g}"
                for key in (
                    "max_abs_diff",
                    "max_abs_diff_below_10",
                    "onnxruntime_error",
                    "torch_error",
                )
            ),
            f"{parity['nonfinite']:,}",
        )
    table.caption = (
        "|ORT−torch|: largest difference on finite values (and on those below 10); "
        "err: largest difference from the float64 model; −inf: non-finite outputs"
    )
    return table
