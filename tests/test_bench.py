"""zoo bench: the table's rows, the TRN frame, the targets, the torch column and the CLI."""

import itertools
import json
import shutil

import pytest
import torch
from export_cases import exports
from rich.console import Console

from zoo.cli import run
from zoo.core.run_folder import exported_run
from zoo.export.bench import (
    FRAME_SAMPLES,
    FRAME_SURFACES,
    IDENTITY_GRAPH,
    ROUNDS,
    _interleaved,
    bench,
    bench_table,
    thread_sweep,
    thread_table,
)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return exports(tmp_path_factory)[1]


def _text(results):
    console = Console(width=200, record=True)
    console.print(bench_table(results))
    return console.export_text()


def test_every_graph_both_engines_and_the_targets(exported):
    threads = torch.get_num_threads()
    results = bench(exported["gmm"].folder, seconds=0.01)
    assert torch.get_num_threads() == threads
    assert [row["graph"] for row in results["graphs"]] == [
        "log_prob", "set_log_prob", "encoded_set_log_prob", "sample", "params"
    ]  # fmt: skip
    for row in results["graphs"]:
        one, many = row["batch1"], row["batch1024"]
        assert 0 < one["onnxruntime"]["median_us"] <= one["onnxruntime"]["p90_us"]
        assert 0 < one["bare"]["median_us"] <= one["bare"]["p90_us"]
        want = one["onnxruntime"]["median_us"] - one["bare"]["median_us"]
        assert one["overhead_us"] == pytest.approx(want)
        assert one["torch"]["median_us"] > 0 and one["speedup"] > 0
        assert many["onnxruntime_rows_per_s"] > 0 and many["torch_rows_per_s"] > 0
        assert many["bare_rows_per_s"] > 0
    floor = results["floor"]
    assert floor["bare"]["median_us"] > 0 and floor["bound"]["median_us"] > 0
    assert results["memory"]["loaded_bytes"] > 1e6
    # The tiny dataset is here: the range check runs on its held-out conditions.
    assert results["conditions"].endswith("range check on")
    (frame,) = results["trn_frame"]
    assert frame["operation"] == "grid_log_prob"
    assert frame["surfaces"] == FRAME_SURFACES and frame["evaluations"] == FRAME_SURFACES * 1024
    assert [t["limit"] for t in results["targets"]] == [5.0, 50.0, 3.0, 20.0]
    assert all(isinstance(t["met"], bool) for t in results["targets"])
    assert results["torch"].startswith("torch") and results["torch_skipped"] is None
    check = results["range_check"]
    # Vectorised over the frame's surfaces: far below a check per surface.
    assert 0 < check["batch1_us"] and 0 < check["frame_us"] < 10 * check["batch1_us"]
    text = _text(results)
    for expected in ("log_prob", "params", "TRN grid_log_prob", "batch-1 log_prob median",
                     "range check", "floor, an identity graph", "resident memory"):  # fmt: skip
        assert expected in text


def test_a_family_sampled_from_its_params_is_timed_sampling(exported):
    results = bench(exported["sged-mixture"].folder, seconds=0.01, memory=False)
    rows = {row["graph"]: row for row in results["graphs"]}
    assert list(rows) == ["log_prob", "set_log_prob", "encoded_set_log_prob", "sample", "params"]
    sample = rows["sample"]["batch1"]
    assert sample["onnxruntime"]["median_us"] > 0 and sample["torch"]["median_us"] > 0
    # Sampled in numpy from the params graph: there is no one bare run to compare with.
    assert sample["bare"] is None and sample["overhead_us"] is None
    assert isinstance(results["targets"][0]["met"], bool)


def test_engines_are_timed_in_alternating_rounds():
    order = []
    ours, bare, none, theirs = _interleaved(
        [lambda: order.append("runtime"), lambda: order.append("bare"), None,
         lambda: order.append("torch")], 0.0, warmup=1,
    )  # fmt: skip
    engines = [engine for engine, _ in itertools.groupby(order)]
    assert engines == ["runtime", "bare", "torch"] * ROUNDS
    assert len(ours) == len(bare) == len(theirs) == 3 * ROUNDS and none is None


