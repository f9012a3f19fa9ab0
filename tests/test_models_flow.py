r"""Tests for the zoo.models.flow and zoo.models.spline modules."""

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from zoo.models.base import DataSpec
from zoo.models.flow import COUPLINGS, Flow, coupling_mask
from zoo.models.spline import spline_forward, spline_inverse

MEAN, STD = np.array([0.7, -1.2, 0.3, 2.0, -0.5, 1.0]), np.array([2.5, 0.6, 1.3, 0.8, 3.0, 1.1])


def spec(K, condition_shape=(2,)):
    return DataSpec(K=K, condition_shape=condition_shape, lower=(-10.0,) * K, upper=(10.0,) * K)


def model(K, condition_shape=(2,), scale=0.3, seed=0, **kwargs):
    r"""A random flow with non-trivial normalisation whose zero-initialised heads (the identity
    map) are filled with noise, so that its density is far from the standard normal."""
    torch.manual_seed(seed)
    options = {"width": 32, "depth": 2, "hidden": 32} | kwargs
    f = Flow(spec(K, condition_shape), **options)
    rng = np.random.default_rng(seed)
    residual = rng.normal(MEAN[:K], STD[:K], (100, K))
    f.set_normalisation(rng.normal(1.5, 3.0, (100, *condition_shape)), residual)
    with torch.no_grad():
        for p in f.parameters():
            if not p.any():
                p.normal_(0, scale)
    return f


def conditions(B, condition_shape=(2,), seed=1):
    generator = torch.Generator().manual_seed(seed)
    return 3.0 * torch.randn(B, *condition_shape, generator=generator) + 1.5


def box(K, half_width, points):
    r"""A grid over the residual mean ± ``half_width`` standard deviations, and its spacing."""
    axes = [
        np.linspace(MEAN[k] - half_width * STD[k], MEAN[k] + half_width * STD[k], points)
        for k in range(K)
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, K)
    return torch.as_tensor(grid), axes


def tan_grid(K, points, c=3.0):
    r"""Midpoints of a grid on all of :math:`\mathbb{R}^K`, :math:`\epsilon_k = \mu_k + c \sigma_k
    \tan t_k`, with their quadrature weights: heavy tails are integrated, not truncated."""
    t = -np.pi / 2 + (np.arange(points) + 0.5) * np.pi / points
    axes = [MEAN[k] + c * STD[k] * np.tan(t) for k in range(K)]
    weights = [c * STD[k] * np.pi / points / np.cos(t) ** 2 for k in range(K)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, K)
    weight = np.stack(np.meshgrid(*weights, indexing="ij"), -1).reshape(-1, K).prod(-1)
    return torch.as_tensor(grid), weight


# Every K with each coupling that applies to it.
FLOWS = [(1, "affine"), (2, "affine"), pytest.param(2, "spline", marks=pytest.mark.slow)]
# Composed random splines make sharp densities that a grid resolves only finely; fewer and
# smoother ones stay far from the normal and are integrated to 1e-5 on 600 points an axis.
SMOOTH = {"affine": {}, "spline": {"scale": 0.2, "transforms": 3}}


@pytest.mark.parametrize("K, coupling", FLOWS)
def test_density_integrates_to_one(K, coupling):
    f = model(K, coupling=coupling, **SMOOTH[coupling]).double()
    points, weight = tan_grid(K, 20_000 if K == 1 else {"affine": 250, "spline": 600}[coupling])
    with torch.no_grad():
        for x in conditions(2).double():
            density = f.log_prob(x.expand(len(points), -1), points).exp().numpy()
            assert (density * weight).sum() == pytest.approx(1.0, abs=1e-4)


def test_untrained_flow_is_the_dataset_gaussian():
    f = model(2, scale=0.0)
    eps = torch.randn(8, 2) * torch.tensor(STD[:2]) + torch.tensor(MEAN[:2])
    with torch.no_grad():
        log_prob = f.log_prob(conditions(8), eps.float())
    mean, std = f.residual_mean.double(), f.residual_std.double()
    expected = torch.distributions.Normal(mean, std).log_prob(eps).sum(-1)
    torch.testing.assert_close(log_prob.double(), expected, rtol=1e-5, atol=1e-5)


def test_samples_agree_with_log_prob_1d():
    f = model(1).double()
    x = conditions(1).double()
    points, (axis,) = box(1, 12, 20_001)
    with torch.no_grad():
        density = f.log_prob(x.expand(len(points), -1), points).exp().numpy()
        samples = f.sample(x, 20_000, torch.Generator().manual_seed(0))[0, :, 0].numpy()
    cdf = integrate.cumulative_trapezoid(density, axis, initial=0)
    # The probability integral transform of exact samples is uniform.
    assert stats.kstest(np.interp(samples, axis, cdf / cdf[-1]), "uniform").pvalue > 1e-3


