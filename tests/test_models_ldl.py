r"""Tests for the zoo.models.ldl module."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from zoo.models.ldl import (
    LOG_D_BOUNDS,
    ldl_covariance,
    ldl_log_prob,
    ldl_quadratic,
    ldl_sample,
    ldl_scale,
    log_diagonal,
    quadratic_features,
    unit_lower,
)


def random_factors(K, batch, seed=0):
    generator = torch.Generator().manual_seed(seed)
    mean = torch.randn(*batch, K, generator=generator, dtype=torch.float64)
    lower_raw = torch.randn(*batch, K * (K - 1) // 2, generator=generator, dtype=torch.float64)
    log_d = 2 * torch.rand(*batch, K, generator=generator, dtype=torch.float64) - 1.5
    return mean, lower_raw, log_d


@pytest.mark.parametrize("K", [1, 2, 3, 4, 6])
def test_unit_lower(K):
    P = K * (K - 1) // 2
    raw = torch.arange(1, P + 1, dtype=torch.float64).expand(3, P)
    L = unit_lower(raw, K)
    assert L.shape == (3, K, K)
    assert torch.equal(torch.diagonal(L, dim1=-2, dim2=-1), torch.ones(3, K, dtype=L.dtype))
    assert torch.equal(torch.triu(L, 1), torch.zeros_like(L))
    strict = L[:, *np.tril_indices(K, -1)]
    # Every strictly-lower entry is filled once, row by row, the layout forward substitution uses.
    assert torch.equal(strict, raw)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_log_prob_matches_scipy(K):
    mean, lower_raw, log_d = random_factors(K, (5,))
    z = mean + 2 * torch.randn(5, K, dtype=torch.float64)
    L = unit_lower(lower_raw, K)
    covariance = L @ torch.diag_embed(log_d.exp()) @ L.mT
    expected = [
        stats.multivariate_normal(m.numpy(), c.numpy()).logpdf(x.numpy())
        for m, c, x in zip(mean, covariance, z, strict=True)
    ]
    actual = ldl_log_prob(z, mean, lower_raw, log_d)
    np.testing.assert_allclose(actual.numpy(), expected, rtol=0, atol=1e-10)


def test_log_prob_broadcasts_over_components():
    mean, lower_raw, log_d = random_factors(3, (4, 5))
    z = torch.randn(4, 1, 3, dtype=torch.float64)
    actual = ldl_log_prob(z, mean, lower_raw, log_d)
    assert actual.shape == (4, 5)
    expected = ldl_log_prob(z.expand(4, 5, 3), mean, lower_raw, log_d)
    torch.testing.assert_close(actual, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_covariance_and_sample(K):
    mean, lower_raw, log_d = random_factors(K, (2,))
    L = unit_lower(lower_raw, K)
    covariance = ldl_covariance(lower_raw, log_d)
    torch.testing.assert_close(covariance, L @ torch.diag_embed(log_d.exp()) @ L.mT)
    # Sampling is affine in z: the images of the unit vectors are the columns of L sqrt(D).
    basis = torch.eye(K, dtype=torch.float64).expand(2, K, K)
    columns = ldl_sample(mean[:, None], lower_raw[:, None], log_d[:, None], basis) - mean[:, None]
    torch.testing.assert_close(columns.mT @ columns, covariance)

    z = torch.randn(2, 100_000, K, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    samples = ldl_sample(mean[:, None], lower_raw[:, None], log_d[:, None], z)
    for row in range(2):
        np.testing.assert_allclose(
            np.cov(samples[row].numpy(), rowvar=False).reshape(K, K),
            covariance[row].numpy(),
            atol=0.05 * covariance[row].abs().max().item(),
        )
        np.testing.assert_allclose(samples[row].mean(0), mean[row], atol=0.03)


@pytest.mark.parametrize("K", [1, 2, 4])
def test_scale(K):
    _, lower_raw, log_d = random_factors(K, (3,))
    scale = torch.rand(3, K, dtype=torch.float64) + 0.1
    scaled = ldl_covariance(*ldl_scale(lower_raw, log_d, scale))
    expected = scale[..., :, None] * ldl_covariance(lower_raw, log_d) * scale[..., None, :]
    torch.testing.assert_close(scaled, expected)


def test_log_diagonal():
    raw = torch.tensor([-1e4, -50.0, -3.0, 0.0, 2.0, 50.0, 1e4], dtype=torch.float64)
    bounded = log_diagonal(raw)
    assert torch.all(torch.diff(bounded) >= 0)
    assert LOG_D_BOUNDS[0] <= bounded.min() and bounded.max() <= LOG_D_BOUNDS[1]
    torch.testing.assert_close(bounded[2:5], raw[2:5], rtol=0, atol=0.01)
    raw = raw.float().requires_grad_()
    log_diagonal(raw).sum().backward()
    assert torch.all(raw.grad[1:-1] > 0)


@pytest.mark.parametrize("K", [1, 2, 3])
def test_quadratic_coefficients_give_the_ldl_log_density(K):
    generator = torch.Generator().manual_seed(K)
    shape = (4, 5)
    mean = torch.randn(*shape, K, generator=generator, dtype=torch.float64)
    lower_raw = torch.randn(*shape, K * (K - 1) // 2, generator=generator, dtype=torch.float64)
    log_d = torch.randn(*shape, K, generator=generator, dtype=torch.float64)
    z = 3 * torch.randn(*shape, K, generator=generator, dtype=torch.float64)
    quadratic = (quadratic_features(z) * ldl_quadratic(mean, lower_raw, log_d)).sum(-1)
    log_prob = -0.5 * (quadratic + log_d.sum(-1) + K * math.log(2 * math.pi))
    torch.testing.assert_close(log_prob, ldl_log_prob(z, mean, lower_raw, log_d))
