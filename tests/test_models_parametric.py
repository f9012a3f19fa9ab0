r"""Tests for the zoo.models.gaussian, zoo.models.gmm and zoo.models.fixed_gaussian modules."""

import math

import numpy as np
import pytest
import torch
from densities import cell_masses, chi_square_pvalue
from scipy import stats
from scipy.special import logsumexp

from zoo.models.base import DataSpec
from zoo.models.fixed_gaussian import MAX_ITERATIONS, FixedGaussian
from zoo.models.gaussian import Gaussian
from zoo.models.gmm import GaussianMixture

# Bounds on multiples of the integration cells, so the midpoint rule integrates the background
# exactly.
LOWER, UPPER = (-3.0, -2.5, -2.0), (4.0, 3.5, 2.5)

MODELS = {
    "gaussian": lambda spec: Gaussian(spec, width=16, depth=2),
    "gmm": lambda spec: GaussianMixture(spec, width=16, depth=2, components=3),
    "gmm-background": lambda spec: GaussianMixture(spec, 16, 2, components=2, background=True),
    "fixed": lambda spec: FixedGaussian(spec),
    "fixed-background": lambda spec: FixedGaussian(spec, background=True),
}
TRAINABLE = ["gaussian", "gmm", "gmm-background"]


def make_spec(K, condition_shape=(3,)):
    return DataSpec(K=K, condition_shape=condition_shape, lower=LOWER[:K], upper=UPPER[:K])


def make_model(name, K, condition_shape=(3,), seed=0):
    r"""A randomly initialised float64 model with non-trivial normalisation."""
    torch.manual_seed(seed)
    spec = make_spec(K, condition_shape)
    model = MODELS[name](spec)
    rng = np.random.default_rng(seed)
    condition = rng.normal(2.0, 3.0, (500, *condition_shape))
    residual = rng.normal([0.7, -0.4, 0.2][:K], [0.6, 0.9, 0.8][:K], (500, K))
    model.set_normalisation(condition, residual)
    if isinstance(model, FixedGaussian):
        generator = torch.Generator().manual_seed(seed)
        for buffer in (model.mean, model.lower_raw, model.log_d):
            buffer.copy_(0.5 * torch.randn(buffer.shape, generator=generator))
        if model.background:
            model.background_weight.fill_(0.3)
    else:
        # Far from the initialisation's near-uniform weights and near-constant outputs.
        with torch.no_grad():
            model.head.weight.mul_(3.0)
            model.head.bias.add_(0.5 * torch.randn(model.head.bias.shape))
    return model.double().eval()


def conditions(model, batch, seed=1):
    generator = torch.Generator().manual_seed(seed)
    shape = (batch, *model.spec.condition_shape)
    return 2.0 + 3.0 * torch.randn(shape, generator=generator, dtype=torch.float64)


@pytest.mark.parametrize("K", [1, 2])
@pytest.mark.parametrize("name", MODELS)
def test_density_integrates_to_one(name, K):
    model = make_model(name, K)
    masses = cell_masses(model, conditions(model, 3))
    np.testing.assert_allclose(masses.reshape(3, -1).sum(-1), 1.0, rtol=0, atol=1e-8)


@pytest.mark.parametrize("K", [1, 2])
@pytest.mark.parametrize("name", MODELS)
def test_samples_follow_log_prob(name, K):
    model = make_model(name, K)
    x = conditions(model, 2)
    masses = cell_masses(model, x)
    generator = torch.Generator().manual_seed(3)
    samples = model.sample(x, 20_000, generator).numpy()
    for row in range(2):
        assert chi_square_pvalue(samples[row], masses[row], K) > 1e-4