@pytest.mark.parametrize("coupling", COUPLINGS)
def test_samples_agree_with_log_prob_2d(coupling):
    f = model(2, coupling=coupling, **SMOOTH[coupling]).double()
    x = conditions(1).double()
    cells, fine = 8, 16
    points, axes = box(2, 3, cells * fine + 1)
    with torch.no_grad():
        density = f.log_prob(x.expand(len(points), -1), points).exp().numpy()
        samples = f.sample(x, 20_000, torch.Generator().manual_seed(0))[0].numpy()
    density = density.reshape(cells * fine + 1, cells * fine + 1)
    mass = np.zeros((cells, cells))
    for i in range(cells):
        for j in range(cells):
            block = density[i * fine : (i + 1) * fine + 1, j * fine : (j + 1) * fine + 1]
            block = integrate.trapezoid(block, axes[1][j * fine : (j + 1) * fine + 1], axis=1)
            mass[i, j] = integrate.trapezoid(block, axes[0][i * fine : (i + 1) * fine + 1])
    edges = [axis[::fine] for axis in axes]
    counts, *_ = np.histogram2d(samples[:, 0], samples[:, 1], bins=edges)
    expected = np.append(mass.ravel(), 1 - mass.sum()) * len(samples)
    observed = np.append(counts.ravel(), len(samples) - counts.sum())
    keep = expected > 5  # chi-square needs enough expected counts per cell
    rest = [observed[~keep].sum(), expected[~keep].sum()]
    observed, expected = np.append(observed[keep], rest[0]), np.append(expected[keep], rest[1])
    assert stats.chisquare(observed, expected * observed.sum() / expected.sum()).pvalue > 1e-3


@pytest.mark.parametrize("K, coupling", [*FLOWS, (3, "affine"), (3, "spline"), (6, "spline")])
def test_latent_inverts_sampling(K, coupling):
    f = model(K, coupling=coupling).double()
    x = conditions(4).double()
    z = 2.5 * torch.randn(4, 50, K, dtype=torch.float64)  # some beyond the spline interval
    with torch.no_grad():
        eps = f.sample_from_noise(x, z)
        back, _ = f.latent(x.repeat_interleave(50, 0), eps.reshape(-1, K))
    torch.testing.assert_close(back.reshape(4, 50, K), z, rtol=0, atol=1e-6)


@pytest.mark.parametrize("K, coupling", [*FLOWS, (3, "affine"), (3, "spline")])
def test_log_det_is_the_jacobian(K, coupling):
    f = model(K, coupling=coupling).double()
    x = conditions(5).double()
    eps = torch.as_tensor(MEAN[:K] + 3 * STD[:K] * np.random.default_rng(K).normal(size=(5, K)))
    _, log_det = f.latent(x, eps)
    jacobian = torch.autograd.functional.jacobian(lambda e: f.latent(x, e)[0], eps)
    blocks = torch.stack([jacobian[b, :, b, :] for b in range(5)])
    torch.testing.assert_close(log_det, torch.linalg.slogdet(blocks).logabsdet, atol=1e-6, rtol=0)


def raw_spline(shape, bins, seed=0, scale=2.0):
    generator = torch.Generator().manual_seed(seed)
    sizes = (bins, bins, bins - 1)
    return [
        scale * torch.randn(*shape, s, generator=generator, dtype=torch.float64) for s in sizes
    ]


