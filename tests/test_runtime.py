"""The torch-free runtime: every family against torch, sampling from numpy noise, bad input."""

import hashlib
import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from export_cases import CASES, exports, rewrite_manifest
from scipy import stats

from zoo.core.run_folder import exported_run
from zoo.data import Dataset
from zoo.errors import ChecksumError, InputError
from zoo.export.wrappers import PARAMS
from zoo.runtime import (
    DensityModel,
    OutOfRangeError,
    OutOfRangeWarning,
    check_manifest,
    timings,
)
from zoo.runtime.condition_range import MARGIN
from zoo.training.checkpoint import load_model


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _pair(built, case):
    r"""The runtime model, the torch model and held-out test rows of a case."""
    folders, exported = built
    runtime = DensityModel.load(exported[case].folder)
    network = load_model(exported_run(exported[case].folder, exported[case].manifest))
    test = Dataset.open(folders[CASES[case][0]]).split("test").load()
    x, eps = test["condition"][:40], test["residual"][:40].copy()
    eps[::5] = 4.5  # beyond the bounds [-4, 4]: -inf for the discretized family
    eps[1::5] = 4.0  # on the bound: inside
    return runtime, network, x, eps


def _close(got, want):
    want = np.asarray(want)
    assert got.shape == want.shape and got.dtype == np.float32
    finite = np.isfinite(want)
    np.testing.assert_array_equal(got[~finite], want[~finite])
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-5, atol=1e-4)


def _set_rows(network, x, eps):
    r"""log_prob of condition x[5 i] with residuals eps[5 i : 5 i + 5], as (8, 5)."""
    with torch.no_grad():
        x = torch.from_numpy(x[::5]).repeat_interleave(5, 0)
        return network.log_prob(x, torch.from_numpy(eps)).numpy().reshape(8, 5)


@pytest.mark.parametrize("case", list(CASES))
def test_log_densities_equal_torch(built, case):
    runtime, network, x, eps = _pair(built, case)
    with torch.no_grad():
        want = network.log_prob(torch.from_numpy(x), torch.from_numpy(eps)).numpy()
        grid = network.grid_log_prob(torch.from_numpy(x[:6]), torch.from_numpy(eps)).numpy()
    _close(runtime.log_prob(x, eps), want)
    _close(runtime.grid_log_prob(x[:6], eps), grid)
    # Each of 8 conditions its own 5 residuals: the rows of log_prob, regrouped.
    sets = _set_rows(network, x, eps)
    _close(runtime.set_log_prob(x[::5], eps.reshape(8, 5, -1)), sets)
    _close(runtime.encoded_set_log_prob(runtime.encode(x[::5]), eps.reshape(8, 5, -1)), sets)
    # Lists and float64 are coerced to float32.
    _close(runtime.log_prob(x.astype(np.float64).tolist(), eps.astype(np.float64)), want)
    if CASES[case][1] == "discretized":
        assert np.isneginf(want[::5]).all() and np.isfinite(want[1::5]).all()


@pytest.mark.parametrize("case", list(CASES))
def test_family_outputs_equal_torch(built, case):
    runtime, network, x, _ = _pair(built, case)
    tx = torch.from_numpy(x)
    if "params" in runtime.graphs:
        with torch.no_grad():
            want = network.params(tx)
        got = runtime.params(x)
        assert list(got) == list(PARAMS["sged" if CASES[case][1] == "sged-mixture" else "ldl"])
        for name, value in got.items():
            _close(value, want[name].numpy())
        total = got["weight"].sum(-1) + got["background"]
        np.testing.assert_allclose(total, 1, atol=1e-5)
    if "bin_probs" in runtime.graphs:
        with torch.no_grad():
            want = network.bin_probs(tx).numpy()
        got = runtime.bin_probs(x)
        _close(got, want)
        np.testing.assert_allclose(got.reshape(len(x), -1).sum(-1), 1, atol=1e-5)
    assert ("params" in runtime.graphs) == hasattr(network, "params")


NOISE_SAMPLED = [case for case, (_, family, _) in CASES.items() if family != "sged-mixture"]


