r"""Tests for the zoo.sim.mvsged module."""

import numpy as np
import pytest
from scipy import integrate, stats
from scipy.special import gammainc, gammaincc, gammaln

from zoo.sim import MVSGED, generator_size, rotation_from_generator


def random_mvsged(rng, K, batch=(), skew=0.7, kurtosis=(1.0, 8.0)):
    return MVSGED(
        loc=rng.uniform(-1, 1, (*batch, K)),
        scale=rng.uniform(0.3, 1.0, (*batch, K)),
        skew=rng.uniform(-skew, skew, (*batch, K)),
        kurtosis=np.exp(rng.uniform(*np.log(kurtosis), batch)),
        rotation=rotation_from_generator(
            rng.uniform(-np.pi, np.pi, (*batch, generator_size(K))), K
        ),
    )


def sged_cdf(x, loc, scale, skew, p):
    r"""The SGED's closed-form CDF: each half-axis is a generalised gamma of mass (1 ± λ) / 2."""

    y = x - loc
    lower = (1 - skew) / 2 * gammaincc(1 / p, (np.maximum(-y, 0) / (scale * (1 - skew))) ** p)
    upper = (1 + skew) / 2 * gammainc(1 / p, (np.maximum(y, 0) / (scale * (1 + skew))) ** p)
    return np.where(y < 0, lower, (1 - skew) / 2 + upper)


SGED_CASES = [
    (0.0, 1.0, 0.0, 2.0),
    (0.5, 0.3, 0.95, 1.3),
    (-1.0, 2.0, -0.95, 0.5),
    (0.2, 0.7, 0.6, 8.0),
    (0.0, 0.1, -0.4, 1.0),
]


@pytest.mark.parametrize("seed", range(12))
def test_normalised_1d(seed):
    rng = np.random.default_rng(seed)
    loc, scale = rng.uniform(-2, 2), rng.uniform(0.05, 2)
    skew, p = rng.uniform(-0.95, 0.95), np.exp(rng.uniform(np.log(0.5), np.log(8)))
    d = MVSGED([loc], [scale], [skew], p, [[1.0]])

    def f(x):
        return np.exp(d.log_prob([x]))

    total = (
        integrate.quad(f, -np.inf, loc, limit=200)[0]
        + integrate.quad(f, loc, np.inf, limit=200)[0]
    )
    assert total == pytest.approx(1.0, abs=1e-7)


@pytest.mark.parametrize("loc, scale, skew, p", SGED_CASES)
def test_paper_sged(loc, scale, skew, p):
    d = MVSGED([loc], [scale], [skew], p, [[1.0]])
    eps = np.linspace(-6, 6, 1001)
    e = eps - loc
    expected = (
        np.log(p / (2 * scale))
        - gammaln(1 / p)
        - (np.abs(e) / (scale * (1 + skew * np.sign(e)))) ** p
    )

    np.testing.assert_allclose(d.log_prob(eps[:, None]), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_gaussian(K):
    rng = np.random.default_rng(K)
    loc, scale = rng.normal(size=K), rng.uniform(0.3, 2, K)
    R = rotation_from_generator(rng.uniform(-np.pi, np.pi, generator_size(K)), K)
    d = MVSGED(loc, scale, np.zeros(K), 2.0, R)

    eps = loc + rng.normal(size=(200, K)) * 2
    gaussian = stats.multivariate_normal(loc, R @ np.diag(scale**2 / 2) @ R.T)

    np.testing.assert_allclose(d.log_prob(eps), gaussian.logpdf(eps), rtol=1e-10)


@pytest.mark.parametrize(
    "scale, skew, p, angle",
    [
        ((0.5, 0.3), (0.0, 0.0), 2.0, 0.0),
        ((0.4, 0.8), (0.8, -0.6), 1.0, 0.6),
        ((0.6, 0.3), (-0.9, 0.9), 4.0, -2.0),
        ((0.3, 0.5), (0.5, 0.5), 8.0, 2.5),
    ],
)
def test_normalised_2d(scale, skew, p, angle):
    d = MVSGED([0.3, -0.2], scale, skew, p, rotation_from_generator(np.array([angle])))

    x = np.arange(-12, 12, 0.01) + 0.005
    grid = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1)

    assert np.exp(d.log_prob(grid)).sum() * 0.01**2 == pytest.approx(1.0, abs=2e-4)


