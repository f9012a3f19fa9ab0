r"""Tests for the zoo.sim sources: scalar-, parameter- and image-conditioned."""

import numpy as np
import pytest

from zoo.sim import (
    DEFAULT_RANGES,
    IMAGE_RANGES,
    MMSGED,
    MVSGED,
    Draw,
    ImageConditioned,
    ParameterConditioned,
    ScalarConditioned,
    SGEDRanges,
    condition_names,
    generator_size,
    rotation_from_generator,
)
from zoo.sim.image import PIXEL_FLOOR

SOURCES = {
    "scalar-1": lambda: ScalarConditioned(1, seed=0),
    "scalar-2": lambda: ScalarConditioned(2, seed=1, modes=2),
    "scalar-6": lambda: ScalarConditioned(6, seed=np.random.SeedSequence(2)),
    "parameter-1": lambda: ParameterConditioned(1),
    "parameter-2": lambda: ParameterConditioned(2),
    "parameter-6": lambda: ParameterConditioned(6),
    "image": lambda: ImageConditioned(),
    "image-small": lambda: ImageConditioned(bounds=(-3.0, 5.0), image_size=7),
}


@pytest.fixture(params=list(SOURCES), scope="module")
def source(request):
    return SOURCES[request.param]()


def check_in(x, bounds, log=False):
    low, high = np.log(bounds) if log else bounds
    x = np.log(x) if log else x
    # float32 rounding may step an ulp beyond a bound
    assert np.all(x >= low - 1e-6 * max(1.0, abs(low))), (x.min(), low)
    assert np.all(x <= high + 1e-6 * max(1.0, abs(high))), (x.max(), high)


def test_draw(source):
    n = 5000  # more than a block
    d = source.draw(np.random.default_rng(0), n)
    K = source.K
    M = d.truth["weight"].shape[1]

    assert isinstance(d, Draw)
    assert d.condition.shape == (n, *source.condition_shape)
    assert d.residual.shape == (n, K)
    assert d.condition.dtype == d.residual.dtype == np.float32

    shapes = {
        "weight": (n, M),
        "loc": (n, M, K),
        "scale": (n, M, K),
        "skew": (n, M, K),
        "kurtosis": (n, M),
        "rotation": (n, M, K, K),
        "log_prob": (n,),
    }
    assert {k: v.shape for k, v in d.truth.items()} == shapes
    assert all(d.truth[k].dtype == np.float32 for k in shapes if k != "log_prob")
    assert d.truth["log_prob"].dtype == np.float64
    assert np.all(np.isfinite(d.condition))
    assert np.all(np.isfinite(d.truth["log_prob"]))

    # the stored truth reproduces the stored log-density of the stored residual
    log_prob = MMSGED.from_truth(d.truth).log_prob(d.residual.astype(np.float64))
    np.testing.assert_allclose(log_prob, d.truth["log_prob"], rtol=0, atol=1e-12)

    w = d.truth["weight"]
    assert np.all(w > 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)


def test_ranges(source):
    d = source.draw(np.random.default_rng(1), 2000)
    r, t = source.ranges, d.truth

    check_in(t["loc"], r.loc)
    check_in(t["scale"], r.scale)
    check_in(t["skew"], r.skew)
    check_in(t["kurtosis"], r.kurtosis)

    # few residuals fall outside the default bounds
    assert np.mean(np.any(np.abs(d.residual) > 4, axis=1)) < 0.02


def test_deterministic(source):
    a = source.draw(np.random.default_rng(5), 300)
    b = source.draw(np.random.default_rng(5), 300)
    c = source.draw(np.random.default_rng(6), 300)

    np.testing.assert_array_equal(a.condition, b.condition)
    np.testing.assert_array_equal(a.residual, b.residual)
    for k in a.truth:
        np.testing.assert_array_equal(a.truth[k], b.truth[k])
    assert not np.array_equal(a.residual, c.residual)


def test_empty(source):
    d = source.draw(np.random.default_rng(0), 0)

    assert d.condition.shape == (0, *source.condition_shape)
    assert d.residual.shape == (0, source.K)
    assert d.truth["log_prob"].shape == (0,)

    with pytest.raises(ValueError, match="n must be non-negative"):
        source.draw(np.random.default_rng(0), -1)


