"""Metrics: NLL summaries, Hellinger distances, calibration, evaluate() and its figures."""

import json
import subprocess
import sys

import numpy as np
import pytest

from zoo.metrics import (
    Grid,
    auroc,
    calibration,
    conditional_hellinger,
    epistemic_summary,
    evaluate,
    grid_log_prob,
    hellinger,
    marginal_hellinger,
    nll_by_label,
    nll_summary,
)
from zoo.metrics.plots import plot_calibration, plot_densities
from zoo.sim import MMSGED, ScalarConditioned


def _simulator(K, rows, seed=0):
    sim = ScalarConditioned(K=K, seed=0, modes=2)
    return sim, sim.draw(np.random.default_rng(seed), rows)


def _model(sim, scale=1.0, shift=0.0):
    """The simulator's true conditional density, optionally with scaled and shifted modes."""

    def log_prob(x, eps):
        truth = sim.params_at(x[:, 0]).truth()
        truth["scale"] = truth["scale"] * scale
        truth["loc"] = truth["loc"] + shift
        return MMSGED.from_truth(truth).log_prob(eps)

    return log_prob


def _sampler(sim, scale=1.0, shift=0.0):
    """Exact draws of the density of :func:`_model`: n per condition."""

    def sample(x, n, rng):
        truth = sim.params_at(x[:, 0]).truth()
        truth["scale"] = truth["scale"] * scale
        truth["loc"] = truth["loc"] + shift
        repeated = {key: np.repeat(value[:, None], n, axis=1) for key, value in truth.items()}
        return MMSGED.from_truth(repeated).sample(rng)

    return sample


def _bounds(K):
    return np.full(K, -4.0), np.full(K, 4.0)


# hellinger


def test_hellinger_properties():
    rng = np.random.default_rng(0)
    p, q = rng.dirichlet(np.ones(50), size=20), rng.dirichlet(np.ones(50), size=20)

    assert np.allclose(hellinger(p, p), 0, atol=1e-7)
    assert np.allclose(hellinger(p, q), hellinger(q, p))
    assert np.allclose(hellinger(p, q), np.linalg.norm(np.sqrt(p) - np.sqrt(q), axis=-1) / 2**0.5)
    assert np.all((hellinger(p, q) > 0) & (hellinger(p, q) < 1))
    assert hellinger([0.5, 0.5, 0, 0], [0, 0, 0.25, 0.75]) == 1
    assert hellinger(p.T, q.T, axis=0) == pytest.approx(hellinger(p, q))
    with pytest.raises(ValueError, match="non-negative"):
        hellinger([1.5, -0.5], [0.5, 0.5])


# grid


def test_grid_locates_midpoints_row_major_and_pools_mass():
    grid = Grid((-4.0, -2.0), (4.0, 2.0), (8, 4))
    midpoints = grid.midpoints()
    assert midpoints.shape == (32, 2) and grid.volume == pytest.approx(1.0)
    assert np.array_equal(grid.locate(midpoints), np.arange(32))
    # 0-based n_k, row-major m = n_1 N_2 + n_2, the upper bound in the last bin, outside -1
    eps = np.array([[-4.0, -2.0], [3.9, 1.9], [4.0, 2.0], [-0.1, 0.6], [4.1, 0.0], [0, -2.5]])
    assert grid.locate(eps).tolist() == [0, 31, 31, 3 * 4 + 2, -1, -1]

    probs = np.random.default_rng(0).dirichlet(np.ones(32), size=3)
    coarse = grid.coarsen(2)
    pooled = grid.pool(probs, coarse)
    assert pooled.shape == (3, 4) and np.allclose(pooled.sum(axis=1), 1)
    # the coarse bin (1, 0) holds the fine bins n_1 in 4..7, n_2 in 0..1
    assert pooled[0, 2] == pytest.approx(probs[0].reshape(8, 4)[4:, :2].sum())
    with pytest.raises(ValueError, match="divide"):
        grid.coarsen(3)


# NLL