@pytest.mark.parametrize("K", [3, 6])
@pytest.mark.parametrize("seed", range(4))
def test_normalised_importance(K, seed):
    r"""Estimates the integral by importance sampling, within 3% (at least four standard errors).

    The proposal is a Student-t (4 degrees of freedom) matched to the density's second moments,
    rather than a wide Gaussian: a Gaussian's tails are lighter than those of a kurtosis p < 2,
    which makes the variance of the weights infinite.
    """

    rng = np.random.default_rng(seed)
    d = random_mvsged(rng, K)
    p = float(d.kurtosis)
    radius = np.exp(gammaln((K + 2) / p) - gammaln(K / p)) / K  # E |u|^2 / K
    spread = 1.5 * d.scale * (1 + np.abs(d.skew)) * np.sqrt(radius)
    q = stats.multivariate_t(
        d.loc, d.rotation @ np.diag(spread**2 / 2) @ d.rotation.T, df=4, seed=rng
    )

    x = q.rvs(400_000)
    w = np.exp(d.log_prob(x) - q.logpdf(x))
    estimate, error = w.mean(), w.std() / np.sqrt(len(w))

    assert error < 0.0075
    assert estimate == pytest.approx(1.0, abs=0.03)


@pytest.mark.parametrize("loc, scale, skew, p", SGED_CASES)
def test_sample_1d(loc, scale, skew, p):
    d = MVSGED(np.full((20_000, 1), loc), [scale], [skew], p, [[1.0]])
    x = d.sample(np.random.default_rng(0))[:, 0]

    assert stats.kstest(x, lambda t: sged_cdf(t, loc, scale, skew, p)).pvalue > 1e-3

    # The closed-form CDF is the integral of the density.
    t = np.linspace(loc - 3, loc + 3, 7)
    integral = [integrate.quad(lambda e: np.exp(d.log_prob([e])[0]), -np.inf, b)[0] for b in t]
    np.testing.assert_allclose(sged_cdf(t, loc, scale, skew, p), integral, atol=1e-7)


def bin_probabilities(log_prob, edges, sub=8):
    r"""Integrates a 2-D density over each cell of a histogram by a midpoint rule."""

    w = np.diff(edges)[0] / sub
    x = edges[0] + w * (np.arange((len(edges) - 1) * sub) + 0.5)
    grid = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1)
    f = np.exp(log_prob(grid)) * w**2
    n = len(edges) - 1
    return f.reshape(n, sub, n, sub).sum(axis=(1, 3))


def chi_square_pvalue(counts, probabilities, outside):
    r"""Chi-square test of histogram counts, pooling cells expected below 5 with the outside."""

    n = counts.sum() + outside
    expected = probabilities.ravel() * n
    keep = expected >= 5
    observed = np.append(counts.ravel()[keep], counts.ravel()[~keep].sum() + outside)
    expected = np.append(expected[keep], n - expected[keep].sum())
    return stats.chisquare(observed, expected).pvalue


@pytest.mark.parametrize(
    "scale, skew, p, angle",
    [
        ((0.5, 0.3), (0.0, 0.0), 2.0, 0.0),
        ((0.4, 0.8), (0.8, -0.6), 1.0, 0.6),
        ((0.6, 0.3), (-0.9, 0.9), 5.0, -2.0),
    ],
)
def test_sample_2d(scale, skew, p, angle):
    d = MVSGED([0.3, -0.2], scale, skew, p, rotation_from_generator(np.array([angle])))
    n = 40_000
    x = MVSGED(np.broadcast_to(d.loc, (n, 2)), scale, skew, p, d.rotation).sample(
        np.random.default_rng(1)
    )

    edges = np.linspace(-3, 3, 31)
    counts = np.histogram2d(x[:, 0], x[:, 1], bins=[edges, edges])[0]
    outside = n - counts.sum()

    assert chi_square_pvalue(counts, bin_probabilities(d.log_prob, edges), outside) > 1e-3


@pytest.mark.parametrize("K", [1, 3, 6])
@pytest.mark.parametrize("seed", range(3))
def test_sample_radius(K, seed):
    r"""The density is a function of :math:`\|u\|^p = \log f(\mu) - \log f(\epsilon)`, which is
    Gamma(K / p, 1); the sign of each y_k is +1 with probability (1 + λ_k) / 2."""

    rng = np.random.default_rng(seed)
    d = random_mvsged(rng, K, skew=0.9, kurtosis=(0.5, 8.0))
    n = 20_000
    big = MVSGED(np.broadcast_to(d.loc, (n, K)), d.scale, d.skew, d.kurtosis, d.rotation)
    x = big.sample(rng)

    t = d.log_prob(d.loc) - d.log_prob(x)
    p = float(d.kurtosis)
    assert stats.kstest(t, stats.gamma(K / p).cdf).pvalue > 1e-3

    y = (x - d.loc) @ d.rotation
    for k in range(K):
        positive = int(np.sum(y[:, k] > 0))
        assert stats.binomtest(positive, n, (1 + d.skew[k]) / 2).pvalue > 1e-3