@pytest.mark.parametrize("K", [1, 2, 6])
def test_scalar(K):
    s = ScalarConditioned(K, seed=3, modes=3, knots=6)
    d = s.draw(np.random.default_rng(0), 1000)

    # the same seed is the same conditional density
    x = d.condition[:, 0]
    t = ScalarConditioned(K, seed=3, modes=3, knots=6).params_at(x).truth()
    for k, v in t.items():
        np.testing.assert_array_equal(v, d.truth[k])

    assert np.all(np.abs(x) <= 1)
    assert d.condition.shape == (1000, 1)

    # smooth in x: nearby conditions have nearby parameters, distant ones differ
    x = np.linspace(-1, 1, 2001)
    p = s.params_at(x).truth()
    for k, v in p.items():
        step = np.abs(np.diff(v, axis=0)).max()
        span = np.abs(v - v[:1]).max()
        assert step < 0.05 * max(span, 1e-6), k
        if k != "rotation" or K > 1:
            assert span > 0.05, k

    r = SGEDRanges(loc=(-1.0, 1.0), scale=(0.2, 0.3), skew=(-0.1, 0.5), kurtosis=(2.0, 3.0))
    p = ScalarConditioned(K, seed=4, ranges=r).params_at(x).truth()
    check_in(p["loc"], r.loc)
    check_in(p["scale"], r.scale)
    check_in(p["skew"], r.skew)
    check_in(p["kurtosis"], r.kurtosis)
    assert np.all(p["weight"] > 0)
    np.testing.assert_allclose(p["weight"].sum(axis=-1), 1.0, atol=1e-6)


def test_scalar_invalid():
    s = ScalarConditioned(1, seed=0)

    with pytest.raises(ValueError, match=r"x must lie in \[-1, 1\], got 1.5"):
        s.params_at(np.array([0.0, 1.5]))
    with pytest.raises(ValueError, match="modes must be at least 1"):
        ScalarConditioned(1, seed=0, modes=0)
    with pytest.raises(ValueError, match="knots must be at least 2"):
        ScalarConditioned(1, seed=0, knots=1)
    with pytest.raises(ValueError, match="K must be at least 1"):
        ScalarConditioned(0, seed=0)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_parameter_condition(K):
    s = ParameterConditioned(K)
    d = s.draw(np.random.default_rng(0), 500)
    c, t = d.condition, d.truth
    names = condition_names(K)

    assert s.condition_shape == (len(names),)
    assert len(set(names)) == len(names)

    def column(name):
        return c[:, names.index(name)]

    for k in range(K):
        np.testing.assert_array_equal(column(f"loc_{k}"), t["loc"][:, 0, k])
        np.testing.assert_array_equal(column(f"scale_{k}"), t["scale"][:, 0, k])
        np.testing.assert_array_equal(column(f"skew_{k}"), t["skew"][:, 0, k])
    np.testing.assert_array_equal(column("kurtosis"), t["kurtosis"][:, 0])
    np.testing.assert_array_equal(t["weight"], 1.0)

    g = c[:, 3 * K + 1 :].astype(np.float64)
    rotation = rotation_from_generator(g, K).astype(np.float32)
    np.testing.assert_array_equal(rotation, t["rotation"][:, 0])

    check_in(c[:, 3 * K + 1 :], DEFAULT_RANGES.rotation)
    assert generator_size(K) == c.shape[1] - 3 * K - 1


def test_condition_names():
    assert condition_names(1) == ["loc_0", "scale_0", "skew_0", "kurtosis"]
    assert condition_names(3)[-4:] == ["kurtosis", "rotation_01", "rotation_02", "rotation_12"]


@pytest.mark.parametrize("bounds, size", [((-4.0, 4.0), 32), ((-3.0, 5.0), 7), ((-1.0, 1.0), 1)])
def test_image(bounds, size):
    s = ImageConditioned(bounds=bounds, image_size=size)
    d = s.draw(np.random.default_rng(0), 300)
    t = {k: v[:, 0].astype(np.float64) for k, v in d.truth.items() if k != "log_prob"}
    density = MVSGED(t["loc"], t["scale"], t["skew"], t["kurtosis"], t["rotation"])

    low, high = bounds
    centres = low + (np.arange(size) + 0.5) * (high - low) / size
    # pixel (i, j) is at (c_i, c_j): rows follow the first residual dimension
    grid = np.stack(np.meshgrid(centres, centres, indexing="ij"), axis=-1)
    expected = np.exp(density.log_prob(grid[:, :, None]))
    expected = np.moveaxis(expected, -1, 0)

    # below the floor a pixel is 0; float32 rounding may move a pixel at the floor either way
    floor = PIXEL_FLOOR * expected.max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(d.condition - expected) <= 1e-3 * expected + 1.001 * floor + 1e-30)
    assert np.all(d.condition[expected > np.maximum(1.001 * floor, 1e-30)] > 0)
    assert np.all(d.condition[expected < 0.999 * floor] == 0)


def test_image_resolves_density():
    d = ImageConditioned().draw(np.random.default_rng(0), 2000)
    mass = d.condition.sum(axis=(1, 2)) * 0.25**2

    # a Riemann sum over the pixels recovers nearly all of each density
    assert np.median(mass) == pytest.approx(1.0, abs=0.01)


def test_image_invalid():
    with pytest.raises(ValueError, match="K must be 2, got 3"):
        ImageConditioned(K=3)
    with pytest.raises(ValueError, match=r"bounds must satisfy low < high, got \(1.0, -1.0\)"):
        ImageConditioned(bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="image_size must be at least 1"):
        ImageConditioned(image_size=0)

    assert ImageConditioned(ranges=IMAGE_RANGES).K == 2
