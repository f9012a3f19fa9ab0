"""The landmark likelihood against row-wise log_prob, and the per-frame fix on known maxima."""

import numpy as np
import pytest
from export_cases import exports
from frames import TRUTH, landmark_frame

from zoo.errors import InputError
from zoo.estimators import FixSearch, LandmarkLikelihood, frame_fix
from zoo.runtime import DensityModel


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


@pytest.mark.parametrize(
    "case", ["gmm-image", "gaussian", "discretized", "flow", "fixed-gaussian", "sged-mixture"]
)
def test_likelihood_is_the_sum_of_row_wise_log_prob(built, case):
    model, conditions, positions, matches, particles = landmark_frame(built, case)
    likelihood = LandmarkLikelihood(model)
    got = likelihood.frame(conditions, positions, matches)(particles)
    want = np.zeros(len(particles))
    for condition, position, match in zip(conditions, positions, matches, strict=True):
        eps = (position - particles - match).astype(np.float32)
        want += model.log_prob(np.repeat(condition[None], len(particles), 0), eps)
    assert got.shape == (len(particles),)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    # At the truth, the residuals are the stored ones.
    at_truth = likelihood.residuals(positions, matches, TRUTH[None])[:, 0]
    np.testing.assert_allclose(positions - 0 - matches - TRUTH, at_truth, atol=1e-4)


def test_a_landmark_impossible_everywhere_is_left_out(built):
    model, conditions, positions, matches, particles = landmark_frame(built, "discretized")
    likelihood = LandmarkLikelihood(model)
    kept = likelihood.frame(conditions[1:], positions[1:], matches[1:])(particles)
    # Landmark 0 now matched 50 px away: beyond the bounds [-4, 4] under every hypothesis.
    matches = matches.copy()
    matches[0] += 50.0
    frame = likelihood.frame(conditions, positions, matches)
    assert np.isneginf(frame.per_landmark(particles)[0]).all()
    np.testing.assert_allclose(frame(particles), kept)


def test_models_that_do_not_fit_are_refused(built):
    _, exported = built
    with pytest.raises(InputError, match="K = 1 residuals; landmark matches have K = 2"):
        LandmarkLikelihood(DensityModel.load(exported["flow-k1"].folder))
    likelihood = LandmarkLikelihood(DensityModel.load(exported["gmm-image"].folder))
    with pytest.raises(InputError, match="takes 8×8 conditions, but landmark matches are"):
        likelihood.check_surfaces()


class _Analytic:
    r"""A density of known form for the fix: each landmark a Gaussian of its own scale in the
    centre and a broad Gaussian tail, weights (1 - tail, tail)."""

    K, model_id, folder = 2, "analytic", "analytic"
    graphs = ("encode", "encoded_set_log_prob")
    condition_shape = (1,)

    def __init__(self, tail):
        self.tail = tail

    def encode(self, x):
        return x  # the scale of each landmark's density

    def encoded_set_log_prob(self, features, eps):
        sigma = features[:, 0, None].astype(np.float64)
        squared = (eps.astype(np.float64) ** 2).sum(-1)
        core = -0.5 * squared / sigma**2 - np.log(2 * np.pi * sigma**2)
        if not self.tail:
            return core
        broad = -0.5 * squared / 100.0 - np.log(2 * np.pi * 100.0)
        return np.logaddexp(np.log1p(-self.tail) + core, np.log(self.tail) + broad)


def test_fix_finds_the_weighted_mean_of_gaussian_landmarks():
    rng = np.random.default_rng(3)
    L, truth = 30, np.array([1000.3, 2000.7])
    sigma = rng.uniform(0.05, 0.5, L)
    positions = rng.uniform(0, 4000, (L, 2))
    residuals = rng.normal(0, 1, (L, 2)) * sigma[:, None]
    matches = positions - truth - residuals
    likelihood = LandmarkLikelihood(_Analytic(tail=0.0))
    predicted = truth + [6.2, -9.4]
    fix = frame_fix(likelihood.frame(sigma[:, None], positions, matches), predicted)
    # The maximiser of a sum of isotropic Gaussians: the precision-weighted mean.
    own = positions - matches
    weights = 1 / sigma**2
    want = (weights[:, None] * own).sum(0) / weights.sum()
    np.testing.assert_allclose(fix.position, want, atol=1 / 512)
    assert fix.hypotheses == 17 * 17 + L + 5 * 9 * 9


def test_fix_ignores_outliers_that_a_heavy_tail_explains():
    rng = np.random.default_rng(4)
    L, truth = 30, np.array([512.0, 640.0])
    positions = rng.uniform(0, 2000, (L, 2))
    residuals = rng.normal(0, 0.1, (L, 2))
    residuals[:9] = rng.uniform(-15, 15, (9, 2))  # 30% false matches
    matches = positions - truth - residuals
    sigma = np.full((L, 1), 0.1)
    frame = LandmarkLikelihood(_Analytic(tail=0.3)).frame(sigma, positions, matches)
    fix = frame_fix(frame, truth)
    inliers = (positions - matches)[9:].mean(0)
    assert np.linalg.norm(fix.position - inliers) < 0.02
    # Without the tail the outliers drag the fix far from the inliers.
    frame = LandmarkLikelihood(_Analytic(tail=0.0)).frame(sigma, positions, matches)
    plain = frame_fix(frame, truth)
    assert np.linalg.norm(plain.position - inliers) > 0.5


def test_fix_search_checks_its_settings():
    with pytest.raises(ValueError, match="need 0 < step <= radius"):
        FixSearch(radius=1.0, step=2.0)
    with pytest.raises(ValueError, match="fine_points odd"):
        FixSearch(fine_points=4)