def test_nll_summary_matches_numpy_with_rows_out_of_bounds():
    rng = np.random.default_rng(1)
    true = rng.normal(-1.0, 1.0, 200)
    model = true + rng.normal(-0.1, 0.2, 200)
    model[[3, 50, 51, 120]] = -np.inf
    finite = np.isfinite(model)

    s = nll_summary(model, true)

    assert s["rows"] == 200 and s["finite_rows"] == 196
    assert s["out_of_bounds_fraction"] == pytest.approx(4 / 200)
    assert s["nll"] == np.inf
    assert s["nll_finite"] == pytest.approx(-model[finite].mean())
    assert s["nll_finite_se"] == pytest.approx(model[finite].std(ddof=1) / 196**0.5)
    assert s["true_nll"] == pytest.approx(-true.mean())
    assert s["true_nll_se"] == pytest.approx(true.std(ddof=1) / 200**0.5)
    assert s["true_nll_finite"] == pytest.approx(-true[finite].mean())
    gap = true[finite] - model[finite]
    assert s["gap"] == pytest.approx(gap.mean())
    assert s["gap"] == pytest.approx(s["nll_finite"] - s["true_nll_finite"])
    assert s["gap_se"] == pytest.approx(gap.std(ddof=1) / 196**0.5)

    alone = nll_summary(model[finite])
    assert alone["out_of_bounds_fraction"] == 0 and alone["nll"] == alone["nll_finite"]
    assert "gap" not in alone
    with pytest.raises(ValueError, match="NaN"):
        nll_summary(np.array([0.0, np.nan]))


def test_paired_gap_is_far_less_noisy_than_either_nll():
    rng = np.random.default_rng(2)
    true = rng.normal(-1.0, 1.5, 1000)
    s = nll_summary(true - 0.02 + rng.normal(0, 0.05, 1000), true)

    assert s["gap"] == pytest.approx(0.02, abs=0.01)
    assert s["gap_se"] < s["nll_se"] / 10 and s["gap_se"] < s["true_nll_se"] / 10


# Hellinger against the truth


@pytest.mark.parametrize(("K", "bins"), [(1, 256), (2, 32)])
def test_truth_is_at_zero_hellinger_and_wrong_densities_are_not(K, bins):
    sim, draw = _simulator(K, 60)
    args = (draw.condition, draw.truth, _bounds(K), bins)

    itself = conditional_hellinger(_model(sim), *args)
    shifted = conditional_hellinger(_model(sim, shift=0.2), *args)
    wide = conditional_hellinger(_model(sim, scale=1.5), *args)

    assert itself["rows"] == 60 and itself["bins"] == [bins] * K
    assert itself["mean"] < 1e-6 and itself["max"] < 1e-6
    assert 0.97 < itself["true_grid_mass"] < 1.03
    assert itself["model_grid_mass"] == pytest.approx(itself["true_grid_mass"])
    for wrong in (shifted, wide):
        assert 0.1 < wrong["mean"] < 1 and wrong["se"] < wrong["mean"] / 5


def test_hellinger_is_none_beyond_three_dimensions():
    sim, draw = _simulator(6, 5)
    assert conditional_hellinger(_model(sim), draw.condition, draw.truth, _bounds(6)) is None


def test_a_model_without_mass_on_the_grid_is_at_distance_one():
    sim, draw = _simulator(1, 10)

    def nowhere(x, eps):
        return np.full(len(eps), -np.inf)

    result = conditional_hellinger(nowhere, draw.condition, draw.truth, _bounds(1), 64)
    assert result["mean"] == 1 and result["model_grid_mass"] == 0


# calibration and the marginal distance


def test_calibration_of_the_truth_is_diagonal_and_overconfidence_is_not():
    sim, draw = _simulator(1, 1500)
    args = (draw.condition, draw.residual, _bounds(1))

    truth = calibration(_sampler(sim), *args)
    sharp = calibration(_sampler(sim, scale=0.5), *args)

    assert truth["rows"] + truth["rows_outside_bounds"] == 1500 and truth["bins"] == [32]
    assert sum(truth["hits"]) == truth["rows"]
    assert sum(truth["count"]) == truth["rows"] * 32
    assert np.all(np.diff(truth["lower"]) > 0) and np.all(np.asarray(truth["count"]) > 0)
    assert truth["ece"] < 2 * truth["ece_floor"] + 0.01 and truth["ece"] < 0.05
    assert sharp["ece"] > 3 * truth["ece"] and sharp["ece"] > 0.1
    # where the truth predicts probable bins, it is hit as often as it says
    probable = np.asarray(truth["predicted"]) > 0.03
    observed, predicted = np.asarray(truth["observed"]), np.asarray(truth["predicted"])
    assert np.allclose(observed[probable], predicted[probable], rtol=0.3)


