"""The unfamiliarity score: the feature mixture against numpy, its graphs against the mixture,
every family's export of it, the runtime's calls, format-2 exports and their upgrade, the card."""

import functools
import json
import math
import re
import shutil
import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from export_cases import CASES, exports, rewrite_manifest
from scipy import stats

from zoo.core.run_folder import exported_run
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.export import unfamiliarity as unf
from zoo.export.exporter import feature_widths
from zoo.export.test_data import read_test_data
from zoo.export.unfamiliarity import (
    MAX_DIMENSIONS,
    FeatureDensity,
    fit_feature_densities,
    manifest_entry,
    score,
    score_graph,
    strided_rows,
)
from zoo.export.upgrade import _widths as upgrade_widths
from zoo.export.upgrade import upgrade_export
from zoo.registry.card import README, replace_unfamiliarity_section, unfamiliarity_section
from zoo.runtime import DensityModel, OutOfRangeError, check_manifest
from zoo.runtime.model import EXPORT_FORMAT
from zoo.training.checkpoint import load_model
from zoo.training.ensemble import make_ensemble

OPSET, IR_VERSION = 18, 9


def _features(rows=600, width=5, seed=0):
    r"""Correlated, shifted and scaled features, as an encoder's might be."""
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(width, width))
    return rng.normal(size=(rows, width)) @ mixing * rng.uniform(0.1, 10, width) + rng.normal(
        0, 5, width
    )


def _session(model):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )


# The mixture, in numpy.


def test_one_component_is_the_gaussian_of_the_standardised_features():
    features = _features()
    (density,) = fit_feature_densities(features, [5], components=1)
    assert isinstance(density, FeatureDensity) and (density.start, density.stop) == (0, 5)
    assert density.means.shape == (1, 5) and density.precision_cholesky.shape == (1, 5, 5)
    np.testing.assert_allclose(density.log_weight, [0.0], atol=1e-12)
    # The Gaussian of the standardised training features, by its own formula.
    shift, scale = features.mean(0), features.std(0)
    z = (features - shift) / scale
    mean = z.mean(0)
    covariance = np.cov(z.T, bias=True) + unf._REG_COVAR * np.eye(5)
    probes = np.concatenate([features[:50], features[:50] * 3 + 7])
    zp = (probes - shift) / scale
    offset = zp - mean
    mahalanobis = np.einsum("bi,ij,bj->b", offset, np.linalg.inv(covariance), offset)
    _, log_det = np.linalg.slogdet(2 * math.pi * covariance)
    want = 0.5 * mahalanobis + 0.5 * log_det
    np.testing.assert_allclose(density.score(probes), want, rtol=1e-6, atol=1e-6)
    logpdf = stats.multivariate_normal(mean, covariance).logpdf(zp)
    np.testing.assert_allclose(score([density], probes), -logpdf, rtol=1e-6, atol=1e-6)


def test_far_points_score_higher_and_float32_agrees():
    features = _features(width=6, seed=1)
    densities = fit_feature_densities(features, [6], components=4)
    assert densities[0].means.shape[0] == 4
    spread = features.std(0)
    near = score(densities, features)
    far = score(densities, features[:200] + 8 * spread)
    assert far.min() > np.quantile(near, 0.999)
    assert np.isfinite(near).all() and np.isfinite(far).all()
    for probes in (features, features[:200] + 8 * spread):
        doubles = score(densities, probes)
        singles = score(densities, probes.astype(np.float32), np.float32)
        assert singles.dtype == np.float32 and doubles.dtype == np.float64
        np.testing.assert_allclose(singles, doubles, rtol=1e-5, atol=1e-4)


def test_too_few_rows_get_fewer_components():
    features = _features(rows=50, width=3)
    # 50 rows: two components of the four asked for, one of twenty rows or less.
    assert fit_feature_densities(features, [3], components=4)[0].means.shape[0] == 2
    assert fit_feature_densities(features[:39], [3], components=4)[0].means.shape[0] == 1
    assert fit_feature_densities(features, [3], components=1)[0].means.shape[0] == 1


