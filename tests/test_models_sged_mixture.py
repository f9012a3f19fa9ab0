r"""Tests for the zoo.models.sged_mixture and zoo.models.special modules."""

import math

import numpy as np
import pytest
import torch
from densities import cell_masses, chi_square_pvalue
from scipy import stats
from scipy.special import gammaln

from zoo.models import family_class
from zoo.models.base import DataSpec
from zoo.models.sged_mixture import KURTOSIS_BOUNDS, SKEW_BOUND, SGEDMixture, givens_rotation
from zoo.models.special import log_gamma
from zoo.sim import MMSGED

# Bounds on multiples of the integration cells, so the midpoint rule integrates the background
# exactly.
LOWER, UPPER = (-3.0, -2.5, -2.0, -3.0, -2.5, -2.0), (4.0, 3.5, 2.5, 4.0, 3.5, 2.5)


def make_model(K, background=True, seed=0, condition_shape=(3,), dtype=torch.float64):
    r"""A randomly initialised model far from its initial outputs, with unequal residual
    deviations per axis."""
    torch.manual_seed(seed)
    spec = DataSpec(K=K, condition_shape=condition_shape, lower=LOWER[:K], upper=UPPER[:K])
    model = SGEDMixture(spec, width=16, depth=2, components=3, background=background)
    rng = np.random.default_rng(seed)
    condition = rng.normal(2.0, 3.0, (500, *condition_shape))
    residual = rng.normal(0.3, np.linspace(0.5, 1.1, K), (500, K))
    model.set_normalisation(condition, residual)
    with torch.no_grad():
        model.head.weight.mul_(3.0)
        model.head.bias.add_(0.5 * torch.randn(model.head.bias.shape))
    return model.to(dtype).eval()


def conditions(batch, seed=1, dtype=torch.float64):
    generator = torch.Generator().manual_seed(seed)
    return 2.0 + 3.0 * torch.randn(batch, 3, generator=generator, dtype=dtype)


def simulator_log_prob(params, eps, lower, upper):
    r"""The log density of a model's ``params`` with :class:`zoo.sim.MMSGED` and the
    background, in float64."""
    params = {key: np.asarray(value, dtype=np.float64) for key, value in params.items()}
    background = params.pop("background")
    weight = params.pop("weight")
    mixture = MMSGED(weight / weight.sum(-1, keepdims=True), **params)
    inside = np.all((eps >= lower) & (eps <= upper), -1)
    uniform = inside / np.prod(np.subtract(upper, lower))
    return np.log((1 - background) * np.exp(mixture.log_prob(eps)) + background * uniform)


def test_log_gamma_matches_scipy_over_every_shape():
    # Every K / p the family can need, and far beyond it on both sides.
    lower, upper = KURTOSIS_BOUNDS
    x = np.concatenate(
        [np.geomspace(1 / upper, 6 / lower, 5000), np.geomspace(1e-4, 1e4, 5000), [1.0, 2.0]]
    )
    ours = log_gamma(torch.as_tensor(x)).numpy()
    truth = gammaln(x)
    assert np.all(np.abs(ours - truth) <= 1e-6 * np.maximum(1.0, np.abs(truth)))
    np.testing.assert_allclose(ours, truth, rtol=0, atol=1e-10)


def test_log_gamma_has_the_true_gradient():
    x = torch.linspace(0.1, 12.0, 50, dtype=torch.float64, requires_grad=True)
    log_gamma(x).sum().backward()
    torch.testing.assert_close(x.grad, torch.digamma(x.detach()), rtol=0, atol=1e-9)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_givens_rotation_is_a_rotation(K):
    angles = torch.randn(4, 5, K * (K - 1) // 2, dtype=torch.float64)
    R = givens_rotation(angles, K)
    assert R.shape == (4, 5, K, K)
    eye = torch.eye(K, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R.mT @ R, eye, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(4, 5, dtype=torch.float64))


def test_givens_rotation_in_the_plane():
    angle = torch.tensor([[0.3]], dtype=torch.float64)
    c, s = math.cos(0.3), math.sin(0.3)
    want = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    torch.testing.assert_close(givens_rotation(angle, 2)[0], want)


@pytest.mark.parametrize("background", [False, True])
@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_density_is_the_simulators(K, background):
    model = make_model(K, background)
    x = conditions(64)
    rng = np.random.default_rng(2)
    eps = rng.uniform(np.array(LOWER[:K]) - 1, np.array(UPPER[:K]) + 1, (64, K))
    with torch.no_grad():
        params = {key: value.numpy() for key, value in model.params(x).items()}
        log_p = model.log_prob(x, torch.as_tensor(eps)).numpy()
        single = model.float().log_prob(x.float(), torch.as_tensor(eps).float()).double().numpy()
    truth = simulator_log_prob(params, eps, LOWER[:K], UPPER[:K])
    np.testing.assert_allclose(log_p, truth, rtol=0, atol=1e-9)
    # float32 keeps float32's precision, rounding of the parameters included.
    np.testing.assert_allclose(single, truth, rtol=1e-5, atol=1e-5)
    assert (params["kurtosis"] >= KURTOSIS_BOUNDS[0]).all()
    assert (params["kurtosis"] <= KURTOSIS_BOUNDS[1]).all()
    assert (np.abs(params["skew"]) < SKEW_BOUND).all()
    np.testing.assert_allclose(params["weight"].sum(-1) + params["background"], 1.0)
    assert (params["background"] > 0).all() == background


@pytest.mark.parametrize(("K", "cell", "tolerance"), [(1, 1e-3, 1e-6), (2, 0.02, 1e-4)])
@pytest.mark.parametrize("background", [False, True])
def test_density_integrates_to_one(K, cell, tolerance, background):
    # Fine cells: the peak of a component of p < 1 is a cusp the midpoint rule resolves slowly.
    model = make_model(K, background)
    centres = torch.arange(-15 + cell / 2, 15, cell, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(*[centres] * K, indexing="ij"), -1).reshape(-1, K)
    with torch.no_grad():
        mass = model.grid_log_prob(conditions(3), grid).exp().sum(-1) * cell**K
    torch.testing.assert_close(mass, torch.ones(3, dtype=torch.float64), rtol=0, atol=tolerance)


@pytest.mark.parametrize("K", [1, 2])
@pytest.mark.parametrize("background", [False, True])
def test_samples_follow_log_prob(K, background):
    model = make_model(K, background)
    x = conditions(2)
    masses = cell_masses(model, x)
    samples = model.sample(x, 20_000, torch.Generator().manual_seed(3)).numpy()
    for row in range(2):
        assert chi_square_pvalue(samples[row], masses[row], K) > 1e-4


def test_probability_integral_transform_is_uniform():
    # At K = 1 the CDF of log_prob, integrated on a fine grid, maps samples to uniforms.
    model = make_model(1, background=False)
    x = conditions(3)
    grid = torch.linspace(-30, 30, 120_001, dtype=torch.float64)
    samples = model.sample(x, 5000, torch.Generator().manual_seed(5))
    with torch.no_grad():
        for row in range(3):
            density = model.log_prob(x[row].expand(len(grid), 3), grid[:, None]).exp().numpy()
            cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * 5e-4)])
            assert cdf[-1] == pytest.approx(1.0, abs=1e-6)
            pit = np.interp(samples[row, :, 0].numpy(), grid.numpy(), cdf)
            assert stats.kstest(pit, "uniform").pvalue > 1e-3


