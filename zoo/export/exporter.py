r"""``zoo export --onnx``: a trained run folder to ONNX graphs, test data and a manifest.

Every graph is traced, checked by :mod:`onnx.checker`, run by onnxruntime on the probes of
:mod:`zoo.export.parity` against the torch model, and given a ``test_data_set_0``. The folder
is built under a temporary name and moved into place only when every graph passes, so an
export folder with a manifest always holds graphs that reproduce their model.
"""

__all__ = ["ExportResult", "export_run"]

import copy
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch

from zoo.training.checkpoint import load_model

from zoo.core.run_folder import MODEL, load_config
from zoo.core.claim import CLAIM, claim
from zoo.runtime.condition_range import ConditionRange
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.export.manifest import (
    EXPORT_FORMAT,
    MANIFEST,
    graph_entry,
    graph_metadata,
    model_entry,
)
from zoo.export.onnx import OPSET, export_graph
from zoo.export.parity import (
    PROBES,
    TIE_MARGIN,
    Comparison,
    ParityError,
    compare,
    probe_inputs,
    resolve_ties,
    summarise,
)
from zoo.export.test_data import TEST_DATA, read_test_data, write_test_data
from zoo.export.unfamiliarity import export_score
from zoo.export.weights import WEIGHTS, share_weights
from zoo.export.wrappers import GraphSpec, graph_specs
from zoo.core.files import sha256_file, write_json
from zoo.models import DensityModel
from zoo.runtime.model import READABLE_FORMATS

TEST_ROWS = 8
r"""Evaluations in each graph's test data set."""


@dataclass(frozen=True)
class ExportResult:
    r"""Where the export is and what its manifest says."""

    folder: Path
    manifest: dict[str, Any]


def _example(model: DensityModel, spec: GraphSpec) -> tuple[torch.Tensor, ...]:
    r"""Tracing inputs whose dynamic axes all differ and exceed one: batch 3, grid 5,
    samples 4."""
    sizes = {"batch": 3, "grid": 5, "samples": 4}
    return tuple(
        torch.rand(*(sizes.get(size, size) for size in tensor.shape)) for tensor in spec.inputs
    )


