"""Tempering unfamiliar landmarks: the likelihood's weights, the Gaussian filters' covariances,
and a seeded flight whose unfamiliar stretch is tempered while its familiar frames are not."""

import json
from pathlib import Path

import numpy as np
import pytest

from zoo.cli import run
from zoo.data import build_dataset
from zoo.data.recipe import parse_recipe
from zoo.errors import InputError
from zoo.estimators import FilterSettings, Flight, LandmarkLikelihood, load_flight_recipe
from zoo.estimators.fix import FixSearch
from zoo.estimators.fly import UNFAMILIAR_POWER, fly_model
from zoo.estimators.landmark_mixtures import landmark_mixtures
from zoo.export import export_run
from zoo.runtime import DensityModel
from zoo.training.train import TrainConfig, train

TINY = Path(__file__).resolve().parents[1] / "flights" / "tiny.toml"
SURFACES = {
    "name": "unfamiliar-surfaces",
    "version": "1.0.0",
    "source": "trn-surface",
    "seed": 37,
    "K": 2,
    "shard_rows": 400,
    "splits": {"train": 400, "val": 100, "test": 100},
    "simulator": {},
}
STRETCH = range(4, 8)


@pytest.fixture(scope="module")
def gmm(tmp_path_factory):
    r"""A small gmm on TRN surfaces of the flights' geometry, exported with its score."""
    root = tmp_path_factory.mktemp("unfamiliar")
    data = build_dataset(parse_recipe(SURFACES), root=root / "data", progress=False).folder
    config = TrainConfig(max_epochs=1, batch_size=100, learning_rate=3e-3, warmup_epochs=1)
    options = {"width": 16, "depth": 1, "components": 2, "background": True}
    train(data, "gmm", out=root / "run", config=config, hyperparameters=options, progress=False)
    return export_run(root / "run", root / "export").folder


class _Judged:
    r"""An exported model whose score says every landmark of the frames ``stretch`` (counted
    by the frames that call it) is unfamiliar, and every other one familiar."""

    def __init__(self, model: DensityModel, stretch: range) -> None:
        self._model, self._stretch, self.calls = model, stretch, 0

    def __getattr__(self, name):
        return getattr(self._model, name)

    def encoded_unfamiliarity(self, features):
        frame, self.calls = self.calls, self.calls + 1
        score = self._model.encoded_unfamiliarity(features)
        return np.full_like(score, np.inf if frame in self._stretch else -np.inf)


def _flight():
    flight = Flight.from_recipe(load_flight_recipe(TINY))
    return flight, FixSearch(radius=16.0)


def test_the_frame_weighs_unfamiliar_landmarks_by_the_power(gmm):
    model = DensityModel.load(gmm)
    flight, _ = _flight()
    observation = flight.observe(0, flight.truth[0], model.condition_shape[0])
    hypotheses = flight.truth[0] + np.random.default_rng(0).normal(0, 0.5, (64, 2))
    plain = LandmarkLikelihood(model, 1.0).frame(
        observation.conditions, observation.landmarks, observation.matches
    )
    tempered = LandmarkLikelihood(model, 0.25)
    frame = tempered.frame(observation.conditions, observation.landmarks, observation.matches)
    terms = plain.per_landmark(hypotheses).astype(np.float64)
    unfamiliar = model.encoded_unfamiliarity(plain.features) > model.unfamiliarity_threshold
    np.testing.assert_array_equal(frame.unfamiliar, unfamiliar)
    weights = np.where(unfamiliar, 0.25, 1.0)
    np.testing.assert_allclose(frame(hypotheses), (weights[:, None] * terms).sum(0), rtol=1e-12)
    # Force some landmarks beyond the threshold: exactly those are weighed down.
    forced = np.arange(len(terms)) % 3 == 0
    frame = type(frame)(tempered, plain.features, plain.landmarks, plain.matches, forced)
    want = (np.where(forced, 0.25, 1.0)[:, None] * terms).sum(0)
    np.testing.assert_allclose(frame(hypotheses), want, rtol=1e-12)
    assert frame.unfamiliar_fraction == pytest.approx(forced.mean())
    np.testing.assert_allclose(plain(hypotheses), terms.sum(0), rtol=1e-12)