@pytest.mark.parametrize("K", [1, 2, 3])
@pytest.mark.parametrize("name", MODELS)
def test_params_reproduce_log_prob(name, K):
    model = make_model(name, K)
    x = conditions(model, 4)
    rng = np.random.default_rng(2)
    eps = rng.uniform(np.array(LOWER[:K]) - 1, np.array(UPPER[:K]) + 1, (4, K))
    with torch.no_grad():
        params = {key: value.numpy() for key, value in model.params(x).items()}
        log_p = model.log_prob(x, torch.as_tensor(eps)).numpy()
    L, d = params["lower"], params["diagonal"]
    np.testing.assert_allclose(L * d[..., None, :] @ L.swapaxes(-1, -2), params["covariance"])
    np.testing.assert_allclose(params["weight"].sum(-1) + params["background"], 1.0)
    inside = np.all((eps >= LOWER[:K]) & (eps <= UPPER[:K]), -1)
    volume = np.prod(np.subtract(UPPER[:K], LOWER[:K]))
    for b in range(4):
        terms = [
            np.log(w) + stats.multivariate_normal(m, c).logpdf(eps[b])
            for w, m, c in zip(
                params["weight"][b], params["mean"][b], params["covariance"][b], strict=True
            )
        ]
        if inside[b] and params["background"][b] > 0:
            terms.append(np.log(params["background"][b] / volume))
        assert log_p[b] == pytest.approx(logsumexp(terms), abs=1e-9)


@pytest.mark.parametrize("condition_shape", [(3,), (8, 8)])
@pytest.mark.parametrize("K", [1, 2])
@pytest.mark.parametrize("name", TRAINABLE)
def test_gradients_reach_every_parameter(name, K, condition_shape):
    model = make_model(name, K, condition_shape).train()
    x = conditions(model, 8)
    eps = torch.randn(8, K, dtype=torch.float64)
    model.log_prob(x, eps).sum().backward()
    for key, parameter in model.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().max() > 0, key


@pytest.mark.parametrize(("K", "condition_shape"), [(1, (3,)), (2, (3,)), (3, (8, 8))])
@pytest.mark.parametrize("name", MODELS)
def test_shapes_and_dtypes(name, K, condition_shape):
    model = make_model(name, K, condition_shape).float()
    x = conditions(model, 5).float()
    eps = torch.randn(5, K)
    eps[0] = 1e3
    log_p = model.log_prob(x, eps)
    assert log_p.shape == (5,) and log_p.dtype == torch.float32
    assert torch.isfinite(log_p).all()
    samples = model.sample(x, 7)
    assert samples.shape == (5, 7, K) and samples.dtype == torch.float32
    shapes = {key: tuple(value.shape) for key, value in model.params(x).items()}
    N = model.components if isinstance(model, GaussianMixture) else 1
    assert shapes == {
        "weight": (5, N),
        "mean": (5, N, K),
        "covariance": (5, N, K, K),
        "lower": (5, N, K, K),
        "diagonal": (5, N, K),
        "background": (5,),
    }


@pytest.mark.parametrize("name", MODELS)
def test_sampling_is_deterministic_given_the_noise(name):
    model = make_model(name, 2)
    x = conditions(model, 3)
    noise = model.noise(3, 50, torch.Generator().manual_seed(4))
    again = model.noise(3, 50, torch.Generator().manual_seed(4))
    for a, b in zip(noise, again, strict=True):
        assert torch.equal(a, b) and a.dtype == torch.float64
    samples = model.sample_from_noise(x, *noise)
    assert torch.equal(samples, model.sample_from_noise(x, *again))
    assert torch.equal(samples, model.sample(x, 50, torch.Generator().manual_seed(4)))


@pytest.mark.parametrize("name", MODELS)
def test_rebuilds_from_hyperparameters(name):
    model = make_model(name, 2)
    twin = type(model)(model.spec, **model.hyperparameters()).double().eval()
    twin.load_state_dict(model.state_dict())
    x, eps = conditions(model, 4), torch.randn(4, 2, dtype=torch.float64)
    assert torch.equal(twin.log_prob(x, eps), model.log_prob(x, eps))