def test_an_ensembles_score_is_the_mean_of_its_members_each_fitted_on_its_slice():
    features = np.concatenate([_features(width=3, seed=2), _features(width=4, seed=3)], 1)
    densities = fit_feature_densities(features, [3, 4])
    assert [(d.start, d.stop) for d in densities] == [(0, 3), (3, 7)]
    probes = np.concatenate([features[:20], features[:20] * 2 - 3])
    members = [density.score(probes) for density in densities]
    np.testing.assert_allclose(score(densities, probes), (members[0] + members[1]) / 2)
    # Each member's mixture is the one fitted on its own features alone.
    (second,) = fit_feature_densities(features[:, 3:], [4])
    np.testing.assert_allclose(members[1], second.score(probes[:, 3:]), rtol=1e-10)
    # Changing one member's features moves only that member's score.
    moved = probes.copy()
    moved[:, 0] += 100
    np.testing.assert_array_equal(densities[1].score(moved), members[1])
    assert (densities[0].score(moved) > members[0]).all()


def test_a_dead_unit_gives_finite_scores_and_a_nonzero_value_raises_them():
    features = _features(width=4, seed=4)
    features[:, 2] = 1.5  # never varied in training
    densities = fit_feature_densities(features, [4])
    for dtype in (np.float64, np.float32):
        base = score(densities, features[:30], dtype)
        assert np.isfinite(base).all()
        live = features[:30].copy()
        live[:, 2] += 0.01
        moved = score(densities, live, dtype)
        assert np.isfinite(moved).all() and (moved > base + 100).all()
    # And so does the graph.
    session = _session(score_graph(densities, 4, OPSET, IR_VERSION))
    live = features[:30].astype(np.float32)
    live[:, 2] += 0.01
    (got,) = session.run(None, {"features": live})
    assert np.isfinite(got).all()


def test_wide_features_are_projected_onto_their_leading_components():
    width = MAX_DIMENSIONS + 72
    rng = np.random.default_rng(5)
    # Few directions of large variance, the rest small: what the projection must keep.
    features = rng.normal(size=(400, 8)) @ rng.normal(size=(8, width)) * 3
    features += 0.01 * rng.normal(size=(400, width))
    densities = fit_feature_densities(features, [width])
    (density,) = densities
    assert density.projection.shape == (width, MAX_DIMENSIONS)
    assert density.means.shape[1] == MAX_DIMENSIONS
    assert density.precision_cholesky.shape[1:] == (MAX_DIMENSIONS, MAX_DIMENSIONS)
    entry = manifest_entry(densities, score(densities, features), score(densities, features))
    assert entry["members"] == [
        {"features": [0, width], "dimensions": MAX_DIMENSIONS, "components": unf.COMPONENTS}
    ]
    near = score(densities, features[:100])
    far = score(densities, features[:100] + 5 * features.std(0))
    assert np.isfinite(near).all() and np.median(far) > np.quantile(near, 0.99)


# The graph, in onnxruntime.


@pytest.mark.parametrize("widths", [[6], [3, 5, 4]], ids=["one", "three-members"])
@pytest.mark.parametrize("batch", [1, 300])
@pytest.mark.parametrize("components", [1, 4])
def test_the_score_graph_computes_the_score(widths, batch, components):
    width = sum(widths)
    features = np.concatenate([_features(width=w, seed=10 + i) for i, w in enumerate(widths)], 1)
    densities = fit_feature_densities(features, widths, components)
    assert all(d.means.shape[0] == components for d in densities)
    model = score_graph(densities, width, OPSET, IR_VERSION)
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["features"]
    assert [o.name for o in model.graph.output] == ["unfamiliarity"]
    assert ("Slice" in {n.op_type for n in model.graph.node}) == (len(widths) > 1)
    session = _session(model)
    rng = np.random.default_rng(batch)
    rows = features[rng.choice(len(features), batch)]
    rows[::2] += 6 * features.std(0) * rng.choice([-1, 1], (len(rows[::2]), width))
    rows = rows.astype(np.float32)
    (got,) = session.run(None, {"features": rows})
    assert got.shape == (batch,) and got.dtype == np.float32
    want = score(densities, rows.astype(np.float64))
    singles = score(densities, rows, np.float32)
    # onnxruntime's float32 is as far from float64 as numpy's float32 is, give or take.
    allowed = 4 * np.abs(singles - want) + 1e-5 * np.abs(want) + 1e-4
    assert (np.abs(got - want) <= allowed).all(), np.abs(got - want).max()