def test_calibration_of_a_sharp_density_does_not_depend_on_its_peak_width():
    # Peaks of 0.01 on bins of 0.5, which a midpoint rule on any practical grid misses.
    rng = np.random.default_rng(3)
    condition = rng.uniform(-3, 3, (3000, 1))
    residual = condition + 0.01 * rng.standard_normal((3000, 1))

    def sample(x, n, rng, shift=0.0):
        return x[:, None, :] + shift + 0.01 * rng.standard_normal((len(x), n, 1))

    right = calibration(sample, condition, residual, _bounds(1), calibration_bins=16)
    # half of each peak's mass put in the neighbouring bin: the floor stays, the ECE does not
    off = calibration(
        lambda x, n, rng: sample(x, n, rng, shift=0.25), condition, residual, _bounds(1), 16
    )

    assert right["ece"] < 2 * right["ece_floor"] + 0.01 and right["ece"] < 0.03
    assert off["ece"] > 0.2 and off["ece_floor"] < 0.03
    with pytest.raises(ValueError, match="sample_fn must return shape"):
        calibration(lambda x, n, rng: x, condition, residual, _bounds(1))


@pytest.mark.slow
def test_marginal_hellinger_of_the_truth_is_small_and_shrinks_with_rows():
    sim, draw = _simulator(1, 4000)
    args = (_sampler(sim), draw.condition, draw.residual, _bounds(1), 32)

    few = marginal_hellinger(*args, rows=200)
    many = marginal_hellinger(*args, rows=4000)
    wrong = marginal_hellinger(_sampler(sim, shift=0.3), *args[1:], rows=4000)

    assert few["rows"] <= 200 and many["rows"] > 3900 and many["bins"] == [32]
    assert many["value"] < few["value"] and many["floor"] < few["floor"]
    assert many["value"] < 0.05 and many["value"] < 2 * many["floor"]
    assert wrong["value"] > 3 * many["value"]


# evaluate


def _check_plain(x):
    if isinstance(x, dict):
        for value in x.values():
            _check_plain(value)
    elif isinstance(x, list):
        for value in x:
            _check_plain(value)
    else:
        assert x is None or type(x) in (int, float, bool, str)


def _leaves(x):
    """The numbers of a nested result, in key order, with None as NaN."""
    if isinstance(x, dict):
        return [leaf for key in sorted(x) for leaf in _leaves(x[key])]
    if isinstance(x, list):
        return [leaf for value in x for leaf in _leaves(value)]
    return [np.nan if x is None else float(x)]


@pytest.mark.parametrize(("K", "bins", "coarse"), [(1, 128, 16), (2, 32, 8)])
def test_evaluate_is_plain_json_with_every_metric(K, bins, coarse):
    sim, draw = _simulator(K, 300)
    result = evaluate(
        _model(sim, scale=0.9),
        draw.condition,
        draw.residual,
        _bounds(K),
        truth=draw.truth,
        bins=bins,
        calibration_bins=coarse,
        hellinger_rows=40,
        calibration_rows=200,
        sample_fn=_sampler(sim, scale=0.9),
        samples=500,
    )

    json.dumps(result, allow_nan=False)
    _check_plain(result)
    assert set(result) == {
        "K", "rows", "bounds", "nll", "hellinger", "marginal_hellinger", "calibration"
    }  # fmt: skip
    assert result["K"] == K and result["rows"] == 300
    assert result["bounds"] == {"lower": [-4.0] * K, "upper": [4.0] * K}
    assert result["nll"]["gap"] > 0 and result["nll"]["gap_se"] < result["nll"]["nll_se"]
    assert result["hellinger"]["rows"] == 40 and result["hellinger"]["bins"] == [bins] * K
    assert 0 < result["hellinger"]["mean"] < 1
    assert result["marginal_hellinger"]["bins"] == [coarse] * K
    assert result["calibration"]["rows"] + result["calibration"]["rows_outside_bounds"] == 200
    assert set(result["calibration"]) >= {
        "lower", "upper", "predicted", "observed", "count", "hits", "ece", "ece_floor"
    }  # fmt: skip