def test_the_gaussian_filters_widen_unfamiliar_landmarks_by_the_power(gmm):
    model = DensityModel.load(gmm)
    flight, _ = _flight()
    observation = flight.observe(0, flight.truth[0], model.condition_shape[0])
    mixtures = landmark_mixtures(
        model, observation.conditions, observation.landmarks, observation.matches
    )
    unfamiliar = np.arange(len(mixtures)) % 2 == 1
    tempered = mixtures.tempered(unfamiliar, 0.5)
    np.testing.assert_array_equal(
        tempered.covariance[~unfamiliar], mixtures.covariance[~unfamiliar]
    )
    np.testing.assert_allclose(
        tempered.covariance[unfamiliar], 2 * mixtures.covariance[unfamiliar]
    )
    for name in ("weight", "mean", "background", "box_lower", "box_upper"):
        np.testing.assert_array_equal(getattr(tempered, name), getattr(mixtures, name))
    assert mixtures.tempered(unfamiliar, 1.0) is mixtures
    assert mixtures.tempered(np.zeros(len(mixtures), bool), 0.5) is mixtures


@pytest.mark.parametrize("kind", ["particle", "gsf", "ekf"])
def test_a_seeded_flight_tempers_its_unfamiliar_stretch_only(gmm, kind):
    flight, search = _flight()
    assert len(flight.truth) > STRETCH.stop
    model = DensityModel.load(gmm)
    runs = {}
    for power in (1.0, 0.5):
        judged = _Judged(model, STRETCH)
        settings = FilterSettings(particles=100, seed=3, unfamiliar_power=power)
        runs[power] = fly_model(flight, judged, settings, search, filter=kind)
        assert (runs[power].landmarks > 0).all() and judged.calls == len(flight.truth)
    plain, tempered = runs[1.0], runs[0.5]
    stretch = np.zeros(len(flight.truth), bool)
    stretch[list(STRETCH)] = True
    # The stretch is reported unfamiliar, whatever the power; the other frames are not.
    np.testing.assert_array_equal(tempered.unfamiliar, stretch.astype(float))
    np.testing.assert_array_equal(plain.unfamiliar, tempered.unfamiliar)
    # Before the stretch the flights are the same bit for bit; tempering changes its frames.
    before = slice(0, STRETCH.start)
    np.testing.assert_array_equal(plain.filter_estimate[before], tempered.filter_estimate[before])
    np.testing.assert_array_equal(
        plain.filter_covariance[before], tempered.filter_covariance[before]
    )
    first = STRETCH.start
    assert not np.array_equal(plain.filter_covariance[first], tempered.filter_covariance[first])
    if kind != "particle":
        # A wider landmark likelihood leaves a wider posterior.
        assert np.trace(tempered.filter_covariance[first]) > np.trace(
            plain.filter_covariance[first]
        )


def test_flight_results_report_the_unfamiliar_fraction(gmm, tmp_path):
    out = tmp_path / "out"
    arguments = ["fly", str(TINY), "--out", str(out), "--particles", "100", "--model", str(gmm)]
    assert run(arguments) == 0
    results = json.loads((out / "flight.json").read_text())
    assert results["filter"]["unfamiliar_power"] == UNFAMILIAR_POWER
    (model,) = results["models"].values()
    fraction = model["unfamiliar_fraction"]
    assert 0.0 <= fraction["mean"] <= fraction["max"] <= 1.0
    series = model["series"]["unfamiliar"]
    assert len(series) == results["frames"] and all(0.0 <= v <= 1.0 for v in series)


@pytest.mark.parametrize("power", [0.0, -0.5, 1.5, float("nan")])
def test_a_power_out_of_range_is_refused_in_one_line(gmm, tmp_path, capsys, power):
    with pytest.raises(InputError, match=r"power must be in \(0, 1\]"):
        FilterSettings(unfamiliar_power=power)
    with pytest.raises(InputError, match=r"power must be in \(0, 1\]"):
        LandmarkLikelihood(DensityModel.load(gmm), power)
    arguments = ["fly", str(TINY), "--out", str(tmp_path / "o"), "--model", str(gmm)]
    assert run([*arguments, "--unfamiliar-power", str(power)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "power must be in (0, 1]" in err
    assert not (tmp_path / "o" / "flight.json").exists()
