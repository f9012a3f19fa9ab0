"""Particle filter: agreement with a Kalman filter, resampling, roughening, tempering, errors."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from zoo.estimators.particle_filter import (
    ParticleFilter,
    effective_sample_size,
    normalise_log_weights,
    systematic_resample,
)

ROOT = Path(__file__).resolve().parents[1]

# A correlated 2-D random walk x' = x + u + w, w ~ N(0, Q), observed as z = x + v, v ~ N(0, R).
M0 = np.array([0.5, -1.0])
P0 = np.array([[0.25, 0.05], [0.05, 0.16]])
Q = np.array([[0.04, 0.01], [0.01, 0.03]])
R = np.array([[0.09, -0.02], [-0.02, 0.06]])


def gaussian_log_likelihood(z, covariance):
    inverse = np.linalg.inv(covariance)
    return lambda x: -0.5 * np.einsum("ni,ij,nj->n", x - z, inverse, x - z)


@pytest.mark.parametrize("max_stages", [1, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_a_kalman_filter_on_a_linear_gaussian_walk(seed, max_stages):
    n = 20_000
    world = np.random.default_rng(100 + seed)
    truth = M0 + np.linalg.cholesky(P0) @ world.standard_normal(2)
    pf = ParticleFilter.from_gaussian(
        M0, P0, n, np.random.default_rng(seed), roughening=0.0, max_stages=max_stages
    )
    mean, covariance = M0.copy(), P0.copy()
    # The Monte-Carlo error carries over from step to step, so the tolerance follows the lowest
    # effective sample size a plain Bayes update would have had so far (the one tempering splits
    # into stages, with no more information than it).
    lowest = np.inf
    stages = []
    for t in range(10):
        u = np.array([0.3, -0.1]) * (t % 3)
        truth = truth + u + np.linalg.cholesky(Q) @ world.standard_normal(2)
        z = truth + np.linalg.cholesky(R) @ world.standard_normal(2)

        pf.predict(u, Q)
        mean, covariance = mean + u, covariance + Q
        gain = covariance @ np.linalg.inv(covariance + R)
        mean = mean + gain @ (z - mean)
        covariance = (np.eye(2) - gain) @ covariance

        log_likelihood = gaussian_log_likelihood(z, R)
        lowest = min(lowest, effective_sample_size(pf.log_weights + log_likelihood(pf.particles)))
        report = pf.update(log_likelihood)
        stages.append(report.stages)
        assert report.likelihood_calls == report.stages <= max_stages

        # Mean: 4 standard errors sqrt(P_dd / ESS), 5 with tempering, whose extra resampling
        # between stages (roughening off, nothing moves the copies) adds its own noise; the
        # relative standard error of a sample covariance is about sqrt(2 / ESS), and 4 of those.
        # Over 100 seeds the worst step reached 3.6 and 4.5 standard errors on the mean.
        errors = 4 if max_stages == 1 else 5
        assert np.all(np.abs(pf.mean - mean) <= errors * np.sqrt(np.diag(covariance) / lowest))
        relative = np.linalg.norm(pf.covariance - covariance) / np.linalg.norm(covariance)
        assert relative <= 4 * np.sqrt(2 / lowest)
        np.testing.assert_allclose(np.exp(pf.log_weights).sum(), 1.0, rtol=1e-12)
    # The tolerances mean something: at most 4 sqrt(2 / 1000) = 18 % on the covariance.
    assert lowest >= 1000
    if max_stages > 1:
        assert max(stages) > 1  # tempering did split some updates


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_proposal_about_the_measurement_reaches_the_kalman_posterior(seed):
    # A measurement 100 times sharper than the prior, 2.5 prior sigmas out: few prior
    # particles land where its likelihood is.
    n, prior, sharp = 4000, 4.0 * np.eye(2), 0.01 * np.eye(2)
    z = np.array([5.0, -1.0])
    mean = prior @ np.linalg.inv(prior + sharp) @ z
    covariance = prior - prior @ np.linalg.inv(prior + sharp) @ prior
    log_likelihood = gaussian_log_likelihood(z, sharp)
    plain = ParticleFilter.from_gaussian(np.zeros(2), prior, n, np.random.default_rng(seed))
    proposed = ParticleFilter.from_gaussian(np.zeros(2), prior, n, np.random.default_rng(seed))
    proposed.propose(z, 4 * sharp, 0.2)
    assert np.isclose(np.exp(proposed.log_weights).sum(), 1.0)
    ess = effective_sample_size(proposed.log_weights + log_likelihood(proposed.particles))
    plain_ess = effective_sample_size(plain.log_weights + log_likelihood(plain.particles))
    assert ess > 20 * plain_ess
    proposed.update(log_likelihood)
    sigma = np.sqrt(np.diag(covariance))
    assert np.all(np.abs(proposed.mean - mean) <= 5 * sigma / np.sqrt(ess))
    np.testing.assert_allclose(np.sqrt(np.diag(proposed.covariance)), sigma, rtol=0.25)


def test_a_proposal_about_a_false_fix_gets_no_weight():
    rng = np.random.default_rng(7)
    pf = ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 2000, rng)
    pf.propose(np.array([30.0, 0.0]), 0.01 * np.eye(2), 0.1)
    far = pf.particles[:, 0] > 20
    assert far.sum() == 200 and pf.weights[far].sum() < 1e-100
    with pytest.raises(ValueError, match=r"proposal fraction must be in \[0, 1\)"):
        pf.propose(np.zeros(2), np.eye(2), 1.0)
    with pytest.raises(ValueError, match=r"proposal mean must be finite of shape \(2,\)"):
        pf.propose(np.zeros(3), np.eye(2), 0.1)


def _far_share(density: float) -> tuple[np.ndarray, np.ndarray, float]:
    rng = np.random.default_rng(7)
    pf = ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 2000, rng)
    lost = pf.propose(np.array([30.0, 0.0]), 0.01 * np.eye(2), 0.1, lost_density=density)
    far = pf.particles[:, 0] > 20
    return pf.particles, lost, float(pf.weights[far].sum())


def test_the_lost_track_hypothesis_gives_a_far_fix_its_share():
    particles, lost, share = _far_share(1e-6)
    far = particles[:, 0] > 20
    # Where the belief is nil, the whole prior density is the hypothesis's; within two sigma
    # of the belief's peak (density at least e^-2 / 2 pi) almost none of it.
    np.testing.assert_allclose(lost[far], 1.0, atol=1e-12)
    near = np.hypot(*particles.T) < 2
    assert near.sum() > 1000 and lost[near].max() < 1e-4
    # The far particles' prior odds against the belief grow as the density (the belief's own
    # tail particles take a little of it too).
    _, _, doubled = _far_share(2e-6)
    odds, doubled_odds = share / (1 - share), doubled / (1 - doubled)
    assert 0 < share < 1e-5
    np.testing.assert_allclose(doubled_odds / odds, 2.0, rtol=1e-3)
    assert _far_share(0.0)[2] < 1e-100

    pf = ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 100, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"lost-track density must be finite and ≥ 0"):
        pf.propose(np.zeros(2), np.eye(2), 0.1, lost_density=-1.0)
    assert not pf.propose(np.zeros(2), np.eye(2), 0.0, lost_density=1e-6).any()


def _fly_stretch(lost_probability: float, seed: int) -> np.ndarray:
    r"""A filter's radial errors over a seeded 1-D-path flight: 0.1 px odometry noise, a
    textureless stretch (frames 10 to 24) in which an unmodelled 0.5 px-a-frame bias drifts it
    7.5 px while its belief stays within tenths, then sharp landmark fixes (0.05 px, with a 5%
    background over the search square, as a TRN likelihood)."""
    rng = np.random.default_rng(seed)
    truth = np.stack([np.arange(40) * 20.0, np.zeros(40)], axis=1)
    pf = ParticleFilter.from_gaussian(truth[0], 0.01 * np.eye(2), 500, rng)
    area = 32.0**2
    errors = []
    for frame in range(40):
        if frame > 0:
            bias = 0.5 if 10 <= frame < 25 else 0.0
            odometry = truth[frame] - truth[frame - 1] + bias + rng.normal(0, 0.1, 2)
            pf.predict(odometry, 0.01 * np.eye(2))
        if not 10 <= frame < 25:
            measured = truth[frame] + rng.normal(0, 0.05, 2)

            def log_likelihood(x, measured=measured):
                d2 = ((x - measured) ** 2).sum(axis=1) / 0.05**2
                sharp = np.log(0.95) - 0.5 * d2 - np.log(2 * np.pi * 0.05**2)
                return 10 * np.logaddexp(sharp, np.log(0.05 / area))

            pf.propose(measured, 0.01 * np.eye(2), 0.2, lost_probability / area)
            pf.update(log_likelihood)
        errors.append(float(np.hypot(*(pf.mean - truth[frame]))))
    return np.array(errors)


@pytest.mark.parametrize("seed", range(3))
def test_a_seeded_flight_reacquires_after_a_textureless_stretch(seed):
    with_hypothesis = _fly_stretch(1e-3, seed)
    without = _fly_stretch(0.0, seed)
    assert with_hypothesis[24] > 5 and without[24] > 5  # drifted over the stretch
    assert with_hypothesis[25] < 0.2 and with_hypothesis[25:].max() < 0.2
    # Without it the fix lies where the belief gives no weight: the filter stays lost.
    assert without[25:].min() > 3


@pytest.mark.parametrize("seed", range(5))
def test_systematic_resample_keeps_expected_counts(seed):
    rng = np.random.default_rng(seed)
    n = 50
    weights = rng.dirichlet(np.full(n, 0.5))
    weights[rng.choice(n, 5, replace=False)] = 0.0
    weights /= weights.sum()
    expected = n * weights
    for draw in range(20):
        indices = systematic_resample(weights, np.random.default_rng([seed, draw]))
        assert indices.shape == (n,) and indices.dtype == np.int64
        assert np.all(np.diff(indices) >= 0)
        counts = np.bincount(indices, minlength=n)
        assert np.all(counts >= np.floor(expected - 1e-9))
        assert np.all(counts <= np.ceil(expected + 1e-9))
        assert np.all(counts[weights == 0] == 0)
    # Unbiased: each count is floor or ceil of N w_i, of variance f (1 - f) <= 1/4 with f the
    # fractional part, so the average over S seeds is within 5 / (2 sqrt(S)) of N w_i.
    seeds = 2000
    average = np.mean(
        [
            np.bincount(systematic_resample(weights, np.random.default_rng(s)), minlength=n)
            for s in range(seeds)
        ],
        axis=0,
    )
    assert np.all(np.abs(average - expected) <= 5 * 0.5 / np.sqrt(seeds))


def test_systematic_resample_degenerate_weights():
    one_hot = np.zeros(7)
    one_hot[3] = 1.0
    assert systematic_resample(one_hot, np.random.default_rng(0)).tolist() == [3] * 7
    # Unnormalised weights are normalised; trailing zeros are never picked.
    weights = np.array([2.0, 2.0, 0.0, 0.0])
    indices = systematic_resample(weights, np.random.default_rng(1))
    assert sorted(indices.tolist()) == [0, 0, 1, 1]
    with pytest.raises(ValueError, match="shape"):
        systematic_resample(np.ones((2, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="non-negative"):
        systematic_resample(np.array([1.0, -0.5]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="positive sum"):
        systematic_resample(np.zeros(3), np.random.default_rng(0))


@pytest.mark.parametrize("n", [1, 2, 17, 1000])
def test_effective_sample_size(n):
    rng = np.random.default_rng(n)
    assert effective_sample_size(np.zeros(n)) == pytest.approx(n, rel=1e-12)
    single = np.full(n, -np.inf)
    single[rng.integers(n)] = -3.0
    assert effective_sample_size(single) == pytest.approx(1.0, rel=1e-12)
    log_weights = rng.normal(0, 3, n)
    ess = effective_sample_size(log_weights)
    assert 1.0 - 1e-12 <= ess <= n + 1e-9
    weights = np.exp(log_weights) / np.exp(log_weights).sum()
    assert ess == pytest.approx(1 / (weights**2).sum(), rel=1e-10)
    for shift in (-1e3, 7.5, 1e3):  # far beyond exp's range: stable
        assert effective_sample_size(log_weights + shift) == pytest.approx(ess, rel=1e-10)


def test_normalise_log_weights():
    log_weights = np.array([1000.0, 1000.0 + np.log(3.0), -np.inf])
    normalised = normalise_log_weights(log_weights)
    np.testing.assert_allclose(np.exp(normalised), [0.25, 0.75, 0.0], rtol=1e-12)
    with pytest.raises(ValueError, match="none is finite"):
        normalise_log_weights(np.full(4, -np.inf))
    with pytest.raises(ValueError, match="NaN"):
        normalise_log_weights(np.array([0.0, np.nan]))


def run(seed, **options):
    pf = ParticleFilter.from_gaussian(
        np.zeros(3), np.diag([1.0, 2.0, 0.5]), 500, np.random.default_rng(seed), **options
    )
    reports = []
    for t in range(5):
        pf.predict(np.array([0.1, 0.0, -0.2]), 0.05 * np.eye(3))
        z = np.array([0.1, -0.1, 0.2]) * t
        reports.append(pf.update(lambda x, z=z: -0.5 * ((x - z) ** 2).sum(axis=1) / 0.04))
    return pf, reports


@pytest.mark.parametrize("options", [{}, {"max_stages": 4}, {"roughening": 0.0}])
def test_seeded_runs_are_bit_identical(options):
    first, reports = run(7, **options)
    second, again = run(7, **options)
    assert np.array_equal(first.particles, second.particles)
    assert np.array_equal(first.log_weights, second.log_weights)
    assert reports == again and any(report.resampled for report in reports)
    other, _ = run(8, **options)
    assert not np.array_equal(first.particles, other.particles)
    # Nothing came from numpy's global state.
    state = np.random.get_state()[1].copy()
    run(7, **options)
    assert np.array_equal(np.random.get_state()[1], state)


TRUTH = np.array([0.7, -0.4])


def sharp(x):
    return -0.5 * ((x - TRUTH) ** 2).sum(axis=1) / 0.1**2


def distinct(pf):
    return len(np.unique(pf.particles, axis=0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_roughening_keeps_particles_apart_under_sharp_likelihoods(seed):
    # 30 Gaussian terms of std 0.1 about the truth: the posterior is about N(truth, 0.1^2 / 30).
    n = 2000
    filters = {
        roughening: ParticleFilter.from_gaussian(
            np.zeros(2), np.eye(2), n, np.random.default_rng(seed), roughening=roughening
        )
        for roughening in (0.2, 0.0)
    }
    for pf in filters.values():
        reports = [pf.update(sharp) for _ in range(30)]
        assert reports[0].resampled
    rough, plain = filters[0.2], filters[0.0]
    # Without roughening, resampling only copies the few particles near the truth.
    assert distinct(plain) < 50 and distinct(rough) > 10 * distinct(plain)
    std = 0.1 / np.sqrt(30)
    assert np.linalg.norm(rough.mean - TRUTH) < 3 * std
    np.testing.assert_allclose(np.sqrt(np.diag(rough.covariance)), std, rtol=0.3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_progressive_correction_reaches_a_sharp_posterior(seed):
    # One update by the product of the 30 terms: tempered stages walk the cloud to the peak.
    def product(x):
        return 30 * sharp(x)

    std = 0.1 / np.sqrt(30)
    pf = ParticleFilter.from_gaussian(
        np.zeros(2), np.eye(2), 2000, np.random.default_rng(seed), max_stages=20
    )
    report = pf.update(product)
    assert 1 < report.stages == report.likelihood_calls <= 20 and report.resampled
    assert np.linalg.norm(pf.mean - TRUTH) < 3 * std
    np.testing.assert_allclose(np.sqrt(np.diag(pf.covariance)), std, rtol=0.4)


@pytest.mark.parametrize("slope", [2.0, 3.0, 5.0])
def test_tempering_exponents_sum_to_one(slope):
    # Particles on {0, 1}, the first tenth at 1, and log p(z | x) = slope * x: without
    # roughening they stay on {0, 1}, and the weight at 1 (the filter's mean) is the posterior
    # probability p = e^slope / (e^slope + 9) only if the stages' exponents sum to 1. The two
    # groups lie in contiguous runs (resampled indices stay sorted), so systematic resampling
    # rounds each group's count to within one: an error of 1 / N per stage.
    n = 100_000
    particles = (np.arange(n) < n // 10).astype(np.float64)[:, None]
    pf = ParticleFilter(
        particles, np.zeros(n), np.random.default_rng(4), roughening=0.0, max_stages=3
    )
    report = pf.update(lambda x: slope * x[:, 0])
    assert report.stages == report.likelihood_calls > 1 and report.resampled
    assert np.isin(pf.particles, [0.0, 1.0]).all()
    posterior = np.exp(slope) / (np.exp(slope) + 9)
    assert abs(pf.mean[0] - posterior) < 4 / n
    # Exponents summing to 1 -+ 1e-3 would move the mean by slope p (1 - p) 1e-3, far more.
    assert slope * posterior * (1 - posterior) * 1e-3 > 10 / n


def test_minus_infinity_is_a_zero_weight():
    pf = ParticleFilter(
        np.arange(6.0)[:, None], np.zeros(6), np.random.default_rng(0), resample_threshold=0.1
    )
    report = pf.update(lambda x: np.where(x[:, 0] < 3, -np.inf, 0.0))
    assert not report.resampled and report.ess_before_resample == pytest.approx(3.0)
    np.testing.assert_allclose(pf.mean, [4.0])
    np.testing.assert_allclose(np.exp(pf.log_weights), [0, 0, 0, 1 / 3, 1 / 3, 1 / 3])


def test_bad_inputs_raise_one_line_errors():
    rng = np.random.default_rng(0)
    pf = ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 10, rng)
    cases = [
        (lambda: pf.update(lambda x: np.full(10, np.nan)), "NaN"),
        (lambda: pf.update(lambda x: np.full(10, np.inf)), r"\+inf"),
        (lambda: pf.update(lambda x: np.full(10, -np.inf)), "every particle has zero likelihood"),
        (lambda: pf.update(lambda x: np.zeros(9)), r"shape \(10,\)"),
        (lambda: pf.update(lambda x: np.zeros((10, 1))), r"shape \(10,\)"),
        (lambda: pf.predict(np.zeros(3), np.eye(2)), r"delta must be of shape \(2,\)"),
        (lambda: pf.predict(np.zeros(2), np.eye(3)), r"covariance must be of shape \(2, 2\)"),
        (lambda: pf.predict(np.zeros(2), np.array([[1.0, 2.0], [0.0, 1.0]])), "symmetric"),
        (lambda: pf.predict(np.zeros(2), -np.eye(2)), "positive semi-definite"),
        (lambda: ParticleFilter(np.zeros(5), np.zeros(5), rng), r"shape \(N, D\)"),
        (lambda: ParticleFilter(np.zeros((5, 2)), np.zeros(4), rng), r"shape \(5,\)"),
        (lambda: ParticleFilter(np.zeros((5, 2)), np.zeros(5), 0), "Generator"),
        (lambda: ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 0, rng), "positive"),
        (lambda: ParticleFilter.from_gaussian(np.zeros((2, 1)), np.eye(2), 5, rng), r"\(D,\)"),
    ]
    for threshold in (0.0, -0.1, 1.5, np.nan):
        cases.append(
            (
                lambda t=threshold: ParticleFilter.from_gaussian(
                    np.zeros(2), np.eye(2), 5, rng, resample_threshold=t
                ),
                r"resample_threshold must be in \(0, 1\]",
            )
        )
    cases += [
        (
            lambda: ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 5, rng, roughening=-1),
            "roughening",
        ),
        (
            lambda: ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 5, rng, max_stages=0),
            "at least 1",
        ),
        (
            lambda: ParticleFilter.from_gaussian(np.zeros(2), np.eye(2), 5, rng, max_stages=1.5),
            "integer",
        ),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match) as error:
            call()
        assert "\n" not in str(error.value)


def test_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None; "
        "import zoo.estimators.particle_filter as pf; "
        "assert 'torch' not in {m for m in sys.modules if sys.modules[m] is not None}; "
        "print(sorted(pf.__all__))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert "ParticleFilter" in result.stdout
