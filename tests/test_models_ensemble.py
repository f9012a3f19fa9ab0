"""Ensembles: the mixture of members, its samples and params, export, runtime, bad input."""

import functools
import json
import shutil

import numpy as np
import pytest
import torch
from densities import cell_masses, chi_square_pvalue
from export_cases import CASES, exports
from scipy.stats import multivariate_normal

from zoo.cli import run
from zoo.core.run_folder import exported_run
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.export import export_run
from zoo.metrics.scoring import EPISTEMIC, metrics_table
from zoo.models.ensemble import GaussianEnsemble
from zoo.registry.card import write_model_card
from zoo.runtime import DensityModel
from zoo.training.checkpoint import load_model
from zoo.training.ensemble import fit_weights, make_ensemble
from zoo.training.evaluate import epistemic_scores, evaluate_run


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _run(built, case):
    return exported_run(built[1][case].folder, built[1][case].manifest)


@pytest.fixture(scope="module")
def ensembles(built, tmp_path_factory):
    r"""Makes, on first use, a Gaussian ensemble (gmm + gaussian, fitted weights) or one of any
    families (gmm, flow, discretized), as a run; its export is made apart, being the slow part."""
    root = tmp_path_factory.mktemp("ensembles")
    members = {"gaussian": ("gmm", "gaussian"), "any": ("gmm", "flow", "discretized")}

    @functools.cache
    def make(name):
        runs = [_run(built, case) for case in members[name]]
        weights = "fitted" if name == "gaussian" else "equal"
        return make_ensemble(runs, root / "runs" / name, weights=weights)

    return make


@pytest.fixture(scope="module")
def exported_ensembles(ensembles, tmp_path_factory):
    """The export of an ensemble of :func:`ensembles`, made on first use."""
    root = tmp_path_factory.mktemp("exported-ensembles")

    @functools.cache
    def make(name):
        return export_run(ensembles(name).folder, root / name)

    return make


NAMES = ["gaussian", pytest.param("any", marks=pytest.mark.slow)]


def _test_rows(built, rows=40):
    test = Dataset.open(built[0][CASES["gmm"][0]]).split("test").load()
    return torch.from_numpy(test["condition"][:rows]), torch.from_numpy(test["residual"][:rows])


@pytest.mark.parametrize("name", NAMES)
def test_the_density_is_the_weighted_mixture_of_the_members(built, ensembles, name):
    result = ensembles(name)
    ensemble = load_model(result.folder)
    members = [load_model(member["run"]) for member in json.loads(
        (result.folder / "config.json").read_text())["training"]["members"]]  # fmt: skip
    x, eps = _test_rows(built)
    with torch.no_grad():
        terms = torch.stack([m.log_prob(x, eps) for m in members], -1)
        want = torch.logsumexp(terms + torch.log(torch.tensor(result.weights)), -1)
        np.testing.assert_allclose(ensemble.log_prob(x, eps), want, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ensemble.member_log_prob(x, eps), terms, rtol=1e-6)
    assert sum(result.weights) == pytest.approx(1.0)
    masses = cell_masses(ensemble.double(), x[:3].double())
    np.testing.assert_allclose(masses.reshape(3, -1).sum(1), 1.0, atol=5e-3)


def test_samples_follow_the_density(built, ensembles):
    ensemble = load_model(ensembles("gaussian").folder)
    x, _ = _test_rows(built, rows=2)
    generator = torch.Generator().manual_seed(0)
    samples = ensemble.sample(x, 4000, generator).numpy()
    masses = cell_masses(ensemble.double(), x.double())
    for row in range(len(x)):
        assert chi_square_pvalue(samples[row], masses[row], 2) > 1e-4


def test_params_are_the_members_mixtures_side_by_side(built, ensembles):
    ensemble = load_model(ensembles("gaussian").folder)
    assert isinstance(ensemble, GaussianEnsemble)
    x, eps = _test_rows(built, rows=6)
    with torch.no_grad():
        params = {k: v.double().numpy() for k, v in ensemble.params(x).items()}
        want = ensemble.log_prob(x, eps).numpy()
    assert params["weight"].shape[1] == ensemble.components
    np.testing.assert_allclose(params["weight"].sum(1) + params["background"], 1.0, rtol=1e-6)
    volume = np.prod(np.subtract(ensemble.spec.upper, ensemble.spec.lower))
    for row in range(len(x)):
        density = params["background"][row] / volume + sum(
            w * multivariate_normal(m, c).pdf(eps[row].numpy())
            for w, m, c in zip(params["weight"][row], params["mean"][row],
                               params["covariance"][row], strict=True)
        )  # fmt: skip
        assert np.log(density) == pytest.approx(want[row], abs=1e-4)


def test_fitted_weights_maximise_the_likelihood():
    rng = np.random.default_rng(0)
    member_log_prob = torch.from_numpy(rng.normal(0, 1, (500, 3)) + [0.0, 0.5, -1.0])
    weights = np.array(fit_weights(member_log_prob))

    def likelihood(w):
        return float(torch.logsumexp(member_log_prob + torch.log(torch.tensor(w)), -1).mean())

    assert weights.sum() == pytest.approx(1.0) and weights[1] == weights.max()
    best = likelihood(weights)
    # Moves within the simplex: weights times exp(0.05 d), normalised.
    for direction in ([1, -1, 0], [0, 1, -1], [1, 0, -1], [-1, 0, 1]):
        moved = weights * np.exp(0.05 * np.array(direction))
        assert likelihood(moved / moved.sum()) <= best + 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gaussian", "any"])
