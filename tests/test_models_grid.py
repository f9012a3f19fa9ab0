"""Every family's grid_log_prob and set_log_prob equal its log_prob row by row."""

import pytest
import torch

from zoo.models import FAMILIES, family_class
from zoo.models.base import DataSpec


def _perturbed(family, K, seed):
    r"""A float64 model of a family on 3-vector conditions, its weights moved off their
    initialisation so that every output depends on them."""
    torch.manual_seed(seed)
    spec = DataSpec(K=K, condition_shape=(3,), lower=(-2.0,) * K, upper=(2.5,) * K)
    model = family_class(family)(spec).double().eval()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    return model


@pytest.mark.parametrize("family", list(FAMILIES))
@pytest.mark.parametrize("K", [1, 2])
def test_grid_log_prob_agrees_with_log_prob(family, K):
    model = _perturbed(family, K, seed=0)
    x = torch.randn(5, 3, dtype=torch.float64)
    eps = 3 * torch.rand(7, K, dtype=torch.float64) - 1.5
    eps[0] = 3.0  # outside the bounds: -inf for the discretized family
    grid = model.grid_log_prob(x, eps)
    rows = model.log_prob(x.repeat_interleave(7, 0), eps.repeat(5, 1)).reshape(5, 7)
    assert grid.shape == (5, 7)
    torch.testing.assert_close(grid, rows, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("family", list(FAMILIES))
@pytest.mark.parametrize("K", [1, 2, 3])
def test_set_log_prob_agrees_with_log_prob(family, K):
    model = _perturbed(family, K, seed=1)
    x = torch.randn(5, 3, dtype=torch.float64)
    # Each condition its own residuals, unlike grid_log_prob's shared ones.
    eps = 3 * torch.rand(5, 7, K, dtype=torch.float64) - 1.5
    eps[2, 0] = 3.0  # outside the bounds: -inf for the discretized family
    sets = model.set_log_prob(x, eps)
    rows = model.log_prob(x.repeat_interleave(7, 0), eps.reshape(35, K)).reshape(5, 7)
    assert sets.shape == (5, 7)
    torch.testing.assert_close(sets, rows, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_encoded_set_log_prob_is_set_log_prob_of_the_encoding(family):
    model = _perturbed(family, 2, seed=2)
    x = torch.randn(4, 3, dtype=torch.float64)
    eps = 3 * torch.rand(4, 6, 2, dtype=torch.float64) - 1.5
    h = model.encode(x)
    assert h.shape == (4, model.features)
    rows = model.log_prob(x.repeat_interleave(6, 0), eps.reshape(24, 2)).reshape(4, 6)
    torch.testing.assert_close(model.encoded_set_log_prob(h, eps), rows, rtol=1e-10, atol=1e-10)


def test_gmm_residual_sets_stay_accurate_in_float32_far_from_the_mixture():
    # At K = 6 the monomials of a residual a hundred scales away cancel in float32 (relative
    # error 7e-4 here); the whitened form the family uses there stays near 1e-5.
    model = _perturbed("gmm", 6, seed=3)
    torch.manual_seed(0)
    x = torch.randn(3, 3, dtype=torch.float64)
    eps = 100 * torch.randn(3, 5, 6, dtype=torch.float64) + 0.5
    exact = model.log_prob(x.repeat_interleave(5, 0), eps.reshape(15, 6)).reshape(3, 5)
    single = model.float().set_log_prob(x.float(), eps.float()).double()
    torch.testing.assert_close(single, exact, rtol=1e-4, atol=0)


def test_gmm_residual_sets_stay_accurate_in_float32_beside_a_narrow_far_gaussian():
    # At K = 2 the sets are scored by monomials: around a Gaussian of deviation 1e-3 eight
    # standard units from the origin their terms reach 1e8 and cancel to about 10, which in
    # float32 left an error of 4 nats; the family takes that product in float64, and errs as
    # its whitened log_prob does, from the float32 rounding of the residuals and means.
    model = _perturbed("gmm", 2, seed=4)
    with torch.no_grad():
        model.head.weight.zero_()
        bias = torch.tensor([8.0, -6.0, 0.5, -13.0, -13.0] * model.components)
        model.head.bias[: bias.numel()] = bias
    z = torch.tensor([8.0, -6.0], dtype=torch.float64) + 3e-3 * torch.randn(3, 5, 2).double()
    eps = model.unstandardise(z)
    x = torch.randn(3, 3, dtype=torch.float64)
    exact = model.log_prob(x.repeat_interleave(5, 0), eps.reshape(15, 2)).reshape(3, 5)
    model.float()
    single = model.set_log_prob(x.float(), eps.float()).double()
    rows = model.log_prob(x.float().repeat_interleave(5, 0), eps.float().reshape(15, 2))
    whitened_error = (rows.double().reshape(3, 5) - exact).abs().max()
    assert exact.abs().max() > 1.0 and whitened_error < 1e-2
    assert (single - exact).abs().max() <= 2 * whitened_error