@pytest.mark.parametrize("case", NOISE_SAMPLED)
def test_runtime_samples_equal_torch_samples_given_the_same_noise(built, case):
    runtime, network, x, _ = _pair(built, case)
    noise = runtime.noise(len(x), 7, seed=3)
    with torch.no_grad():
        want = network.sample_from_noise(torch.from_numpy(x), *map(torch.from_numpy, noise))
    _close(runtime.sample_from_noise(x, *noise), want.numpy())
    # The noise has the shapes and dtypes of the torch model's own.
    for ours, theirs in zip(noise, network.noise(len(x), 7), strict=True):
        assert ours.shape == tuple(theirs.shape) and ours.dtype == np.float32
    samples = runtime.sample(x, 5, seed=11)
    assert samples.shape == (len(x), 5, runtime.K) and np.isfinite(samples).all()
    np.testing.assert_array_equal(samples, runtime.sample(x, 5, seed=11))
    assert not np.array_equal(samples, runtime.sample(x, 5, seed=12))
    rng = np.random.default_rng(11)
    np.testing.assert_array_equal(samples, runtime.sample(x, 5, seed=rng))


def test_sged_mixture_samples_from_params_like_torch(built):
    # No sample graph: numpy draws from params.onnx, which must agree with the torch sampler in
    # distribution, be seeded like every runtime sampler, and take no noise.
    runtime, network, x, _ = _pair(built, "sged-mixture")
    assert "sample" not in runtime.graphs and runtime.can_sample
    x = x[:2]
    ours = runtime.sample(x, 4000, seed=0)
    assert ours.shape == (2, 4000, 2) and ours.dtype == np.float32
    np.testing.assert_array_equal(ours, runtime.sample(x, 4000, seed=0))
    theirs = network.sample(torch.from_numpy(x), 4000, torch.Generator().manual_seed(0)).numpy()
    for row in range(2):
        for axis in range(2):
            assert stats.ks_2samp(ours[row, :, axis], theirs[row, :, axis]).pvalue > 1e-3
        # A direction mixing both axes, which per-axis tests would miss.
        mixed = ours[row].sum(-1), theirs[row].sum(-1)
        assert stats.ks_2samp(*mixed).pvalue > 1e-3
    with pytest.raises(InputError, match="no sample graph to take noise"):
        runtime.noise(2, 3)
    with pytest.raises(InputError, match="n must be a positive integer"):
        runtime.sample(x, 0)


def test_noise_distributions(built):
    runtime = DensityModel.load(built[1]["gmm"].folder)
    u, z, v = runtime.noise(200, 100, seed=0)
    assert u.shape == (200, 100) and z.shape == v.shape == (200, 100, 2)
    assert 0 <= u.min() and u.max() < 1 and 0 <= v.min() and v.max() < 1
    assert abs(u.mean() - 0.5) < 0.01 and abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01


def test_samples_follow_the_density(built):
    # Samples of the one-dimensional spline flow, histogrammed, against its log density.
    folders, exported = built
    runtime = DensityModel.load(exported["flow-k1"].folder)
    x = Dataset.open(folders["k1"]).split("test").load()["condition"][:1]
    samples = runtime.sample(x, 40_000, seed=0)[0, :, 0]
    edges = np.linspace(-4, 4, 41)
    counts, _ = np.histogram(samples, edges)
    centres = (edges[1:] + edges[:-1]) / 2
    density = np.exp(runtime.grid_log_prob(x, centres[:, None]))[0]
    expected = density * np.diff(edges) * len(samples)
    significant = expected > 100
    assert np.all(np.abs(counts - expected)[significant] < 6 * np.sqrt(expected[significant]))


BLOCKED = """
import sys

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "onnx", "onnxscript", "safetensors"}:
            raise ImportError(f"{name} is blocked")

sys.meta_path.insert(0, Block())
import numpy as np
import zoo
import zoo.runtime

model = zoo.runtime.DensityModel.load(sys.argv[1])
x = np.zeros((3, *model.condition_shape), np.float32)
eps = np.zeros((3, model.K), np.float32)
print(model.log_prob(x, eps).shape, model.sample(x, 4, seed=0).shape)
from zoo.export.bench import bench

print(bench(sys.argv[1], seconds=0.001)["torch_skipped"])
heavy = sorted(k for k in sys.modules if k.split(".")[0] in {"torch", "onnx"})
print("heavy:", heavy)
"""