def test_the_export_runs_in_the_runtime_with_the_epistemic_score(
    built, ensembles, exported_ensembles, name
):
    x, eps = (t.numpy() for t in _test_rows(built))
    result, exported = ensembles(name), exported_ensembles(name)
    model = DensityModel.load(exported.folder)
    ensemble = load_model(result.folder)
    assert {"member_log_prob", "epistemic", "sample"} <= set(model.graphs)
    assert ("params" in model.graphs) == (name == "gaussian")
    with torch.no_grad():
        want = ensemble.log_prob(torch.from_numpy(x), torch.from_numpy(eps)).numpy()
    np.testing.assert_allclose(model.log_prob(x, eps), want, rtol=1e-4, atol=1e-4)
    score = model.epistemic(x, 32, seed=0)
    assert score.shape == (len(x),) and (score >= -1e-6).all()
    assert (score <= -np.sum(np.multiply(result.weights, np.log(result.weights))) + 1e-5).all()
    assert (model.disagreement(x, eps) >= 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gaussian", "any"])
def test_the_ensembles_unfamiliarity_is_the_mean_of_its_members(
    built, ensembles, exported_ensembles, name
):
    # Each member's Gaussian is fitted on its own features of the same training rows, as the
    # member's own export fits it: the ensemble's score is their mean.
    x, _ = (t.numpy() for t in _test_rows(built))
    model = DensityModel.load(exported_ensembles(name).folder)
    members = {"gaussian": ("gmm", "gaussian"), "any": ("gmm", "flow", "discretized")}[name]
    scores = [DensityModel.load(built[1][case].folder).unfamiliarity(x) for case in members]
    entry = model.manifest["unfamiliarity"]
    assert len(entry["members"]) == len(members)
    np.testing.assert_allclose(model.unfamiliarity(x), np.mean(scores, 0), rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_eval_scores_the_epistemic_uncertainty_of_every_row(built, ensembles, exported_ensembles):
    result, exported = ensembles("any"), exported_ensembles("any")
    metrics = evaluate_run(result.folder, plots=False, epistemic_samples=64)
    scores = np.load(result.folder / EPISTEMIC)
    test = Dataset.open(built[0][CASES["gmm"][0]]).split("test").load()
    assert scores.shape == (len(test["residual"]),) and (scores >= 0).all()
    np.testing.assert_allclose(metrics["epistemic"]["mean"], scores.mean())
    assert metrics["epistemic"]["samples"] == 64 and metrics["epistemic"]["mean"] > 1e-3
    again = epistemic_scores(load_model(result.folder), test["condition"], samples=64)
    np.testing.assert_array_equal(again, scores)
    # The runtime's estimate, from other draws, of the same mutual information.
    runtime = DensityModel.load(exported.folder).epistemic(test["condition"], 256, seed=3)
    np.testing.assert_allclose(runtime.mean(), scores.mean(), rtol=0.1)
    rows = metrics_table(metrics).columns[0]._cells
    assert "epistemic score (nats)" in rows
    with pytest.raises(InputError, match="no epistemic score: not an ensemble"):
        epistemic_scores(load_model(_run(built, "gmm")), test["condition"])


def test_identical_members_have_no_epistemic_uncertainty(built, tmp_path):
    runs = [_run(built, "gmm")] * 2
    result = make_ensemble(runs, tmp_path / "run")
    ensemble = load_model(result.folder)
    x, eps = _test_rows(built, rows=10)
    with torch.no_grad():
        score = ensemble.epistemic(x, ensemble.sample(x, 16, torch.Generator().manual_seed(1)))
        members = ensemble.member_log_prob(x, eps)
    np.testing.assert_allclose(score.numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(members[:, 0].numpy(), members[:, 1].numpy())
    metrics = evaluate_run(result.folder, plots=False)
    assert np.isfinite(metrics["nll"]["nll"])
    assert abs(metrics["epistemic"]["mean"]) < 1e-6
    (card,) = write_model_card(result.folder, out=tmp_path / "card.md")
    text = card.read_text()
    assert "`ensemble` of 2 members, equal weights" in text and "weight 0.500" in text


def test_bad_members_are_refused_in_one_line(built, tmp_path, capsys):
    gmm = _run(built, "gmm")
    for runs, message in [
        ([gmm], "needs at least two member runs, got 1"),
        ([gmm, _run(built, "gmm-image")], "the members of an ensemble share one dataset"),
        ([gmm, _run(built, "flow-k1")], "share one dataset"),
    ]:
        with pytest.raises(InputError, match=message):
            make_ensemble(runs, tmp_path / "out")
    with pytest.raises(InputError, match="weights must be one of equal, fitted"):
        make_ensemble([gmm, gmm], tmp_path / "out", weights="best")
    unfinished = tmp_path / "unfinished"
    shutil.copytree(_run(built, "gaussian"), unfinished)
    state = json.loads((unfinished / "last.json").read_text())
    (unfinished / "last.json").write_text(json.dumps({**state, "epoch": 1, "stale_epochs": 0}))
    with pytest.raises(InputError, match="has not finished training"):
        make_ensemble([gmm, unfinished], tmp_path / "out")
    result = make_ensemble([gmm, gmm], tmp_path / "nested")
    with pytest.raises(InputError, match="is an ensemble; give its members"):
        make_ensemble([gmm, result.folder], tmp_path / "out")
    with pytest.raises(InputError, match="already holds a run"):
        make_ensemble([gmm, gmm], tmp_path / "nested")
    assert run(["ensemble", str(gmm), "--out", str(tmp_path / "cli")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "at least two" in err
    assert run(["train", str(built[0]["k2"]), "--family", "ensemble"]) == 2
    assert "zoo ensemble" in capsys.readouterr().err
