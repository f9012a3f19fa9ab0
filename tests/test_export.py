"""Export: every family's graphs, manifest, metadata, parity and test data; failures."""

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from export_cases import CASES, GRAPHS, exports

import zoo
from zoo.cli import run
from zoo.core.run_folder import exported_run
from zoo.errors import InputError
from zoo.export import ParityError, export_run
from zoo.export import exporter as exporting
from zoo.export.parity import TOLERANCE, resolve_ties
from zoo.export.rewrite import expand_two_sided_broadcasts
from zoo.export.test_data import read_test_data
from zoo.runtime import check_manifest


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return exports(tmp_path_factory)[1]


@pytest.mark.parametrize("case", list(CASES))
def test_graphs_manifest_and_metadata(exported, case):
    result = exported[case]
    manifest = json.loads((result.folder / "manifest.json").read_text())
    check_manifest(manifest)
    assert manifest == json.loads(json.dumps(result.manifest))
    family = CASES[case][1]
    assert manifest["family"] == family and set(manifest["graphs"]) == GRAPHS[family]
    assert manifest["opset"] >= 18 and manifest["run"]["model_sha256"]
    assert manifest["support"] == ("bounds" if family == "discretized" else "real")
    # The graphs, one weights file, the manifest and the test data: nothing else.
    files = {p.name for p in result.folder.iterdir()}
    graphs = {*GRAPHS[family], *(f"{g}.onnx" for g in GRAPHS[family])}
    assert files == {"manifest.json", "weights.bin", *graphs}
    assert manifest["format"] == "aleatoric-zoo/export/3"
    # No folder of the exporting machine: the run is named relative to the export, and the
    # exporter's stack traces of the source files are gone from the graphs.
    assert not Path(manifest["run"]["folder"]).is_absolute()
    assert (result.folder / manifest["run"]["folder"] / "config.json").is_file()
    machine = [str(Path(zoo.__file__).parent.parent).encode(), str(result.folder.parent).encode()]
    for name, entry in manifest["graphs"].items():
        path = result.folder / entry["file"]
        assert not any(folder in path.read_bytes() for folder in machine)
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
        model = onnx.load(str(path))
        onnx.checker.check_model(model, full_check=True)
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 18
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["graph"] == name and meta["family"] == family
        assert meta["model_id"] == manifest["model_id"] and int(meta["K"]) == manifest["K"]
        inputs = [i.name for i in model.graph.input]
        assert inputs == [i["name"] for i in entry["inputs"]]
        # The batch axis is dynamic, named as in the manifest.
        first = model.graph.input[0].type.tensor_type.shape.dim[0]
        assert first.dim_param == "batch" and not first.HasField("dim_value")


@pytest.mark.parametrize("case", list(CASES))
def test_the_weights_are_stored_once_for_every_graph(exported, case):
    result = exported[case]
    weights = result.manifest["weights"]
    blob = (result.folder / "weights.bin").read_bytes()
    assert hashlib.sha256(blob).hexdigest() == weights["sha256"] and len(blob) == weights["bytes"]
    # Each distinct tensor once, at aligned offsets.
    stored = {(t["offset"], t["length"]) for t in weights["tensors"]}
    contents = [blob[offset : offset + length] for offset, length in stored]
    assert len(set(contents)) == len(contents)
    assert all(offset % 64 == 0 for offset, _ in stored)
    used = set()
    for name, entry in result.manifest["graphs"].items():
        path = result.folder / entry["file"]
        graph = onnx.load(str(path), load_external_data=False)
        external = {t.name for t in graph.graph.initializer if t.data_location == 1}
        assert external == set(entry["initializers"]), name
        # Only small tensors stay inside a graph.
        assert all(len(t.raw_data) < 1024 for t in graph.graph.initializer if t.data_location != 1)
        used |= set(entry["initializers"].values())
        # Any ONNX runtime loads the graph from its folder and gives its test data.
        inputs, outputs = read_test_data(result.folder / entry["test_data"])
        got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, inputs)
        for have, want in zip(got, outputs.values(), strict=True):
            finite = np.isfinite(want)
            np.testing.assert_allclose(have[finite], want[finite], rtol=1e-4, atol=1e-4)
    assert used == set(range(len(weights["tensors"])))