# Strided rows.


@pytest.mark.parametrize("limit", [1, 3, 9, 58, 1000])
def test_strided_rows_spread_at_most_limit_rows_over_uneven_shards(limit):
    sizes = [7, 1, 0, 13, 5, 30, 2]
    batches = [np.arange(s) + sum(sizes[:i]) for i, s in enumerate(sizes)]
    rows = sum(sizes)
    kept = list(strided_rows(iter(batches), rows, limit))
    got = np.concatenate(kept)
    stride = max(1, math.ceil(rows / limit))
    np.testing.assert_array_equal(got, np.concatenate(batches)[::stride])
    assert 1 <= len(got) <= limit and all(len(k) for k in kept)
    # Over the whole split: the last row kept is within one stride of its end.
    assert got[-1] >= rows - stride


def test_strided_rows_of_random_shards():
    rng = np.random.default_rng(0)
    for _ in range(200):
        sizes = rng.integers(0, 50, rng.integers(1, 12))
        rows = int(sizes.sum())
        if rows == 0:
            continue
        limit = int(rng.integers(1, rows + 5))
        data = rng.normal(size=(rows, 2))
        batches = np.split(data, np.cumsum(sizes)[:-1])
        kept = list(strided_rows((b for b in batches), rows, limit))
        got = np.concatenate(kept) if kept else np.zeros((0, 2))
        stride = max(1, math.ceil(rows / limit))
        np.testing.assert_array_equal(got, data[::stride])
        assert len(got) <= limit


# Every family's export.


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


SCORED = [case for case, (_, family, _) in CASES.items() if family != "fixed-gaussian"]
SCORE_GRAPHS = ("unfamiliarity", "encoded_unfamiliarity")


@functools.cache
def _split(folder, name):
    return Dataset.open(folder).split(name).load()["condition"]


def _one_line(error):
    assert "\n" not in str(error)
    return str(error)


