r"""Tests for the zoo.sim.rotation module."""

import numpy as np
import pytest
import scipy.linalg

from zoo.sim import generator_size, rotation_from_generator


def skew_symmetric(g: np.ndarray, K: int) -> np.ndarray:
    A = np.zeros((*g.shape[:-1], K, K))
    i, j = np.triu_indices(K, 1)
    A[..., i, j] = g
    A[..., j, i] = -g
    return A


def test_generator_size():
    assert [generator_size(K) for K in range(1, 7)] == [0, 1, 3, 6, 10, 15]

    with pytest.raises(ValueError, match="K must be at least 1, got 0"):
        generator_size(0)


@pytest.mark.parametrize("K", [1, 2, 3, 4, 5, 6, 8])
def test_special_orthogonal(K):
    rng = np.random.default_rng(K)
    g = rng.uniform(-np.pi, np.pi, (5, 3, generator_size(K)))
    R = rotation_from_generator(g, K)

    assert R.shape == (5, 3, K, K)
    assert R.dtype == np.float64
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(K), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("K", [2, 3, 4, 5, 6, 7])
@pytest.mark.parametrize("scale", [0.0, 1e-9, 0.1, np.pi, 3 * np.pi])
def test_matches_expm(K, scale):
    rng = np.random.default_rng(K)
    g = scale * rng.uniform(-1, 1, (64, generator_size(K)))
    R = rotation_from_generator(g)

    np.testing.assert_allclose(R, scipy.linalg.expm(skew_symmetric(g, K)), rtol=0, atol=1e-12)


def test_closed_forms():
    theta = np.array([0.3, -2.0, np.pi])
    c, s = np.cos(theta), np.sin(theta)
    expected = np.stack([c, s, -s, c], axis=-1).reshape(-1, 2, 2)
    np.testing.assert_allclose(rotation_from_generator(theta[:, None]), expected, atol=1e-15)

    # A rotation about its own axis leaves the axis fixed (Rodrigues).
    g = np.array([0.4, -1.1, 0.7])
    omega = np.array([-g[2], g[1], -g[0]])
    np.testing.assert_allclose(rotation_from_generator(g) @ omega, omega, atol=1e-15)


def test_rows_are_independent():
    rng = np.random.default_rng(0)
    g = rng.uniform(-np.pi, np.pi, (3000, generator_size(6)))
    g[::7] *= 1e-3  # mixed norms, hence mixed squaring counts within one chunk
    R = rotation_from_generator(g)

    for i in (0, 1, 7, 2999):
        np.testing.assert_array_equal(R[i], rotation_from_generator(g[i]))


def test_dimension():
    np.testing.assert_array_equal(
        rotation_from_generator(np.zeros((4, 0)), K=1), np.ones((4, 1, 1))
    )
    assert rotation_from_generator(np.zeros(6)).shape == (4, 4)
    assert rotation_from_generator(np.zeros((0, 15))).shape == (0, 6, 6)

    with pytest.raises(ValueError, match="K = 3 has 3 entries, got 2"):
        rotation_from_generator(np.zeros(2))
    with pytest.raises(ValueError, match="K = 4 has 6 entries, got 3"):
        rotation_from_generator(np.zeros(3), K=4)
