r"""Tests for the zoo.sim.mixture module."""

import numpy as np
import pytest
from scipy import integrate, stats
from test_sim_mvsged import bin_probabilities, chi_square_pvalue, sged_cdf

from zoo.sim import MMSGED, MVSGED, generator_size, rotation_from_generator


def random_mmsged(rng, K, M, batch=(), weight=None):
    if weight is None:
        weight = rng.dirichlet(np.ones(M), batch if batch else None)
    return MMSGED(
        weight=weight,
        loc=rng.uniform(-2, 2, (*batch, M, K)),
        scale=rng.uniform(0.2, 0.8, (*batch, M, K)),
        skew=rng.uniform(-0.9, 0.9, (*batch, M, K)),
        kurtosis=np.exp(rng.uniform(np.log(0.7), np.log(8), (*batch, M))),
        rotation=rotation_from_generator(
            rng.uniform(-np.pi, np.pi, (*batch, M, generator_size(K))), K
        ),
    )


@pytest.mark.parametrize("seed", range(4))
def test_normalised_1d(seed):
    m = random_mmsged(np.random.default_rng(seed), K=1, M=3)

    def f(x):
        return np.exp(m.log_prob([x]))

    points = np.sort(m.component.loc[:, 0])
    total = integrate.quad(f, -np.inf, points[0], limit=200)[0]
    total += integrate.quad(f, points[0], points[-1], points=points[1:-1], limit=200)[0]
    total += integrate.quad(f, points[-1], np.inf, limit=200)[0]

    assert total == pytest.approx(1.0, abs=1e-7)


@pytest.mark.parametrize("weight", [[0.2, 0.3, 0.5], [0.0, 0.6, 0.4], [0.5, 0.5, 0.0]])
def test_normalised_2d(weight):
    m = MMSGED(
        weight,
        loc=[[-1.0, 0.5], [1.2, -0.8], [0.3, 1.5]],
        scale=[[0.4, 0.2], [0.3, 0.5], [0.6, 0.3]],
        skew=[[0.7, -0.5], [-0.8, 0.3], [0.2, 0.9]],
        kurtosis=[1.2, 3.0, 8.0],
        rotation=rotation_from_generator(np.array([[0.5], [-2.0], [3.0]])),
    )

    x = np.arange(-10, 10, 0.02) + 0.01
    grid = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1)

    assert np.exp(m.log_prob(grid)).sum() * 0.02**2 == pytest.approx(1.0, abs=2e-4)


def test_log_prob_is_the_weighted_sum():
    rng = np.random.default_rng(1)
    m = random_mmsged(rng, K=3, M=4, batch=(5,), weight=np.tile([0.1, 0.0, 0.6, 0.3], (5, 1)))
    c = m.component
    eps = c.loc[:, 2] + 0.3 * rng.normal(size=(7, 5, 3))

    modes = [
        MVSGED(c.loc[:, i], c.scale[:, i], c.skew[:, i], c.kurtosis[:, i], c.rotation[:, i])
        for i in range(4)
    ]
    total = sum(m.weight[:, i] * np.exp(mode.log_prob(eps)) for i, mode in enumerate(modes))

    # compare where the plain sum does not underflow
    ok = total > 1e-300
    assert ok.mean() > 0.5
    np.testing.assert_allclose(m.log_prob(eps)[ok], np.log(total[ok]), rtol=1e-12)


def test_unused_modes():
    rng = np.random.default_rng(2)
    m = random_mmsged(rng, K=2, M=3, weight=[0.0, 1.0, 0.0])
    c = m.component

    # far-away modes of weight zero change neither the density nor the samples' support
    loc = c.loc.copy()
    loc[[0, 2]] = [[100.0, 100.0], [-100.0, -100.0]]
    far = MMSGED(m.weight, loc, c.scale, c.skew, c.kurtosis, c.rotation)
    eps = rng.normal(size=(50, 2))
    single = MVSGED(c.loc[1], c.scale[1], c.skew[1], c.kurtosis[1], c.rotation[1])

    np.testing.assert_allclose(far.log_prob(eps), single.log_prob(eps), rtol=1e-14)

    n = 10_000
    big = MMSGED(np.broadcast_to(m.weight, (n, 3)), loc, c.scale, c.skew, c.kurtosis, c.rotation)
    assert np.all(np.abs(big.sample(rng)) < 50)