def test_evaluate_without_truth_and_with_rows_out_of_bounds():
    sim, draw = _simulator(2, 200)
    true = _model(sim)

    def bounded(x, eps):
        # a density on [-1, 1]² only, as a bounded family scores residuals outside it
        inside = np.all(np.abs(eps) <= 1, axis=1)
        return np.where(inside, true(x, eps), -np.inf)

    def bounded_sample(x, n, rng):
        return np.clip(_sampler(sim)(x, n, rng), -1, 1)

    result = evaluate(
        bounded, draw.condition, draw.residual, _bounds(2), bins=32, sample_fn=bounded_sample
    )

    json.dumps(result, allow_nan=False)
    outside = np.any(np.abs(draw.residual) > 1, axis=1).mean()
    assert outside > 0 and result["nll"]["out_of_bounds_fraction"] == pytest.approx(outside)
    assert result["nll"]["nll"] is None and result["nll"]["nll_finite"] is not None
    assert result["hellinger"] is None and "gap" not in result["nll"]
    assert result["calibration"]["ece"] is not None


def test_evaluate_in_six_dimensions_has_no_grid_metrics():
    sim, draw = _simulator(6, 50)
    result = evaluate(
        _model(sim),
        draw.condition,
        draw.residual,
        _bounds(6),
        truth=draw.truth,
        sample_fn=_sampler(sim),
    )

    json.dumps(result, allow_nan=False)
    assert result["hellinger"] is None and result["calibration"] is None
    assert result["marginal_hellinger"] is None
    assert result["nll"]["gap"] == pytest.approx(0, abs=1e-9)


def test_calls_are_chunked_and_chunks_do_not_change_the_result():
    sim, draw = _simulator(2, 120)
    true, sizes = _model(sim), []

    def counted(x, eps):
        sizes.append(len(eps))
        return true(x, eps)

    kwargs = {"truth": draw.truth, "bins": 16, "calibration_bins": 4}
    small = evaluate(counted, draw.condition, draw.residual, _bounds(2), max_rows=100, **kwargs)
    assert max(sizes) == 100
    large = evaluate(true, draw.condition, draw.residual, _bounds(2), **kwargs)
    # equal up to the order of floating-point sums (and the Hellinger distance's square root of
    # rounding errors, about 1e-8, at zero distance)
    assert small.keys() == large.keys() and small["nll"] == large["nll"]
    assert _leaves(small) == pytest.approx(_leaves(large), rel=1e-9, abs=1e-7, nan_ok=True)

    log_f = grid_log_prob(true, draw.condition[:3], Grid.over(_bounds(2), 16), max_rows=7)
    assert log_f.shape == (3, 256)


def test_a_grid_function_gives_the_same_metrics_in_fewer_calls():
    sim, draw = _simulator(2, 100)
    shapes = []

    def on_grid(x, eps):
        # one density per condition, evaluated at every shared residual
        shapes.append((len(x), len(eps)))
        return sim.params_at(x[:, 0]).log_prob(eps[:, None, :]).T

    kwargs = {"truth": draw.truth, "bins": 16, "calibration_bins": 4, "max_rows": 2048}
    pointwise = evaluate(_model(sim), draw.condition, draw.residual, _bounds(2), **kwargs)
    shared = evaluate(
        _model(sim), draw.condition, draw.residual, _bounds(2), grid_fn=on_grid, **kwargs
    )

    assert _leaves(shared) == pytest.approx(_leaves(pointwise), rel=1e-9, abs=1e-7, nan_ok=True)
    assert set(shapes) == {(8, 256), (4, 256)}  # 2048 // 256 conditions a call, then the rest
    with pytest.raises(ValueError, match="grid_fn must return shape"):
        grid_log_prob(None, draw.condition[:2], Grid.over(_bounds(2), 4), grid_fn=lambda x, e: e)


def test_evaluate_rejects_mismatched_inputs():
    sim, draw = _simulator(2, 20)
    with pytest.raises(ValueError, match="as many rows"):
        evaluate(_model(sim), draw.condition[:10], draw.residual, _bounds(2))
    with pytest.raises(ValueError, match="K = 1"):
        evaluate(_model(sim), draw.condition, draw.residual, _bounds(1))
    with pytest.raises(ValueError, match="must return shape"):
        evaluate(lambda x, eps: np.zeros((len(eps), 1)), draw.condition, draw.residual, _bounds(2))