def test_spline_inverse_and_derivative():
    bound, bins = 3.0, 8
    x = torch.linspace(-5, 5, 2001, dtype=torch.float64).requires_grad_()
    raw = raw_spline((), bins)
    y, log_slope = spline_forward(x, *raw, bound)
    (slope,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(log_slope, slope.log())
    back, log_inverse = spline_inverse(y, *raw, bound)
    torch.testing.assert_close(back, x, rtol=0, atol=1e-9)
    torch.testing.assert_close(log_inverse, -log_slope, rtol=0, atol=1e-9)
    assert (torch.diff(y) > 0).all()
    outside = x.abs() > bound
    assert torch.equal(y[outside], x[outside]) and (log_slope[outside] == 0).all()
    assert not torch.allclose(y[~outside], x[~outside], atol=1e-2)


def test_spline_knots_and_edges_are_continuous():
    bound, bins = 2.0, 5
    raw = raw_spline((), bins, seed=1)
    for edge in (-bound, bound):
        x = torch.tensor([edge - 1e-9, edge, edge + 1e-9], dtype=torch.float64)
        y, log_slope = spline_forward(x, *raw, bound)
        torch.testing.assert_close(y, x, rtol=0, atol=1e-8)
        torch.testing.assert_close(
            log_slope, torch.zeros(3, dtype=torch.float64), atol=1e-6, rtol=0
        )


def test_spline_starts_as_identity():
    x = torch.linspace(-6, 6, 101, dtype=torch.float64)
    raw = [torch.zeros(101, s, dtype=torch.float64) for s in (16, 16, 15)]
    y, log_slope = spline_forward(x, *raw, 5.0)
    torch.testing.assert_close(y, x)
    torch.testing.assert_close(log_slope, torch.zeros_like(x))


@pytest.mark.parametrize("K", range(2, 10))
def test_coupling_masks(K):
    masks = torch.stack([coupling_mask(K, i) for i in range(2 * math.ceil(math.log2(K)))])
    assert ((masks == 0) | (masks == 1)).all()
    kept = masks.sum(-1)
    assert ((kept >= 1) & (kept <= K - 1)).all()
    torch.testing.assert_close(masks[0::2] + masks[1::2], torch.ones(len(masks) // 2, K))
    split = (masks[:, :, None] != masks[:, None, :]).any(0)
    assert split.sum() == K * (K - 1)  # every pair of dimensions is split by some coupling


@pytest.mark.parametrize("coupling", COUPLINGS)
@pytest.mark.parametrize("K", [2, 3])
def test_couplings_pass_the_kept_dimensions_through(K, coupling):
    f = model(K, coupling=coupling)
    h = f.encode(conditions(64))
    y = torch.randn(64, K)
    for layer in f.layers[:-1]:
        kept = layer.mask.bool()
        for z in (layer(y, h), layer.inverse(y, h)[0]):
            assert torch.equal(z[:, kept], y[:, kept])
            assert not torch.isclose(z[:, ~kept], y[:, ~kept]).any()


@pytest.fixture
def one_thread():
    r"""Tiny tensors gain nothing from intra-op threads, which only wait on busy cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_one_dimensional_flow_beats_a_gaussian_on_bimodal_data(one_thread):
    rng = np.random.default_rng(0)
    eps = (np.where(rng.random(1000) < 0.5, -2.0, 2.0) + 0.5 * rng.normal(size=1000))[:, None]
    torch.manual_seed(0)
    f = Flow(
        DataSpec(K=1, condition_shape=(1,), lower=(-6.0,), upper=(6.0,)),
        width=32,
        depth=2,
        transforms=2,
    )
    x = torch.zeros(len(eps), 1)
    f.set_normalisation(x.numpy(), eps)
    eps = torch.as_tensor(eps, dtype=torch.float32)
    optimiser = torch.optim.Adam(f.parameters(), lr=1e-2)
    for _ in range(100):
        optimiser.zero_grad()
        loss = -f.log_prob(x, eps).mean()
        loss.backward()
        optimiser.step()
    gaussian = 0.5 * math.log(2 * math.pi * eps.var(unbiased=False).item()) + 0.5
    with torch.no_grad():
        nll = -f.log_prob(x, eps).mean().item()
    assert nll < gaussian - 0.5  # the mixture's entropy is 0.72 nats below the Gaussian's


@pytest.mark.parametrize(
    "K, condition_shape, coupling",
    [(1, (2,), "affine"), (2, (2,), "affine"), (3, (8, 8), "affine"), (2, (2,), "spline")],
)
def test_gradients_reach_every_parameter(K, condition_shape, coupling):
    f = model(K, condition_shape, coupling=coupling)
    x = conditions(16, condition_shape)
    eps = torch.as_tensor(MEAN[:K] + STD[:K] * np.random.default_rng(0).normal(size=(16, K)))
    f.log_prob(x, eps.float()).mean().backward()
    for name, p in f.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("K, condition_shape", [(1, (3,)), (2, (8, 8)), (6, (3,))])
def test_shapes_and_determinism(K, condition_shape):
    f = model(K, condition_shape).eval()
    x = conditions(4, condition_shape)
    with torch.no_grad():
        log_prob = f.log_prob(x, torch.zeros(4, K))
        assert log_prob.shape == (4,) and torch.isfinite(log_prob).all()
        (z,) = f.noise(4, 5, torch.Generator().manual_seed(3))
        assert z.shape == (4, 5, K)
        samples = f.sample_from_noise(x, z)
        assert samples.shape == (4, 5, K)
        torch.testing.assert_close(f.sample_from_noise(x, z), samples, rtol=0, atol=0)
        again = f.sample(x, 5, torch.Generator().manual_seed(3))
    torch.testing.assert_close(again, samples, rtol=0, atol=0)


def test_default_hyperparameters():
    defaults = {
        "width": 128,
        "depth": 3,
        "transforms": 6,
        "hidden": 128,
        "bins": 16,
        "coupling": "affine",
    }
    assert Flow(spec(1)).hyperparameters() == defaults


def test_unknown_coupling_is_refused():
    with pytest.raises(ValueError, match="coupling must be one of affine, spline"):
        Flow(spec(2), coupling="additive")


@pytest.mark.parametrize("K, coupling", FLOWS)
def test_hyperparameters_rebuild_the_model(K, coupling):
    f = model(K, transforms=3, bins=7, coupling=coupling)
    copy = Flow(spec(K), **f.hyperparameters())
    copy.load_state_dict(f.state_dict())
    x, eps = conditions(4), torch.randn(4, K)
    with torch.no_grad():
        torch.testing.assert_close(copy.log_prob(x, eps), f.log_prob(x, eps))