@pytest.mark.parametrize("case", list(CASES))
def test_parity_was_measured_and_holds(exported, case):
    for name, entry in exported[case].manifest["graphs"].items():
        parity = entry["parity"]
        assert parity["ok"], (name, parity)
        # The score's graphs are judged against numpy on validation rows and rows far away.
        score = name in ("unfamiliarity", "encoded_unfamiliarity")
        assert set(parity["probes"]) == (
            {"val-1", "val-1000", "far-1000"}
            if score
            else {"random-1", "random-1000", "out-of-bounds-1", "out-of-bounds-1000", "test-data"}
        )
        # Tiny models are well conditioned: the plain float32 difference is small too.
        assert parity["max_abs_diff_below_10"] <= TOLERANCE, (name, parity)


def test_bounded_family_gives_the_same_minus_inf_rows(exported):
    graphs = exported["discretized"].manifest["graphs"]
    for name in ("log_prob", "grid_log_prob", "set_log_prob", "encoded_set_log_prob"):
        probes = graphs[name]["parity"]["probes"]
        assert probes["out-of-bounds-1000"]["nonfinite"] > 100
        assert probes["random-1000"]["nonfinite"] < probes["out-of-bounds-1000"]["nonfinite"]


@pytest.mark.parametrize("case", list(CASES))
def test_test_data_sets_reproduce(exported, case):
    folder = exported[case].folder
    for name, entry in exported[case].manifest["graphs"].items():
        session = ort.InferenceSession(str(folder / entry["file"]))
        inputs, outputs = read_test_data(folder / entry["test_data"])
        assert list(inputs) == [i["name"] for i in entry["inputs"]]
        assert list(outputs) == [o["name"] for o in entry["outputs"]]
        for got, (key, want) in zip(session.run(None, inputs), outputs.items(), strict=True):
            assert got.shape == want.shape, (name, key)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4, err_msg=f"{name} {key}")
    if CASES[case][1] == "discretized":
        _, outputs = read_test_data(folder / "log_prob" / "test_data_set_0")
        assert np.isneginf(outputs["log_prob"]).any()


class _Shifted(torch.nn.Module):
    def __init__(self, module):
        super().__init__()
        self.module = module

    def forward(self, condition, residual):
        return self.module(condition, residual) + 1e-3


def test_a_graph_that_differs_fails_the_export(exported, tmp_path, monkeypatch):
    original = exporting.export_graph

    def export_wrong(spec, example, path, metadata):
        # Traces log_prob 1e-3 off the wrapper that parity compares it with.
        wrong = dataclasses.replace(spec, module=_Shifted(spec.module))
        return original(wrong, example, path, metadata)

    monkeypatch.setattr(exporting, "export_graph", export_wrong)
    run_folder = exported_run(exported["gaussian"].folder, exported["gaussian"].manifest)
    out = tmp_path / "export"
    with pytest.raises(ParityError, match="log_prob.onnx does not reproduce"):
        export_run(run_folder, out)
    assert not list(tmp_path.iterdir())  # neither the export nor its partial folder
    assert run(["export", str(run_folder), "--onnx", "--out", str(out)]) == 1


class _ShiftedChoice(torch.nn.Module):
    def __init__(self, module):
        super().__init__()
        self.module = module

    def forward(self, condition, u, v):
        return self.module(condition, (u + 0.01) % 1.0, v)