def test_the_floors_graph_is_the_identity_onnx_builds():
    onnx = pytest.importorskip("onnx")
    value = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, ["batch", 2])
    out = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, ["batch", 2])
    node = onnx.helper.make_node("Identity", ["x"], ["y"])
    graph = onnx.helper.make_graph([node], "identity", [value], [out])
    model = onnx.helper.make_model(
        graph, opset_imports=[onnx.helper.make_opsetid("", 18)], ir_version=8
    )
    assert model.SerializeToString() == IDENTITY_GRAPH


def test_thread_sweep_counts_every_threads_calls(exported):
    results = thread_sweep(exported["gmm"].folder, threads=(1, 2), seconds=0.05, batches=(1,))
    assert [(row["batch"], row["threads"]) for row in results["rows"]] == [(1, 1), (1, 2)]
    assert all(row["calls"] > 0 and row["rows_per_s"] > 0 for row in results["rows"])
    console = Console(width=120, record=True)
    console.print(thread_table(results))
    assert "one model shared by threads" in console.export_text()


def test_flow_frame_samples_and_image_frame_uses_the_image(exported):
    results = bench(exported["flow"].folder, seconds=0.01, torch_eager=False, memory=False)
    frames = {f["operation"]: f for f in results["trn_frame"]}
    assert frames["sample"]["evaluations"] == FRAME_SURFACES * FRAME_SAMPLES
    assert results["targets"][3]["target"] == "TRN frame, sample (ms)"
    assert results["targets"][2]["met"] is None and "not asked for" in results["torch_skipped"]
    results = bench(exported["gmm-image"].folder, seconds=0.01, torch_eager=False, memory=False)
    assert results["trn_frame"][0]["evaluations"] == FRAME_SURFACES * 8 * 8
    # Image conditions: the batch-1 latency target is for vector conditions only.
    assert results["targets"][1]["met"] is None


def test_a_bench_without_frames_times_the_graphs_alone(exported):
    results = bench(
        exported["flow"].folder, seconds=0.01, torch_eager=False, memory=False, frames=False
    )
    assert results["trn_frame"] == []
    assert {"log_prob", "sample"} <= {row["graph"] for row in results["graphs"]}
    frame = results["targets"][3]
    assert frame["target"] == "TRN frame, sample (ms)"
    assert frame["value"] is None and frame["met"] is None
    assert "TRN frame, sample (ms): — (≤ 20: n/a)" in _text(results)


def test_torch_column_is_skipped_without_the_run(exported, tmp_path):
    folder = tmp_path / "moved"
    shutil.copytree(exported["discretized"].folder, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["run"]["folder"] = str(tmp_path / "gone")
    (folder / "manifest.json").write_text(json.dumps(manifest))
    results = bench(folder, seconds=0.01, memory=False)
    assert "is not here" in results["torch_skipped"] and results["torch"] is None
    assert all(row["batch1"]["torch"] is None for row in results["graphs"])
    assert "torch column skipped" in _text(results)
    manifest["run"]["folder"] = str(
        exported_run(exported["discretized"].folder, exported["discretized"].manifest)
    )
    manifest["run"]["model_sha256"] = "0" * 64
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert "changed since the export" in bench(folder, seconds=0.01, memory=False)["torch_skipped"]


def test_cli_writes_json_and_refuses_bad_input(exported, tmp_path, capsys):
    folder = tmp_path / "export" / "fixed"
    shutil.copytree(exported["fixed-gaussian"].folder, folder)
    # A copied export's manifest names its run relative to the original folder.
    shutil.copytree(
        exported_run(exported["fixed-gaussian"].folder, exported["fixed-gaussian"].manifest),
        exported_run(folder, exported["fixed-gaussian"].manifest),
    )
    assert run(["bench", str(folder), "--seconds", "0.01", "--no-torch", "--threads-sweep"]) == 0
    out = capsys.readouterr().out
    assert "TRN" in out and "× one thread" in out
    assert json.loads((folder / "bench.json").read_text())["family"] == "fixed-gaussian"
    path = tmp_path / "results.json"
    assert run(["bench", str(folder), "--seconds", "0.01", "--json", str(path)]) == 0
    assert json.loads(path.read_text())["graphs"][0]["batch1"]["torch"] is not None
    for argv, message in [
        (["bench", str(tmp_path / "nothing")], "not an export folder"),
        (["bench", str(folder), "--threads", "0"], "threads must be a positive integer"),
    ]:
        capsys.readouterr()
        assert run(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and message in err
