"""The Stone Soup measurement model: the same weights as zoo.estimators, noise, bad input."""

import numpy as np
import pytest
from export_cases import exports
from frames import landmark_frame

from zoo.errors import InputError
from zoo.estimators import LandmarkLikelihood, normalise_log_weights

pytest.importorskip("stonesoup", reason="the stonesoup extra is not installed")

from stonesoup.types.array import StateVectors  # noqa: E402
from stonesoup.types.detection import Detection  # noqa: E402
from stonesoup.types.hypothesis import SingleHypothesis  # noqa: E402
from stonesoup.types.prediction import ParticleStatePrediction  # noqa: E402
from stonesoup.types.state import State  # noqa: E402
from stonesoup.updater.particle import ParticleUpdater  # noqa: E402

from zoo.estimators.stonesoup import LearnedMeasurementModel  # noqa: E402


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _prediction(particles, velocity=False):
    r"""A uniformly weighted particle prediction; with ``velocity`` the state is
    (x, vx, y, vy) and the position is components 0 and 2."""
    vectors = particles.T
    if velocity:
        vectors = np.stack([particles[:, 0], np.ones(len(particles)), particles[:, 1],
                            -np.ones(len(particles))])  # fmt: skip
    n = len(particles)
    return ParticleStatePrediction(StateVectors(vectors), log_weight=np.full(n, -np.log(n)))


@pytest.mark.parametrize("case", ["gmm", "flow", "fixed-gaussian", "sged-mixture", "discretized"])
def test_a_particle_update_gives_the_weights_of_zoo_estimators(built, case):
    model, conditions, positions, matches, particles = landmark_frame(
        built, case, landmarks=7, hypotheses=300
    )
    measurement_model = LearnedMeasurementModel.for_landmarks(model, conditions, positions)
    detection = Detection(matches.reshape(-1, 1), measurement_model=measurement_model)
    posterior = ParticleUpdater(None).update(SingleHypothesis(_prediction(particles), detection))
    frame = LandmarkLikelihood(model).frame(conditions, positions, matches)
    want = normalise_log_weights(frame(particles))
    got = np.asarray(posterior.log_weight, dtype=np.float64)
    finite = np.isfinite(want)
    assert finite.sum() > 0 and np.array_equal(np.isfinite(got), finite)
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-5, atol=1e-4)


def test_the_mapping_picks_the_position_out_of_a_larger_state(built):
    model, conditions, positions, matches, particles = landmark_frame(built, "gmm")
    plain = LearnedMeasurementModel.for_landmarks(model, conditions, positions)
    moving = LearnedMeasurementModel.for_landmarks(
        model, conditions, positions, ndim_state=4, mapping=(0, 2)
    )
    detection = Detection(matches.reshape(-1, 1))
    want = plain.logpdf(detection, _prediction(particles))
    got = moving.logpdf(detection, _prediction(particles, velocity=True))
    assert got.shape == (len(particles),) and got.dtype == np.float64
    np.testing.assert_array_equal(got, want)
    # One state: a float, the log of pdf.
    one = State(particles[0].reshape(2, 1))
    assert plain.logpdf(detection, one) == pytest.approx(want[0])
    assert float(plain.pdf(detection, one)) == pytest.approx(np.exp(want[0]), rel=1e-9)
    assert plain.ndim_meas == 2 * len(conditions) == plain.ndim


def test_noise_is_the_negated_residual_samples_of_the_model(built):
    model, conditions, positions, matches, particles = landmark_frame(built, "gmm")
    measurement_model = LearnedMeasurementModel.for_landmarks(model, conditions, positions, seed=5)
    noise = np.asarray(measurement_model.rvs(num_samples=4))
    residuals = model.sample(conditions, 4, np.random.default_rng(5))  # (L, 4, 2)
    assert noise.shape == (2 * len(conditions), 4)
    np.testing.assert_allclose(noise, -residuals.transpose(0, 2, 1).reshape(-1, 4))
    # A noisy measurement is the prediction less the residual: predicted minus measured.
    state = State(particles[0].reshape(2, 1))
    predicted = np.asarray(measurement_model.function(state))
    np.testing.assert_allclose(predicted.reshape(-1, 2), positions - particles[0])
    measured = measurement_model.function(state, noise=noise[:, :1])
    np.testing.assert_allclose(predicted - measured, -noise[:, :1])


def test_bad_input_is_refused_in_one_line(built):
    model, conditions, positions, matches, particles = landmark_frame(built, "gmm")
    with pytest.raises(InputError, match=r"condition must have shape \(B, 1\)"):
        LearnedMeasurementModel.for_landmarks(model, conditions[:, None], positions)
    with pytest.raises(InputError, match=r"landmarks must have shape \(6, 2\)"):
        LearnedMeasurementModel.for_landmarks(model, conditions, positions[:4])
    measurement_model = LearnedMeasurementModel.for_landmarks(model, conditions, positions)
    with pytest.raises(InputError, match="the measurement must be 12 long"):
        measurement_model.logpdf(Detection(matches[:3].reshape(-1, 1)), _prediction(particles))
    wrong = LearnedMeasurementModel(
        ndim_state=2, mapping=(0, 1), density=model, conditions=conditions,
        predict=lambda position: position.T[None],
    )  # fmt: skip
    with pytest.raises(InputError, match=r"predict must return shape \(6, 9, 2\)"):
        wrong.logpdf(Detection(matches.reshape(-1, 1)), _prediction(particles))
    _, exported = built
    sged = LearnedMeasurementModel.for_landmarks(
        exported["sged-mixture"].folder, conditions, positions
    )
    assert np.asarray(sged.rvs(2)).shape == (12, 2)