def test_shapes():
    rng = np.random.default_rng(0)
    d = MVSGED(
        loc=rng.normal(size=(4, 1, 2)),
        scale=np.ones(2),
        skew=np.zeros((3, 2)),
        kurtosis=np.full((4, 3), 2.0),
        rotation=np.eye(2),
    )

    assert d.K == 2
    assert d.batch_shape == (4, 3)
    assert d.sample(rng).shape == (4, 3, 2)
    assert d.sample(rng).dtype == np.float64
    assert d.log_prob(np.zeros(2)).shape == (4, 3)
    assert d.log_prob(np.zeros((5, 1, 1, 2))).shape == (5, 4, 3)

    # broadcasting agrees with evaluating each element on its own
    eps = rng.normal(size=(4, 3, 2))
    lp = d.log_prob(eps)
    for i, j in [(0, 0), (3, 2), (1, 2)]:
        single = MVSGED(
            d.loc[i, j], d.scale[i, j], d.skew[i, j], d.kurtosis[i, j], d.rotation[i, j]
        )
        assert lp[i, j] == pytest.approx(single.log_prob(eps[i, j]), rel=1e-14)

    scalar = MVSGED([0.0], [1.0], [0.0], 2.0, [[1.0]])
    assert scalar.batch_shape == ()
    assert scalar.sample(rng).shape == (1,)
    assert np.shape(scalar.log_prob([0.5])) == ()


def test_deterministic():
    d = random_mvsged(np.random.default_rng(0), 3, batch=(100,))
    a = d.sample(np.random.default_rng(7))
    b = d.sample(np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)


BAD = [
    ({"skew": [[1.2]]}, r"skew must lie in \(-1, 1\), got 1.2"),
    ({"skew": [[-1.0]]}, r"skew must lie in \(-1, 1\), got -1"),
    ({"kurtosis": 0.0}, "kurtosis must be positive, got 0"),
    ({"kurtosis": -2.0}, "kurtosis must be positive, got -2"),
    ({"scale": [[0.0]]}, "scale must be positive, got 0"),
    ({"scale": [[-0.5]]}, "scale must be positive, got -0.5"),
    ({"loc": [[np.nan]]}, "loc must be finite, got nan"),
    ({"rotation": [[[np.inf]]]}, "rotation must be finite, got inf"),
    ({"rotation": [[[2.0]]]}, "rotation must be orthogonal"),
    ({"loc": np.zeros((1, 0))}, r"loc must have shape \(\.\.\., K\) with K >= 1, got \(1, 0\)"),
    ({"loc": 0.0}, r"loc must have shape \(\.\.\., K\) with K >= 1, got \(\)"),
    ({"scale": np.ones((1, 2))}, r"scale must have shape \(\.\.\., 1\), got \(1, 2\)"),
    ({"rotation": np.eye(2)}, r"rotation must have shape \(\.\.\., 1, 1\), got \(2, 2\)"),
    ({"kurtosis": np.ones(3), "loc": np.zeros((2, 1))}, "batch shapes do not broadcast"),
]


@pytest.mark.parametrize("change, message", BAD)
def test_invalid(change, message):
    params = {
        "loc": [[0.0]],
        "scale": [[1.0]],
        "skew": [[0.0]],
        "kurtosis": 2.0,
        "rotation": [[[1.0]]],
    }

    with pytest.raises(ValueError, match=message):
        MVSGED(**{**params, **change})


def test_invalid_eps():
    d = MVSGED(np.zeros(2), np.ones(2), np.zeros(2), 2.0, np.eye(2))

    with pytest.raises(ValueError, match=r"eps must have shape \(\.\.\., 2\), got \(3,\)"):
        d.log_prob(np.zeros(3))


@pytest.mark.parametrize(
    "scale, skew, p, angle",
    [
        ((1.0, 0.4), (0.0, 0.0), 2.0, 0.0),
        ((0.9, 0.5), (0.5, -0.3), 1.2, 0.6),
        ((0.5, 1.2), (-0.8, 0.6), 3.5, -1.1),
    ],
)
def test_moments_are_those_of_the_density(scale, skew, p, angle):
    d = MVSGED(
        np.array([0.3, -0.2]),
        np.array(scale),
        np.array(skew),
        np.array(p),
        rotation_from_generator(np.array([angle]), 2),
    )
    # The moments of the density on a grid of 0.01, which holds all but 1e-4 of its mass.
    x = np.arange(-12, 12, 0.01) + 0.005
    grid = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1).reshape(-1, 2)
    mass = np.exp(d.log_prob(grid)) * 0.01**2
    mean = mass @ grid
    spread = grid - mean
    np.testing.assert_allclose(d.mean, mean, atol=2e-3)
    np.testing.assert_allclose(d.covariance, (spread * mass[:, None]).T @ spread, atol=5e-3)
    if p == 2.0 and not any(skew):
        np.testing.assert_allclose(d.covariance, np.diag(np.square(scale) / 2), atol=1e-12)