def _prepare(out: Path) -> Path:
    r"""The temporary folder to build ``out`` in; refuses to replace a folder that is not an
    export."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        manifest = out / MANIFEST
        try:
            ours = json.loads(manifest.read_text()).get("format") in READABLE_FORMATS
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise InputError(f"{out} exists and is not an export folder; choose another --out")
    partial = out.with_name(f"{out.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        partial.mkdir(parents=True)
    except OSError as error:
        raise InputError(f"cannot write export folder {out}: {error.strerror}") from None
    return partial


def _install(partial: Path, out: Path) -> None:
    r"""Moves the finished folder to ``out``, replacing an earlier export."""
    if out.exists():
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        os.replace(partial, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(partial, out)


def _session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _torch_outputs(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> list[np.ndarray]:
    with torch.no_grad():
        outputs = module(*inputs)
    return [o.numpy() for o in (outputs if isinstance(outputs, tuple) else (outputs,))]


def _probe(
    spec: GraphSpec,
    reference: GraphSpec,
    session: ort.InferenceSession,
    inputs: tuple[torch.Tensor, ...],
) -> tuple[Comparison, list[np.ndarray]]:
    r"""Parity of one probe, and the float32 torch outputs.

    A sampler's draws whose choice uniform ``u`` lies on a tie are judged against the float64
    draw on the side each runtime took (:func:`~zoo.export.parity.resolve_ties`), and counted
    in the figures as ``ties``."""
    expected = _torch_outputs(spec.module, inputs)
    doubles = tuple(x.double() for x in inputs)
    truth = _torch_outputs(reference.module, doubles)
    feed = {t.name: x.numpy() for t, x in zip(spec.inputs, inputs, strict=True)}
    names = [tensor.name for tensor in spec.outputs]
    actual = session.run(None, feed)
    choice = [i for i, t in enumerate(spec.inputs) if t.name == "u"]
    if not choice:
        return compare(expected, actual, truth, names), expected
    (index,) = choice
    references = [truth[0]]
    for margin in (-TIE_MARGIN, TIE_MARGIN):
        nudged = list(doubles)
        nudged[index] = (doubles[index] + margin).clamp(0.0, 1.0)
        references.append(_torch_outputs(reference.module, tuple(nudged))[0])
    ours, ties = resolve_ties(actual[0].astype(np.float64), references)
    theirs, torch_ties = resolve_ties(expected[0].astype(np.float64), references)
    comparison = compare(expected, actual, [ours], names, torch_reference=[theirs])
    comparison.figures["ties"] = ties + torch_ties
    return comparison, expected


def training_data(config: dict[str, Any]) -> Path | None:
    r"""The folder of the run's dataset; ``None`` where it is no longer where the run was
    trained, or is another build of it."""
    dataset = config.get("dataset", {})
    folder = dataset.get("folder")
    if folder is None or not (Path(folder) / "manifest.json").is_file():
        return None
    if sha256_file(Path(folder) / "manifest.json") != dataset.get("manifest_sha256"):
        return None
    return Path(folder)


def condition_range(folder: Path | None, image: bool) -> dict[str, Any] | None:
    r"""The range of the training conditions of dataset ``folder``
    (:mod:`zoo.runtime.condition_range`), read shard by shard; ``None`` without a folder."""
    if folder is None:
        return None
    split = Dataset.open(folder, verify=False).split("train")
    try:
        batches = (batch["condition"] for batch in split.batches())
        return ConditionRange.from_batches(batches, image).to_json()
    finally:
        split.close()


def _export_graph(
    model: DensityModel,
    spec: GraphSpec,
    reference: GraphSpec,
    folder: Path,
    entry: dict[str, Any],
) -> dict[str, Any]:
    r"""Exports, checks and writes the test data of one graph; returns its manifest entry.

    Raises:
        ParityError: onnxruntime does not reproduce the torch model on some probe.
    """
    path = folder / f"{spec.name}.onnx"
    export_graph(spec, _example(model, spec), path, graph_metadata(entry, spec.name))
    session = _session(path)
    results = {}
    for probe, (batch, out_of_bounds) in PROBES.items():
        inputs = probe_inputs(model, spec, batch, out_of_bounds)
        results[probe], _ = _probe(spec, reference, session, inputs)
    # Residuals beyond the bounds but conditions like the data's: test data that any runtime
    # reproduces to a few float32 steps, with the -inf rows of a bounded family.
    inputs = probe_inputs(model, spec, TEST_ROWS, out_of_bounds=True, seed=7, far=False)
    results["test-data"], expected = _probe(spec, reference, session, inputs)
    parity = summarise(results)
    if not parity["ok"]:
        raise ParityError(
            f"{spec.name}.onnx does not reproduce the torch model ({parity['problem']})"
        )
    write_test_data(
        folder / spec.name,
        [(t.name, x.numpy()) for t, x in zip(spec.inputs, inputs, strict=True)],
        [(t.name, x) for t, x in zip(spec.outputs, expected, strict=True)],
    )
    return graph_entry(
        spec,
        sha256_file(path),
        path.stat().st_size,
        f"{spec.name}/{TEST_DATA}",
        parity,
    )


def _share(folder: Path, graphs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    r"""Stores the graphs' weights once (:func:`~zoo.export.weights.share_weights`), updates
    each graph's sha256, size and initializer table, and checks that every rewritten graph
    gives onnxruntime's outputs of its test data bit for bit; returns the manifest's
    ``weights`` entry.

    Raises:
        ParityError: A rewritten graph computes anything else than before.
    """
    inputs = {
        name: read_test_data(folder / graph["test_data"])[0] for name, graph in graphs.items()
    }
    before = {
        name: _session(folder / graph["file"]).run(None, inputs[name])
        for name, graph in graphs.items()
    }
    weights = share_weights(folder, [graph["file"] for graph in graphs.values()])
    tables = weights.pop("graphs")
    for name, graph in graphs.items():
        path = folder / graph["file"]
        graph.update(sha256=sha256_file(path), bytes=path.stat().st_size)
        graph["initializers"] = tables[graph["file"]]
        after = _session(path).run(None, inputs[name])
        if not all(
            np.array_equal(a, b, equal_nan=True) for a, b in zip(after, before[name], strict=True)
        ):
            raise ParityError(f"{name}.onnx changed when its weights moved to {WEIGHTS}")
    return weights


def export_run(run: Path, out: Path | None = None) -> ExportResult:
    r"""Exports a trained run folder to ONNX graphs and a manifest.

    Arguments:
        run: A run folder written by ``zoo train``.
        out: The export folder; defaults to ``export/<model-id>``. An earlier export there is
            replaced.

    Returns:
        The export folder and its manifest.

    Where the run's dataset is still in place, the manifest records the range of the
    training conditions (:func:`condition_range`), for the runtime to flag conditions beyond
    it, and the export gains the unfamiliarity score fitted to them
    (:mod:`zoo.export.unfamiliarity`), except for the fixed Gaussian, whose density does not
    depend on its condition.

    Raises:
        InputError: ``run`` is not a trained run folder, or ``out`` exists and is not an
            export folder.
        ParityError: A graph does not reproduce the torch model; nothing is written.
    """
    run = Path(run)
    config = load_config(run)
    model = load_model(run)
    out = Path(out) if out is not None else Path("export") / config["model_id"]
    entry = model_entry(model, config, run, out, sha256_file(run / MODEL), OPSET)
    data = training_data(config)
    entry["condition_range"] = condition_range(data, model.spec.is_image)
    # The float64 twin is the reference that parity judges both float32 evaluations by.
    references = {spec.name: spec for spec in graph_specs(copy.deepcopy(model).double())}
    # The claim sits beside the folder, which is replaced whole and is a hub repository.
    with claim(out.parent, "zoo export", name=f"{CLAIM}-{out.name}"):
        return _export(model, data, out, entry, references)


def feature_widths(model: DensityModel) -> list[int]:
    r"""The widths of the features ``encode`` gives side by side: each member's for an
    ensemble, else the model's."""
    members = getattr(model, "members", None)
    return [member.features for member in members] if members else [model.features]


def _export(
    model: DensityModel,
    data: Path | None,
    out: Path,
    entry: dict[str, Any],
    references: dict[str, GraphSpec],
) -> ExportResult:
    partial = _prepare(out)
    try:
        graphs = {
            spec.name: _export_graph(model, spec, references[spec.name], partial, entry)
            for spec in graph_specs(model)
        }
        # A density that ignores its condition has no condition to judge.
        entry["unfamiliarity"] = None
        if data is not None and model.family != "fixed-gaussian":
            score_graphs, entry["unfamiliarity"] = export_score(
                partial, entry, feature_widths(model), data
            )
            graphs.update(score_graphs)
        manifest = {**entry, "weights": _share(partial, graphs), "graphs": graphs}
        write_json(partial / MANIFEST, manifest)
        _install(partial, out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return ExportResult(out, manifest)