@pytest.mark.parametrize("seed", range(3))
def test_sample_1d(seed):
    rng = np.random.default_rng(seed)
    m = random_mmsged(rng, K=1, M=3)
    c = m.component
    n = 20_000
    big = MMSGED(np.broadcast_to(m.weight, (n, 3)), c.loc, c.scale, c.skew, c.kurtosis, c.rotation)
    x = big.sample(rng)[:, 0]

    def cdf(t):
        t = np.asarray(t)[..., None]
        # a 1-D rotation is +1 here, so each mode is the SGED of its parameters
        modes = sged_cdf(t, c.loc[:, 0], c.scale[:, 0], c.skew[:, 0], c.kurtosis)
        return np.sum(m.weight * modes, axis=-1)

    assert stats.kstest(x, cdf).pvalue > 1e-3


@pytest.mark.parametrize("seed", range(3))
def test_sample_2d(seed):
    rng = np.random.default_rng(seed)
    m = random_mmsged(rng, K=2, M=3)
    c = m.component
    n = 40_000
    big = MMSGED(np.broadcast_to(m.weight, (n, 3)), c.loc, c.scale, c.skew, c.kurtosis, c.rotation)
    x = big.sample(rng)

    edges = np.linspace(-4, 4, 33)
    counts = np.histogram2d(x[:, 0], x[:, 1], bins=[edges, edges])[0]
    outside = n - counts.sum()

    assert chi_square_pvalue(counts, bin_probabilities(m.log_prob, edges), outside) > 1e-3


def test_truth_round_trip():
    rng = np.random.default_rng(3)
    m = random_mmsged(rng, K=2, M=3, batch=(6,))
    truth = m.truth()

    assert list(truth) == ["weight", "loc", "scale", "skew", "kurtosis", "rotation"]
    assert all(v.dtype == np.float32 for v in truth.values())
    assert truth["rotation"].shape == (6, 3, 2, 2)

    truth["log_prob"] = np.zeros(6)  # as a shard stores it, ignored
    r = MMSGED.from_truth(truth)
    eps = rng.normal(size=(6, 2))
    np.testing.assert_allclose(r.log_prob(eps), m.log_prob(eps), rtol=1e-5)

    # a density of float32 parameters survives the round trip exactly
    np.testing.assert_array_equal(MMSGED.from_truth(r.truth()).log_prob(eps), r.log_prob(eps))

    del truth["skew"], truth["rotation"]
    with pytest.raises(ValueError, match="truth lacks 'skew', 'rotation'"):
        MMSGED.from_truth(truth)


def test_shapes():
    rng = np.random.default_rng(4)
    m = random_mmsged(rng, K=3, M=2, batch=(4, 5))

    assert (m.K, m.M, m.batch_shape) == (3, 2, (4, 5))
    assert m.sample(rng).shape == (4, 5, 3)
    assert m.log_prob(np.zeros(3)).shape == (4, 5)
    assert m.log_prob(np.zeros((6, 1, 1, 3))).shape == (6, 4, 5)

    # modes shared by every batch element broadcast against per-element weights
    shared = MMSGED(
        rng.dirichlet([1, 1], 8),
        np.zeros((2, 1)),
        np.ones((2, 1)),
        np.zeros((2, 1)),
        [1.0, 2.0],
        np.ones((2, 1, 1)),
    )
    assert shared.batch_shape == (8,)
    assert shared.sample(rng).shape == (8, 1)
    assert shared.truth()["loc"].shape == (8, 2, 1)


@pytest.mark.parametrize(
    "weight, message",
    [
        ([0.5, 0.6], "weight must sum to 1 along the last axis"),
        ([1.2, -0.2], "weight must be finite and non-negative, got -0.2"),
        ([np.nan, 1.0], "weight must be finite and non-negative, got nan"),
        (1.0, r"weight must have shape \(\.\.\., M\), got \(\)"),
        ([0.2, 0.3, 0.5], "does not broadcast"),
    ],
)
def test_invalid(weight, message):
    with pytest.raises(ValueError, match=message):
        MMSGED(
            weight,
            np.zeros((2, 1)),
            np.ones((2, 1)),
            np.zeros((2, 1)),
            np.ones(2),
            np.ones((2, 1, 1)),
        )


def test_invalid_modes():
    with pytest.raises(ValueError, match=r"skew must lie in \(-1, 1\), got 1"):
        MMSGED(
            [0.5, 0.5],
            np.zeros((2, 1)),
            np.ones((2, 1)),
            [[0.0], [1.0]],
            np.ones(2),
            np.ones((2, 1, 1)),
        )