def test_the_runtime_and_bench_need_neither_torch_nor_onnx(built):
    folder = built[1]["gmm"].folder
    result = subprocess.run(
        [sys.executable, "-c", BLOCKED, str(folder)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        "(3,) (3, 4, 2)",
        "torch is not installed",
        "heavy: []",
    ]


def _one_line(error):
    assert "\n" not in str(error)
    return str(error)


def test_bad_inputs_are_one_clear_error(built):
    runtime, _, x, eps = _pair(built, "gmm")
    nan = x.copy()
    nan[3, 0] = np.nan
    infinite = eps.copy()
    infinite[0, 1] = np.inf
    for call, message in [
        (
            lambda: runtime.log_prob(x[:, 0], eps),
            r"condition must have shape \(B, 1\), got \(40,\)",
        ),
        (lambda: runtime.log_prob(np.zeros((4, 3)), eps[:4]), r"shape \(B, 1\), got \(4, 3\)"),
        (lambda: runtime.log_prob(x, np.zeros((40, 3))), r"residual must have shape \(B, 2\)"),
        (lambda: runtime.log_prob(x, eps[:10]), "40 conditions but 10 residuals"),
        (lambda: runtime.log_prob(nan, eps), "condition holds NaN or infinite values"),
        (lambda: runtime.log_prob(x, infinite), "residual holds NaN or infinite values"),
        (lambda: runtime.log_prob([["a"]], eps[:1]), "condition must be an array of numbers"),
        (lambda: runtime.log_prob(x[:0], eps[:0]), "condition is empty"),
        (lambda: runtime.grid_log_prob(x, eps[:, :1]), r"residual must have shape \(B, 2\)"),
        (
            lambda: runtime.set_log_prob(x, eps),
            r"residual must have shape \(40, G, 2\), G ≥ 1 residuals .*; got \(40, 2\)",
        ),
        (lambda: runtime.set_log_prob(x[:4], eps[:8].reshape(2, 4, 2)), r"got \(2, 4, 2\)"),
        (lambda: runtime.set_log_prob(x[:2], np.zeros((2, 0, 2))), r"got \(2, 0, 2\)"),
        (
            lambda: runtime.set_log_prob(x[:1], infinite[None, :3]),
            "residual holds NaN or infinite values",
        ),
        (
            lambda: runtime.encoded_set_log_prob(x[:2, :1], eps[:4].reshape(2, 2, 2)),
            r"features must have shape \(B, 16\), got \(2, 1\)",
        ),
        (
            lambda: runtime.encoded_set_log_prob(runtime.encode(x[:2]), eps[:4]),
            r"residual must have shape \(2, G, 2\)",
        ),
        (lambda: runtime.sample(x, 0), "n must be a positive integer"),
        (lambda: runtime.sample(x, 2.5), "n must be a positive integer"),
        (lambda: runtime.sample_from_noise(x, *runtime.noise(40, 3)[:2]), "takes 3 noise"),
        (lambda: runtime.sample_from_noise(x, *runtime.noise(39, 3)), r"u must have shape \(40,"),
        (lambda: runtime.bin_probs(x), "the gmm family has no bin_probs"),
    ]:
        with pytest.raises(InputError, match=message) as error:
            call()
        _one_line(error.value)
    flow = DensityModel.load(built[1]["flow"].folder)
    with pytest.raises(InputError, match="the flow family has no params"):
        flow.params(x)
    with pytest.raises(InputError, match="threads must be a positive integer"):
        DensityModel.load(built[1]["flow"].folder, threads=0)


def _copy(built, tmp_path, case="gmm"):
    folder = tmp_path / case
    shutil.copytree(built[1][case].folder, folder)
    return folder


def test_bad_export_folders_are_refused(built, tmp_path):
    folder = _copy(built, tmp_path)
    (folder / "sample.onnx").unlink()
    with pytest.raises(InputError, match="sample.onnx is missing"):
        DensityModel.load(folder)

    folder = _copy(built, tmp_path / "checksum")
    graph = folder / "params.onnx"
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0xFF
    graph.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="params.onnx does not match the sha256"):
        DensityModel.load(folder)

    folder = _copy(built, tmp_path / "weights")
    weights = folder / "weights.bin"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="weights.bin does not match the sha256"):
        DensityModel.load(folder)
    weights.unlink()
    with pytest.raises(InputError, match="weights.bin is missing"):
        DensityModel.load(folder)

    # A graph moved in place of another, with a manifest edited to match: its own metadata
    # says what it is.
    folder = _copy(built, tmp_path / "swapped")
    shutil.copy(folder / "log_prob.onnx", folder / "params.onnx")
    digest = hashlib.sha256((folder / "params.onnx").read_bytes()).hexdigest()
    rewrite_manifest(folder, lambda m: m["graphs"]["params"].update(sha256=digest))
    with pytest.raises(InputError, match="params.onnx is not the params graph"):
        DensityModel.load(folder)

    folder = _copy(built, tmp_path / "garbage")
    (folder / "params.onnx").write_bytes(b"not a graph")
    digest = hashlib.sha256(b"not a graph").hexdigest()
    rewrite_manifest(folder, lambda m: m["graphs"]["params"].update(sha256=digest))
    with pytest.raises(InputError, match="onnxruntime cannot load") as error:
        DensityModel.load(folder)
    _one_line(error.value)

    run_folder = exported_run(built[1]["gmm"].folder, built[1]["gmm"].manifest)
    with pytest.raises(InputError, match="not an export folder \\(no manifest.json\\)"):
        DensityModel.load(run_folder)
    with pytest.raises(InputError, match="not a directory"):
        DensityModel.load(folder / "log_prob.onnx")
    (folder / "manifest.json").write_text("{ not json")
    with pytest.raises(InputError, match="cannot read"):
        DensityModel.load(folder)