@pytest.mark.slow
def test_a_sampler_that_picks_other_bins_fails_the_export(exported, tmp_path, monkeypatch):
    # A choice uniform 0.01 off moves many draws to other bins: no tie excuses that.
    original = exporting.export_graph

    def export_wrong(spec, example, path, metadata):
        if spec.name == "sample":
            spec = dataclasses.replace(spec, module=_ShiftedChoice(spec.module))
        return original(spec, example, path, metadata)

    monkeypatch.setattr(exporting, "export_graph", export_wrong)
    run_folder = exported_run(exported["discretized"].folder, exported["discretized"].manifest)
    with pytest.raises(ParityError, match="sample.onnx does not reproduce"):
        export_run(run_folder, tmp_path / "export")


def test_ties_are_resolved_draw_by_draw_and_nothing_else():
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(2, 5, 2))
    below, above = reference.copy(), reference.copy()
    below[0, 3] += 0.125  # draw (0, 3) lies on a tie: the nudged uniform picks the next bin
    sample = reference.copy()
    sample[0, 3] = below[0, 3]
    resolved, ties = resolve_ties(sample, [reference, below, above])
    np.testing.assert_array_equal(resolved, sample)
    assert ties == 1
    # A draw off where no nudge moves it is judged against the unnudged reference.
    sample[1, 2] += 0.125
    resolved, ties = resolve_ties(sample, [reference, below, above])
    np.testing.assert_array_equal(resolved[1, 2], reference[1, 2])
    assert ties == 1


@pytest.mark.slow
def test_reexport_replaces_the_folder(exported, tmp_path, capsys):
    run_folder = exported_run(
        exported["fixed-gaussian"].folder, exported["fixed-gaussian"].manifest
    )
    out = tmp_path / "fixed"
    shutil.copytree(exported["fixed-gaussian"].folder, out)
    (out / "stale.txt").write_text("from an earlier export")
    assert run(["export", str(run_folder), "--onnx", "--out", str(out)]) == 0
    assert "grid_log_prob" in capsys.readouterr().out
    assert not (out / "stale.txt").exists() and (out / "manifest.json").exists()


def test_bad_input_is_refused(exported, tmp_path, capsys):
    run_folder = str(
        exported_run(exported["fixed-gaussian"].folder, exported["fixed-gaussian"].manifest)
    )
    with pytest.raises(InputError, match="not a trained run folder"):
        export_run(tmp_path, tmp_path / "x")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not an export folder"):
        export_run(run_folder, foreign)
    assert (foreign / "notes.txt").exists()
    for argv, message in [
        (["export", str(tmp_path / "nothing"), "--onnx"], "not a trained run folder"),
        (["export", run_folder], "--onnx"),
        (["export", run_folder, "--onnx", "--out", str(foreign)], "not an export folder"),
    ]:
        capsys.readouterr()
        assert run(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and message in err


def _graph(a_shape, b_shape):
    helper, TensorProto = onnx.helper, onnx.TensorProto
    inputs = [
        helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)
        for name, shape in (("a", a_shape), ("b", b_shape))
    ]
    output = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    graph = helper.make_graph([helper.make_node("Sub", ["a", "b"], ["y"])], "g", inputs, [output])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def test_two_sided_broadcasts_are_expanded_and_values_unchanged():
    model, count = expand_two_sided_broadcasts(_graph(["grid", 1, 2], ["batch", 1, 3, 2]))
    assert count == 1 and [n.op_type for n in model.graph.node] == ["Shape", "Expand", "Sub"]
    onnx.checker.check_model(model, full_check=True)
    session = ort.InferenceSession(model.SerializeToString())
    rng = np.random.default_rng(0)
    for grid, batch in [(5, 4), (1, 4), (5, 1), (1, 1)]:
        a = rng.normal(size=(grid, 1, 2)).astype(np.float32)
        b = rng.normal(size=(batch, 1, 3, 2)).astype(np.float32)
        np.testing.assert_array_equal(session.run(None, {"a": a, "b": b})[0], a - b)
    _, count = expand_two_sided_broadcasts(_graph(["batch", 3, 2], ["batch", 1, 2]))
    assert count == 0