def test_sampling_is_deterministic_given_the_generator():
    model = make_model(2)
    x = conditions(3)
    first = model.sample(x, 50, torch.Generator().manual_seed(4))
    assert torch.equal(first, model.sample(x, 50, torch.Generator().manual_seed(4)))
    assert first.shape == (3, 50, 2)


@pytest.mark.parametrize("condition_shape", [(3,), (8, 8)])
def test_gradients_reach_every_parameter(condition_shape):
    model = make_model(2, condition_shape=condition_shape, dtype=torch.float32).train()
    x = torch.randn(16, *condition_shape)
    eps = torch.randn(16, 2)
    # A residual exactly at a location: the norm's floor keeps the gradient finite there.
    eps[0] = model.params(x[:1])["loc"][0, 0].detach()
    model.log_prob(x, eps).sum().backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_a_far_narrow_box_like_component_keeps_gradients_finite():
    # One component as narrow and as box-like as the bounds allow: ||u||^p of a residual far
    # from it overflows float32, which must not reach the gradients through its zero weight.
    model = make_model(2, dtype=torch.float32).train()
    K, per = 2, sum(model.sizes)
    with torch.no_grad():
        model.head.weight.zero_()
        component = model.head.bias[:per]
        component[K : 2 * K] = -40.0  # log-scales at their floor
        component[-1] = 40.0  # the shape at its ceiling
    x = torch.randn(8, 3)
    eps = torch.full((8, 2), 3.9)
    loss = -model.log_prob(x, eps).mean()
    loss.backward()
    assert torch.isfinite(loss)
    for name, parameter in model.named_parameters():
        assert torch.isfinite(parameter.grad).all(), name


def test_grid_and_set_log_prob_agree_with_log_prob():
    model = make_model(2)
    x = conditions(4)
    grid = torch.randn(7, 2, dtype=torch.float64)
    sets = torch.randn(4, 7, 2, dtype=torch.float64)
    with torch.no_grad():
        each = torch.stack([model.log_prob(x, g.expand(4, 2)) for g in grid], -1)
        torch.testing.assert_close(model.grid_log_prob(x, grid), each)
        own = torch.stack([model.log_prob(x, sets[:, g]) for g in range(7)], -1)
        torch.testing.assert_close(model.set_log_prob(x, sets), own)


def test_normalisation_shares_one_residual_scale():
    model = make_model(3)
    assert torch.all(model.residual_std == model.residual_std[0])
    assert model.residual_std[0] == pytest.approx(
        math.sqrt(np.mean(np.square([0.5, 0.8, 1.1]))), rel=0.1
    )


def test_components_start_gaussian_and_apart():
    spec = DataSpec(K=2, condition_shape=(3,), lower=LOWER[:2], upper=UPPER[:2])
    model = SGEDMixture(spec, width=16, depth=1, components=4)
    with torch.no_grad():
        model.head.weight.zero_()
        log_weight, loc, *_, kurtosis = model.mixture(torch.zeros(1, 3))
    torch.testing.assert_close(kurtosis, torch.full((1, 4), 2.0))
    assert torch.cdist(loc[0], loc[0]).add(torch.eye(4)).min() > 0.3


def test_rebuilds_from_hyperparameters_and_rejects_bad_ones():
    model = make_model(2)
    again = family_class("sged-mixture")(model.spec, **model.hyperparameters())
    assert again.hyperparameters() == {
        "width": 16,
        "depth": 2,
        "components": 3,
        "background": True,
    }
    with pytest.raises(ValueError, match="at least one component"):
        SGEDMixture(model.spec, components=0)