def _graph(manifest, name, **change):
    return {
        **manifest,
        "graphs": {**manifest["graphs"], name: {**manifest["graphs"][name], **change}},
    }


def test_manifest_schema(built):
    manifest = built[1]["discretized"].manifest
    check_manifest(manifest)
    graph = manifest["graphs"]["log_prob"]
    assert graph["inputs"] == [
        {"name": "condition", "shape": ["batch", 1], "dtype": "float32"},
        {"name": "residual", "shape": ["batch", 2], "dtype": "float32"},
    ]
    assert graph["outputs"] == [{"name": "log_prob", "shape": ["batch"], "dtype": "float32"}]
    assert manifest["graphs"]["grid_log_prob"]["inputs"][1]["shape"] == ["grid", 2]
    assert manifest["graphs"]["bin_probs"]["outputs"][0]["shape"] == ["batch", 16, 16]
    assert manifest["graphs"]["sample"]["noise"] == [
        {"name": "u", "distribution": "uniform", "shape": ["batch", "samples"]},
        {"name": "v", "distribution": "uniform", "shape": ["batch", "samples", 2]},
    ]
    assert manifest["bounds"] == {"lower": [-4.0, -4.0], "upper": [4.0, 4.0]}
    assert DensityModel.load(built[1]["discretized"].folder).support == "bounds"
    assert manifest["hyperparameters"]["bins"] == 16
    assert manifest["dataset"]["identifier"] == "tiny-k2@1.0.0"
    assert set(manifest["producer"]) >= {"aleatoric-zoo", "torch", "onnx", "onnxruntime"}
    weights = manifest["weights"]
    beyond = {**weights["tensors"][0], "offset": weights["bytes"]}
    for broken, message in [
        ([], "not a JSON object"),
        ({**manifest, "format": "other/1"}, "format 'other/1'"),
        ({k: v for k, v in manifest.items() if k != "K"}, "no K"),
        ({**manifest, "condition_shape": [0]}, "condition_shape"),
        ({**manifest, "bounds": {"lower": [0.0], "upper": [1.0]}}, "bounds"),
        ({**manifest, "graphs": {}}, "no log_prob graph"),
        (
            {**manifest, "graphs": {**manifest["graphs"], "log_prob": {"file": "x.onnx"}}},
            "graph 'log_prob' needs",
        ),
        (_graph(manifest, "log_prob", file="../../elsewhere.onnx"), "not an .onnx file of"),
        (_graph(manifest, "sample", noise=[{"name": "u"}]), "neither uniform nor normal"),
        ({**manifest, "condition_range": {"image": False}}, "condition_range is not a range"),
        ({k: v for k, v in manifest.items() if k != "weights"}, "weights need file"),
        ({**manifest, "weights": {**weights, "file": "../w.bin"}}, "is not a file of the folder"),
        ({**manifest, "weights": {**weights, "tensors": [beyond]}}, "does not lie in weights.bin"),
        (_graph(manifest, "log_prob", initializers={"w": 99}), "no table of its initializers"),
        ({**manifest, "format": "aleatoric-zoo/export/1", "weights": None}, None),
    ]:
        if message is None:
            check_manifest(broken)  # format 1: every graph holds its own weights
            continue
        with pytest.raises(InputError, match=message):
            check_manifest(broken)