def test_gmm_hyperparameters_and_validation():
    spec = make_spec(2)
    model = GaussianMixture(spec, width=8, depth=1, components=4, background=True)
    assert model.hyperparameters() == {
        "width": 8,
        "depth": 1,
        "components": 4,
        "background": True,
    }
    for components in (0, -1):
        with pytest.raises(ValueError, match="at least one component"):
            GaussianMixture(spec, components=components)


def test_gmm_components_start_apart():
    model = GaussianMixture(make_spec(2), components=5)
    means = model.params(torch.zeros(1, 3))["mean"][0].detach()
    assert torch.cdist(means, means).add(torch.eye(5)).min() > 0.3


@pytest.mark.parametrize("K", [1, 2])
def test_fixed_gaussian_fits_a_gaussian(K):
    rng = np.random.default_rng(5)
    mean = np.array([0.5, -1.0])[:K]
    covariance = np.array([[1.0, 0.6], [0.6, 2.0]])[:K, :K]
    residual = rng.multivariate_normal(mean, covariance, 20_000)
    model = make_model("fixed", K)
    model.fit(residual)
    params = model.params(torch.zeros(1, 3, dtype=torch.float64))
    np.testing.assert_allclose(params["mean"][0, 0], residual.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        params["covariance"][0, 0],
        np.cov(residual, rowvar=False, bias=True).reshape(K, K),
        rtol=1e-5,
    )
    np.testing.assert_allclose(params["covariance"][0, 0], covariance, atol=0.06)
    assert model.fit_summary["converged"] and model.fit_summary["iterations"] == 0
    log_p = model.log_prob(
        torch.zeros(len(residual), 3, dtype=torch.float64), torch.as_tensor(residual)
    )
    assert log_p.mean().item() == pytest.approx(model.fit_summary["log_likelihood"], abs=1e-5)


def test_fixed_gaussian_em_recovers_the_background():
    rng = np.random.default_rng(6)
    mean, covariance = np.array([3.2, 0.0]), np.array([[0.25, 0.1], [0.1, 0.5]])
    # The Gaussian reaches past the upper bound, where residuals can only be its own.
    gaussian = rng.multivariate_normal(mean, covariance, 16_000)
    background = rng.uniform(LOWER[:2], UPPER[:2], (4_000, 2))
    residual = rng.permutation(np.concatenate([gaussian, background]))
    model = make_model("fixed-background", 2)
    model.fit(residual)
    summary = model.fit_summary
    assert summary["converged"] and 0 < summary["iterations"] < MAX_ITERATIONS
    params = model.params(torch.zeros(1, 3, dtype=torch.float64))
    assert params["background"].item() == pytest.approx(0.2, abs=0.03)
    np.testing.assert_allclose(params["mean"][0, 0], mean, atol=0.03)
    np.testing.assert_allclose(params["covariance"][0, 0], covariance, atol=0.04)
    x = torch.zeros(len(residual), 3, dtype=torch.float64)
    log_p = model.log_prob(x, torch.as_tensor(residual)).mean().item()
    assert log_p == pytest.approx(summary["log_likelihood"], abs=1e-5)
    # Maximum likelihood: no worse than the parameters that made the data.
    volume = np.prod(np.subtract(UPPER[:2], LOWER[:2]))
    inside = np.all((residual >= LOWER[:2]) & (residual <= UPPER[:2]), -1)
    truth = np.log(
        0.8 * stats.multivariate_normal(mean, covariance).pdf(residual) + 0.2 * inside / volume
    )
    assert summary["log_likelihood"] >= truth.mean()


def test_fixed_gaussian_rejects_bad_residuals():
    model = FixedGaussian(make_spec(2))
    for residual in (
        np.zeros((10, 3)),
        np.zeros(10),
        np.zeros((2, 2)),
        np.full((10, 2), math.nan),
    ):
        with pytest.raises(ValueError):
            model.fit(residual)
    with pytest.raises(ValueError, match="singular"):
        model.fit(np.zeros((10, 2)))