def test_metrics_import_neither_torch_nor_matplotlib():
    code = "import sys, zoo.metrics; print(sorted({m.split('.')[0] for m in sys.modules}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "torch" not in out.stdout and "matplotlib" not in out.stdout


# figures


@pytest.mark.parametrize("K", [1, 2])
def test_figures_are_written(tmp_path, K):
    sim, draw = _simulator(K, 300)
    model = _model(sim, scale=0.8)
    result = calibration(_sampler(sim, scale=0.8), draw.condition, draw.residual, _bounds(K), 8)

    plot_calibration(result, tmp_path / "calibration.png")
    plot_densities(model, draw.condition, _bounds(K), tmp_path / "densities.png", draw.truth)
    plot_densities(model, draw.condition, _bounds(K), tmp_path / "alone.png", rows=1)

    for name in ("calibration.png", "densities.png", "alone.png"):
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000


def test_density_figures_stop_at_two_dimensions(tmp_path):
    sim, draw = _simulator(3, 5)
    with pytest.raises(ValueError, match="K = 3"):
        plot_densities(_model(sim), draw.condition, _bounds(3), tmp_path / "x.png")


def test_nll_by_label_splits_the_rows_of_each_value():
    rng = np.random.default_rng(0)
    log_prob = rng.normal(size=300)
    kind = rng.integers(0, 2, 300)  # value 2 ("never") has no rows
    summary = nll_by_label(log_prob, {"kind": kind}, {"kind": ["a", "b", "never"]})
    assert list(summary["kind"]) == ["a", "b"]
    a, b = summary["kind"]["a"], summary["kind"]["b"]
    assert a["rows"] + b["rows"] == 300
    np.testing.assert_allclose(a["nll"], -log_prob[kind == 0].mean())
    overall = (a["rows"] * a["nll"] + b["rows"] * b["nll"]) / 300
    np.testing.assert_allclose(overall, -log_prob.mean())
    with pytest.raises(ValueError, match=r"label 'kind' must have shape \(300,\)"):
        nll_by_label(log_prob, {"kind": kind[:10]}, {"kind": ["a", "b"]})


def test_epistemic_summary_splits_the_rows_of_each_value():
    rng = np.random.default_rng(1)
    scores = rng.exponential(size=400)
    terrain = rng.integers(0, 3, 400)
    summary = epistemic_summary(scores, {"terrain": terrain}, {"terrain": ["a", "b", "c", "d"]})
    assert summary["rows"] == 400 and list(summary["by_label"]["terrain"]) == ["a", "b", "c"]
    np.testing.assert_allclose(summary["mean"], scores.mean())
    np.testing.assert_allclose(summary["se"], scores.std(ddof=1) / 20)
    np.testing.assert_allclose(summary["quantiles"]["q90"], np.quantile(scores, 0.9))
    for value, name in enumerate("abc"):
        np.testing.assert_allclose(
            summary["by_label"]["terrain"][name]["mean"], scores[terrain == value].mean()
        )
    assert epistemic_summary(scores[:1])["se"] is None
    for bad in (-scores, np.full(3, np.nan), scores.reshape(20, 20)):
        with pytest.raises(ValueError, match="finite, non-negative"):
            epistemic_summary(bad)
    with pytest.raises(ValueError, match=r"label 'terrain' must have shape \(400,\)"):
        epistemic_summary(scores, {"terrain": terrain[:5]}, {"terrain": ["a"]})


def test_auroc_is_the_chance_that_a_positive_row_outscores_a_negative_one():
    rng = np.random.default_rng(2)
    negative, positive = rng.normal(size=500), rng.normal(1.0, size=300)
    pairs = (positive[:, None] > negative).mean() + 0.5 * (positive[:, None] == negative).mean()
    np.testing.assert_allclose(auroc(negative, positive), pairs)
    assert auroc(np.zeros(3), np.ones(2)) == 1.0 and auroc(np.ones(3), np.zeros(2)) == 0.0
    assert auroc(np.ones(4), np.ones(5)) == 0.5
    with pytest.raises(ValueError, match="rows on both sides"):
        auroc(np.ones(3), np.ones(0))