def test_timings_helper():
    times = timings(lambda: None, seconds=0.0, warmup=1)
    assert len(times) >= 3 and (times >= 0).all()
    assert len(timings(lambda: None, seconds=10.0, repeats=5)) == 5


def _no_warning(call, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return call(*args)


def test_conditions_outside_the_training_data_are_flagged(built):
    folders, exported = built
    folder = exported["gmm"].folder
    model = DensityModel.load(folder)
    data = Dataset.open(folders["k2"])
    assert model.manifest["condition_range"]["rows"] == len(data.split("train"))
    test = data.split("test").load()
    x, eps = test["condition"], test["residual"]
    # Held-out conditions of the training distribution are not flagged; far ones are, once.
    assert (model.out_of_range(x) <= MARGIN).all()
    _no_warning(model.log_prob, x, eps)
    far = np.array([[1e30], [x[0, 0]]], np.float32)
    with pytest.warns(OutOfRangeWarning, match="1 of 2 conditions lie outside the training"):
        model.log_prob(far, eps[:2])
    _no_warning(model.params, far)
    assert model.out_of_range(far)[0] > 1e20 and model.out_of_range(far)[1] == 0

    strict = DensityModel.load(folder, out_of_range="raise")
    for call, args in [(strict.log_prob, (far, eps[:2])), (strict.sample, (far, 3)),
                       (strict.encode, (far,))]:  # fmt: skip
        with pytest.raises(OutOfRangeError, match="outside the training data") as error:
            call(*args)
        _one_line(error.value)
    _no_warning(strict.log_prob, x, eps)
    quiet = DensityModel.load(folder, out_of_range="ignore")
    _no_warning(quiet.log_prob, far, eps[:2])
    with pytest.raises(InputError, match="out_of_range must be one of warn, raise, ignore"):
        DensityModel.load(folder, out_of_range="loud")

    # An image model: the same images at 255 times their scale are far outside, but for the
    # few whose pixels are all near zero.
    image = DensityModel.load(exported["gmm-image"].folder)
    surfaces = Dataset.open(folders["image"]).split("test").load()["condition"]
    assert (image.out_of_range(surfaces) <= MARGIN).all()
    assert (image.out_of_range(surfaces * 255) > MARGIN).mean() >= 0.9


@pytest.mark.slow
def test_an_export_without_its_dataset_records_no_range(built, tmp_path, capsys):
    from zoo.cli import run

    run_folder = tmp_path / "run"
    shutil.copytree(
        exported_run(built[1]["fixed-gaussian"].folder, built[1]["fixed-gaussian"].manifest),
        run_folder,
    )
    config = json.loads((run_folder / "config.json").read_text())
    config["dataset"]["folder"] = str(tmp_path / "moved")
    (run_folder / "config.json").write_text(json.dumps(config))
    assert run(["export", str(run_folder), "--onnx", "--out", str(tmp_path / "export")]) == 0
    assert "tiny-k2@1.0.0 is not where the run was trained" in capsys.readouterr().out
    model = DensityModel.load(tmp_path / "export")
    assert model.manifest["condition_range"] is None
    _no_warning(model.log_prob, np.full((1, 1), 1e30, np.float32), np.zeros((1, 2), np.float32))
    with pytest.raises(InputError, match="records no range of its training conditions"):
        model.out_of_range(np.zeros((1, 1), np.float32))