@pytest.mark.parametrize("case", SCORED)
def test_the_manifest_records_the_score_and_its_quantiles(built, case):
    result = built[1][case]
    manifest = json.loads((result.folder / "manifest.json").read_text())
    check_manifest(manifest)
    assert manifest["format"] == EXPORT_FORMAT == "aleatoric-zoo/export/3"
    assert set(SCORE_GRAPHS) <= set(manifest["graphs"])
    entry = manifest["unfamiliarity"]
    assert entry["threshold"] == entry["quantiles"]["val"]["q99"]
    assert entry["threshold_quantile"] == "val q99"
    for split in ("train", "val"):
        quantiles = entry["quantiles"][split]
        assert list(quantiles) == ["q50", "q90", "q95", "q99", "q99.9"]
        assert np.all(np.diff(list(quantiles.values())) >= 0), (split, quantiles)
    # Fewer rows than FIT_ROWS: every one of the tiny splits is scored.
    dataset = built[0][CASES[case][0]]
    assert entry["rows"] == {"train": len(_split(dataset, "train")), "val": 200}
    width = manifest["graphs"]["encode"]["outputs"][0]["shape"][1]
    assert entry["members"] == [
        {
            "features": [0, width],
            "dimensions": min(width, MAX_DIMENSIONS),
            "components": min(unf.COMPONENTS, entry["rows"]["train"] // 20),
        }
    ]
    graphs = manifest["graphs"]
    condition = ["batch", *manifest["condition_shape"]]
    assert graphs["unfamiliarity"]["inputs"] == [
        {"name": "condition", "shape": condition, "dtype": "float32"}
    ]
    assert graphs["encoded_unfamiliarity"]["inputs"] == [
        {"name": "features", "shape": ["batch", width], "dtype": "float32"}
    ]
    for name in SCORE_GRAPHS:
        assert graphs[name]["outputs"] == [
            {"name": "unfamiliarity", "shape": ["batch"], "dtype": "float32"}
        ]
        parity = graphs[name]["parity"]
        assert parity["ok"] and set(parity["probes"]) == {"val-1", "val-1000", "far-1000"}
        assert parity["criterion"]["reference"] == "float64 numpy"


@pytest.mark.parametrize("case", SCORED)
def test_the_score_graphs_test_data_reproduce(built, case):
    folder = built[1][case].folder
    graphs = built[1][case].manifest["graphs"]
    model = DensityModel.load(folder, out_of_range="ignore")
    for name in SCORE_GRAPHS:
        path = folder / graphs[name]["file"]
        graph = onnx.load(str(path), load_external_data=False)
        meta = {p.key: p.value for p in graph.metadata_props}
        assert meta["graph"] == name and meta["model_id"] == model.model_id
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        inputs, outputs = read_test_data(folder / graphs[name]["test_data"])
        assert list(outputs) == ["unfamiliarity"]
        (got,) = session.run(None, inputs)
        want = outputs["unfamiliarity"]
        assert got.shape == want.shape == (8,) and np.isfinite(want).all()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4, err_msg=name)
        # And so does the runtime, from the one copy of the weights.
        call = model.unfamiliarity if name == "unfamiliarity" else model.encoded_unfamiliarity
        np.testing.assert_allclose(call(*inputs.values()), want, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("case", SCORED)
def test_the_runtime_scores_conditions(built, case):
    folders, exported = built
    model = DensityModel.load(exported[case].folder)
    entry = model.manifest["unfamiliarity"]
    assert model.unfamiliarity_threshold == entry["threshold"]
    dataset = folders[CASES[case][0]]
    test, train = _split(dataset, "test"), _split(dataset, "train")
    scores = model.unfamiliarity(test)
    assert scores.shape == (len(test),) and scores.dtype == np.float32
    assert np.isfinite(scores).all()
    encoded = model.encoded_unfamiliarity(model.encode(test))
    assert encoded.shape == scores.shape and encoded.dtype == np.float32
    np.testing.assert_allclose(scores, encoded, rtol=1e-5, atol=1e-4)
    # A row's score does not depend on the batch it is in.
    np.testing.assert_allclose(model.unfamiliarity(test[3:4]), scores[3:4], rtol=1e-5, atol=1e-4)
    # The training rows' quantiles are those of the manifest: its graph is the one fitted.
    recorded = entry["quantiles"]["train"]
    again = np.quantile(model.unfamiliarity(train).astype(np.float64), unf.QUANTILES)
    np.testing.assert_allclose(again, list(recorded.values()), rtol=1e-4, atol=1e-3)
    # Held-out rows like the training ones are rarely unfamiliar; conditions ten standard
    # deviations away always are, on either side.
    assert (scores > model.unfamiliarity_threshold).mean() <= 0.1
    mean, std = train.mean(0), train.std(0)
    far = np.stack([mean + 10 * std, mean - 10 * std, test[0] + 10 * std]).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # judged, not warned of
        far_scores = model.unfamiliarity(far)
    assert far_scores.mean() > scores.mean()
    assert (far_scores > model.unfamiliarity_threshold).all(), far_scores


def test_the_fixed_gaussian_has_no_score(built):
    result = built[1]["fixed-gaussian"]
    assert result.manifest["format"] == EXPORT_FORMAT
    assert result.manifest["unfamiliarity"] is None
    assert not set(SCORE_GRAPHS) & set(result.manifest["graphs"])
    assert not any(p.name.startswith(SCORE_GRAPHS) for p in result.folder.iterdir())
    model = DensityModel.load(result.folder)
    x = np.zeros((2, *model.condition_shape), np.float32)
    for call in _score_calls(model, x):
        with pytest.raises(InputError, match="fixed Gaussian") as error:
            call()
        _one_line(error.value)


# Bad input and exports of other formats.


@pytest.mark.parametrize("case", ["gmm", "gmm-image"])
def test_bad_conditions_get_the_other_graphs_errors(built, case):
    folders, exported = built
    model = DensityModel.load(exported[case].folder)
    x = _split(folders[CASES[case][0]], "test")[:40]
    nan = x.copy()
    nan.reshape(len(x), -1)[3, 0] = np.nan
    infinite = x.copy()
    infinite.reshape(len(x), -1)[0, -1] = -np.inf
    wide = "8, 8" if case == "gmm-image" else "1"
    for bad, message in [
        (
            x[:, 0],
            rf"condition must have shape \(B, {wide}\), got {re.escape(str(x[:, 0].shape))}",
        ),
        (np.zeros((4, 3)), r"condition must have shape \(B, .*\), got \(4, 3\)"),
        (nan, r"condition holds NaN or infinite values \(1 of 40 rows\)"),
        (infinite, "condition holds NaN or infinite values"),
        ([["a"]], "condition must be an array of numbers"),
        (x[:0], "condition is empty"),
    ]:
        with pytest.raises(InputError, match=message) as error:
            model.unfamiliarity(bad)
        with pytest.raises(InputError) as other:
            model.encode(bad)
        assert _one_line(error.value) == str(other.value)
    features = model.encode(x[:2])
    width = features.shape[1]
    for bad, message in [
        (x[:2].reshape(2, -1)[:, :1], rf"features must have shape \(B, {width}\), got \(2, 1\)"),
        (np.full_like(features, np.nan), "features holds NaN or infinite values"),
    ]:
        with pytest.raises(InputError, match=message) as error:
            model.encoded_unfamiliarity(bad)
        _one_line(error.value)


def _score_calls(model, x):
    r"""Every call that needs the score: the runtime's two scores and its threshold."""
    return (
        lambda: model.unfamiliarity(x),
        lambda: model.encoded_unfamiliarity(model.encode(x)),
        lambda: model.unfamiliarity_threshold,
    )


def _copy(built, tmp_path, case, name):
    folder = tmp_path / name
    shutil.copytree(built[1][case].folder, folder)
    return folder


def _without_score(manifest, format):
    manifest["format"] = format
    manifest.pop("unfamiliarity", None)
    for name in SCORE_GRAPHS:
        manifest["graphs"].pop(name, None)


def _format_2(built, tmp_path, case="gmm", name="format-2"):
    r"""A copy of the case's export as format 2 wrote it: no score, its graphs or its entry."""
    folder = _copy(built, tmp_path, case, name)
    rewrite_manifest(folder, lambda m: _without_score(m, "aleatoric-zoo/export/2"))
    for graph in SCORE_GRAPHS:
        if (folder / f"{graph}.onnx").exists():
            (folder / f"{graph}.onnx").unlink()
            shutil.rmtree(folder / graph)
    return folder


def test_an_export_of_format_2_loads_and_says_to_re_export(built, tmp_path):
    folder = _format_2(built, tmp_path)
    model = DensityModel.load(folder)
    assert model.manifest["format"] == "aleatoric-zoo/export/2"
    assert not set(SCORE_GRAPHS) & set(model.graphs)
    inputs, outputs = read_test_data(folder / "log_prob" / "test_data_set_0")
    # The test data's outputs are float32 torch's; onnxruntime's agree to its rounding and
    # are those of the format-3 export's own log_prob, bit for bit.
    got = model.log_prob(*inputs.values())
    np.testing.assert_allclose(got, outputs["log_prob"], rtol=1e-5, atol=1e-5)
    original = DensityModel.load(built[1]["gmm"].folder).log_prob(*inputs.values())
    assert got.tobytes() == original.tobytes()
    x = inputs["condition"]
    for call in _score_calls(model, x):
        with pytest.raises(InputError, match="re-export") as error:
            call()
        assert "aleatoric-zoo/export/2" in _one_line(error.value)


def test_an_export_made_without_its_data_says_so(built, tmp_path):
    folder = _copy(built, tmp_path, "gmm", "no-data")
    rewrite_manifest(
        folder, lambda m: (_without_score(m, EXPORT_FORMAT), m.update(unfamiliarity=None))
    )
    model = DensityModel.load(folder)
    with pytest.raises(InputError, match="without its training data in place") as error:
        model.unfamiliarity(np.zeros((1, 1), np.float32))
    _one_line(error.value)


def test_the_manifest_check_refuses_a_score_without_its_graph(built):
    manifest = built[1]["gmm"].manifest
    check_manifest(manifest)
    entry = manifest["unfamiliarity"]
    graphs = {k: v for k, v in manifest["graphs"].items() if k != "unfamiliarity"}
    for broken in (
        {**manifest, "graphs": graphs},
        {**manifest, "unfamiliarity": {**entry, "threshold": "high"}},
        {**manifest, "unfamiliarity": {**entry, "quantiles": None}},
        {**manifest, "unfamiliarity": [entry]},
    ):
        with pytest.raises(InputError, match="unfamiliarity needs a threshold"):
            check_manifest(broken)


# Upgrading an export of format 2.


def _outputs(folder, graphs):
    r"""onnxruntime's outputs of each graph on its test data, from the graph file."""
    manifest = json.loads((folder / "manifest.json").read_text())
    results = {}
    for name in graphs:
        entry = manifest["graphs"][name]
        session = ort.InferenceSession(
            str(folder / entry["file"]), providers=["CPUExecutionProvider"]
        )
        inputs, _ = read_test_data(folder / entry["test_data"])
        results[name] = session.run(None, inputs)
    return results


CARD = "# gmm\n\nA model.\n\n## Unfamiliarity\n\nstale text\n\n## Licence\n\nMIT\n"


def test_upgrade_adds_the_score_and_keeps_every_graph(built, tmp_path):
    folders, exported = built
    original = exported["gmm"]
    old = _format_2(built, tmp_path)
    (old / README).write_text(CARD)
    before = json.loads((old / "manifest.json").read_text())
    out = tmp_path / "upgraded"
    result = upgrade_export(old, out, root=folders["k2"].parent.parent)
    assert result.folder == out
    # The old folder is left as it was.
    assert json.loads((old / "manifest.json").read_text()) == before
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest == json.loads(json.dumps(result.manifest))
    check_manifest(manifest)
    assert manifest["format"] == EXPORT_FORMAT
    assert set(manifest["graphs"]) == set(before["graphs"]) | set(SCORE_GRAPHS)
    # Every graph of the old export gives its test data's outputs bit for bit.
    old_graphs = list(before["graphs"])
    for name, got in _outputs(out, old_graphs).items():
        for have, want in zip(got, _outputs(old, [name])[name], strict=True):
            assert have.dtype == want.dtype and have.tobytes() == want.tobytes(), name
    for name in old_graphs:
        assert manifest["graphs"][name]["parity"] == before["graphs"][name]["parity"]
    # The score is the one the export of the run fitted: same rows, same encoder, same seed.
    entry, exported_entry = manifest["unfamiliarity"], original.manifest["unfamiliarity"]
    assert (
        entry["members"] == exported_entry["members"] and entry["rows"] == exported_entry["rows"]
    )
    for split in ("train", "val"):
        np.testing.assert_allclose(
            list(entry["quantiles"][split].values()),
            list(exported_entry["quantiles"][split].values()),
            rtol=1e-5,
        )
    model = DensityModel.load(out)
    x = _split(folders["k2"], "test")
    np.testing.assert_allclose(
        model.unfamiliarity(x), DensityModel.load(original.folder).unfamiliarity(x), rtol=1e-5
    )
    inputs, _ = read_test_data(out / "log_prob" / "test_data_set_0")
    want = DensityModel.load(old).log_prob(*inputs.values())
    assert model.log_prob(*inputs.values()).tobytes() == want.tobytes()
    # The card's stale section is replaced, and what follows it kept.
    card = (out / README).read_text()
    assert "stale text" not in card and card.endswith("\n## Licence\n\nMIT\n")
    assert card == replace_unfamiliarity_section(CARD, manifest)
    # Nothing is left beside the new folder but the old one.
    assert {p.name for p in tmp_path.iterdir()} == {"format-2", "upgraded"}
    # Upgrading a format-3 export again, in place, fits the same score and keeps the rest.
    graphs = list(manifest["graphs"])
    outputs = _outputs(out, graphs)
    again = upgrade_export(out, root=folders["k2"].parent.parent).manifest
    assert set(again["graphs"]) == set(graphs)
    for split in ("train", "val"):
        np.testing.assert_allclose(
            list(again["unfamiliarity"]["quantiles"][split].values()),
            list(entry["quantiles"][split].values()),
            rtol=1e-6,
        )
    for name, got in _outputs(out, graphs).items():
        for have, want in zip(got, outputs[name], strict=True):
            if name in SCORE_GRAPHS:
                np.testing.assert_allclose(have, want, rtol=1e-6)
            else:
                assert have.tobytes() == want.tobytes(), name


def test_upgrade_of_the_fixed_gaussian_needs_no_dataset_and_works_in_place(built, tmp_path):
    folder = _format_2(built, tmp_path, "fixed-gaussian")
    graphs = list(json.loads((folder / "manifest.json").read_text())["graphs"])
    before = _outputs(folder, graphs)
    result = upgrade_export(folder, root=tmp_path / "no-datasets")
    assert result.folder == folder and result.manifest["unfamiliarity"] is None
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == EXPORT_FORMAT and set(manifest["graphs"]) == set(graphs)
    model = DensityModel.load(folder)
    with pytest.raises(InputError, match="fixed Gaussian"):
        model.unfamiliarity(np.zeros((1, 1), np.float32))
    for name, got in _outputs(folder, graphs).items():
        for have, want in zip(got, before[name], strict=True):
            assert have.tobytes() == want.tobytes(), name
    # Replaced whole: no partial or old folder left beside it.
    assert [p.name for p in tmp_path.iterdir()] == ["format-2"]


def test_upgrade_refuses_a_missing_or_other_dataset(built, tmp_path):
    folders, _ = built
    old = _format_2(built, tmp_path)
    out = tmp_path / "upgraded"
    with pytest.raises(InputError, match="tiny-k2@1.0.0") as error:
        upgrade_export(old, out, root=tmp_path / "no-datasets")
    _one_line(error.value)
    # Another recipe's build of the same name and version.
    other = tmp_path / "other" / "tiny-k2" / "1.0.0"
    shutil.copytree(folders["k2"], other)
    recipe_hash = json.loads((other / "manifest.json").read_text())["recipe_hash"]
    rewrite_manifest(other, lambda m: m.update(recipe_hash="0" * 64))
    with pytest.raises(InputError, match="another recipe"):
        upgrade_export(old, out, root=tmp_path / "other")
    # The same recipe, but training conditions of another range than the export's record.
    rewrite_manifest(other, lambda m: m.update(recipe_hash=recipe_hash))
    lower = json.loads((old / "manifest.json").read_text())["condition_range"]["lower"]
    rewrite_manifest(old, lambda m: m["condition_range"].update(lower=[v - 0.5 for v in lower]))
    with pytest.raises(InputError, match="not the ones .* was trained on"):
        upgrade_export(old, out, root=tmp_path / "other")
    assert not out.exists() and not list(tmp_path.glob("upgraded.*"))
    assert json.loads((old / "manifest.json").read_text())["format"] == "aleatoric-zoo/export/2"


@pytest.mark.parametrize("members", [("gmm", "gmm"), ("gmm", "gaussian"), ("gmm", "flow")])
def test_upgrade_slices_an_ensembles_features_as_the_export_does(built, tmp_path, members):
    # An ensemble's export fits one mixture per member on its own features; an upgrade,
    # without the run, must find the same slices from the manifest, or refuse where it
    # cannot: members unlike each other, whose widths the manifest does not record.
    runs = [exported_run(built[1][case].folder, built[1][case].manifest) for case in members]
    model = load_model(make_ensemble(runs, tmp_path / "ensemble").folder)
    encode = {"outputs": [{"name": "features", "shape": ["batch", model.features]}]}
    manifest = {
        "model_id": "ensemble.tiny",
        "family": model.family,
        "hyperparameters": model.hyperparameters(),
        "graphs": {"encode": encode},
    }
    assert sum(feature_widths(model)) == model.features
    if members[0] == members[1]:
        assert upgrade_widths(manifest) == feature_widths(model)
    else:
        with pytest.raises(InputError, match="unlike each other"):
            upgrade_widths(manifest)


# The fast path.


def _checked_only(model):
    r"""Makes any call that takes the checked path fail."""

    def refuse(graph, feed):
        raise AssertionError(f"{graph} took the checked path")

    model._run = refuse


@pytest.mark.parametrize("case", ["gmm", "gmm-image", "discretized"])
@pytest.mark.parametrize("rows", [1, 5])
def test_repeated_scores_take_the_fast_path_to_the_same_values(built, case, rows):
    folders, exported = built
    folder = exported[case].folder
    test = _split(folders[CASES[case][0]], "test")
    model = DensityModel.load(folder, out_of_range="raise")
    x, other = test[:rows].copy(), test[10 : 10 + rows].copy()
    first = model.unfamiliarity(x)
    features = model.encode(other)
    encoded = model.encoded_unfamiliarity(features)
    _checked_only(model)
    again = model.unfamiliarity(x)
    assert again.tobytes() == first.tobytes() and again.dtype == np.float32
    # Another condition of the shape: what a fresh model's checked call gives, bit for bit.
    fresh = DensityModel.load(folder)
    assert model.unfamiliarity(other).tobytes() == fresh.unfamiliarity(other).tobytes()
    assert model.encoded_unfamiliarity(features).tobytes() == encoded.tobytes()
    # Results are copies that the next call does not overwrite.
    kept = again.copy()
    model.unfamiliarity(other)
    assert again.tobytes() == kept.tobytes()
    # Bad values are still refused, with the checked path's error.
    for position in (0, x.size - 1):
        bad = x.copy()
        bad.reshape(-1)[position] = np.nan
        with pytest.raises(InputError, match="condition holds NaN or infinite values"):
            model.unfamiliarity(bad)
    bad = features.copy()
    bad[0, 0] = np.inf
    with pytest.raises(InputError, match="features holds NaN or infinite values"):
        model.encoded_unfamiliarity(bad)


def test_far_conditions_are_scored_not_refused_on_either_path(built):
    folders, exported = built
    model = DensityModel.load(exported["gmm"].folder, out_of_range="raise")
    x = _split(folders["k2"], "test")[:2]
    far = x * 1e3 + 1e3
    with pytest.raises(OutOfRangeError):
        model.log_prob(far, np.zeros((2, 2), np.float32))
    first = model.unfamiliarity(far)  # checked
    _checked_only(model)
    assert model.unfamiliarity(far).tobytes() == first.tobytes()  # bound
    assert (first > model.unfamiliarity_threshold).all()


# The card.


def test_the_card_section_is_replaced_in_place(built):
    manifest = built[1]["gmm"].manifest
    section = "\n".join(unfamiliarity_section(manifest))
    card = replace_unfamiliarity_section(CARD, manifest)
    assert "stale text" not in card and section.strip("\n") in card
    assert card.startswith("# gmm\n\nA model.\n\n## Unfamiliarity\n\n")
    assert card.endswith("\n\n## Licence\n\nMIT\n") and card.count("## Unfamiliarity") == 1
    assert replace_unfamiliarity_section(card, manifest) == card
    entry = manifest["unfamiliarity"]
    assert f"{entry['threshold']:.4g}" in card and "val q99" in card
    # Another manifest's section replaces this one's; a card without one gains it at its end.
    fixed = built[1]["fixed-gaussian"].manifest
    other = replace_unfamiliarity_section(card, fixed)
    assert "No unfamiliarity score: its density does not depend on its condition" in other
    assert f"{entry['threshold']:.4g}" not in other and other.endswith("## Licence\n\nMIT\n")
    assert replace_unfamiliarity_section(other, manifest) == card
    bare = "# gmm\n\nA model.\n"
    added = replace_unfamiliarity_section(bare, manifest)
    assert added.startswith(bare) and added.rstrip("\n").endswith(
        section.rstrip("\n").split("\n")[-1]
    )
    assert replace_unfamiliarity_section(added, manifest) == added
