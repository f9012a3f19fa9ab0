r"""Tests for the zoo.models.discretized module."""

import numpy as np
import pytest
import torch
from scipy import stats

from zoo.models.base import DataSpec
from zoo.models.discretized import DEFAULT_BINS, Discretized

# Ranges of 8: with 8 or 16 bins every bin edge is exact in float32, so the numpy reference
# agrees on the edges themselves.
LOWER, UPPER = (-3.0, -5.0, -2.0), (5.0, 3.0, 6.0)


def spec(K, condition_shape=(2,)):
    return DataSpec(K=K, condition_shape=condition_shape, lower=LOWER[:K], upper=UPPER[:K])


def model(K, bins=None, condition_shape=(2,), seed=0):
    r"""A random model whose conditions and residuals have non-trivial normalisation."""
    torch.manual_seed(seed)
    m = Discretized(spec(K, condition_shape), width=32, depth=2, bins=bins)
    rng = np.random.default_rng(seed)
    shape = (100, *condition_shape)
    m.set_normalisation(rng.normal(1.5, 3.0, shape), rng.normal(0.7, 2.5, (100, K)))
    return m


def conditions(m, B, seed=1):
    generator = torch.Generator().manual_seed(seed)
    return 3.0 * torch.randn(B, *m.spec.condition_shape, generator=generator) + 1.5


def grid(K, bins, per_bin):
    r"""Cell midpoints of a grid with ``per_bin`` cells per bin over the bounds, and a cell's
    volume."""
    lower, upper = np.array(LOWER[:K]), np.array(UPPER[:K])
    step = (upper - lower) / (bins * per_bin)
    axes = [lower[k] + (np.arange(bins * per_bin) + 0.5) * step[k] for k in range(K)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, K)
    return torch.as_tensor(points, dtype=torch.float32), step.prod()


@pytest.mark.parametrize("K, bins", [(1, 16), (2, 8)])
def test_density_integrates_to_one(K, bins):
    m = model(K, bins)
    points, volume = grid(K, bins, per_bin=3)
    with torch.no_grad():
        for x in conditions(m, 3):
            density = m.log_prob(x.expand(len(points), -1), points).exp()
            assert density.sum().item() * volume == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("K, bins", [(1, 16), (2, 8), (3, 4)])
def test_log_prob_is_bin_probability_over_volume(K, bins):
    m = model(K, bins)
    centres, _ = grid(K, bins, per_bin=1)
    x = conditions(m, 1)
    with torch.no_grad():
        log_prob = m.log_prob(x.expand(len(centres), -1), centres)
        expected = m.bin_probs(x).reshape(-1).log() - m.bin_width.log().sum()
    torch.testing.assert_close(log_prob, expected)


@pytest.mark.parametrize("K", [1, 2, 3])
def test_bin_index_matches_numpy(K):
    bins = 16
    m = model(K, bins)
    lower, upper = np.array(LOWER[:K]), np.array(UPPER[:K])
    width = (upper - lower) / bins
    rng = np.random.default_rng(K)
    eps = rng.uniform(lower, upper, (500, K))
    edges = lower + width * rng.integers(0, bins + 1, (100, K))  # every edge, b- and b+ too
    eps = np.concatenate([eps, edges, lower[None], upper[None]]).astype(np.float32)
    n = np.clip(np.floor((eps.astype(np.float64) - lower) / width), 0, bins - 1).astype(int)
    expected = np.ravel_multi_index(tuple(n.T), (bins,) * K)
    index = m.bin_index(torch.as_tensor(eps)).numpy()
    np.testing.assert_array_equal(index, expected)
    assert index[-1] == bins**K - 1  # the upper bound belongs to the last bin
    assert index[-2] == 0


@pytest.mark.parametrize("K", [1, 2, 3])
def test_outside_bounds_is_minus_infinity(K):
    m = model(K, bins=8)
    lower, upper = torch.tensor(LOWER[:K]), torch.tensor(UPPER[:K])
    middle = (lower + upper) / 2
    rows = [lower, upper]
    for k in range(K):
        for edge, step in ((lower, -1e-3), (upper, 1e-3)):
            row = middle.clone()
            row[k] = edge[k] + step
            rows.append(row)
    eps = torch.stack(rows)
    with torch.no_grad():
        log_prob = m.log_prob(conditions(m, len(eps)), eps)
    assert torch.isfinite(log_prob[:2]).all()
    assert (log_prob[2:] == -torch.inf).all()
    assert m.bounded  # so training leaves such rows out


@pytest.mark.parametrize(
    "K, bins", [(1, None), (2, None), (3, None), (1, 100), (1, 3), (2, 10), (3, 5)]
)
def test_bin_probs(K, bins):
    m = model(K, bins)
    N = DEFAULT_BINS[K] if bins is None else bins
    with torch.no_grad():
        probs = m.bin_probs(conditions(m, 2))
    assert probs.shape == (2, *(N,) * K)
    assert (probs > 0).all()
    torch.testing.assert_close(probs.flatten(1).sum(-1), torch.ones(2))


def test_more_than_three_dimensions_raise():
    with pytest.raises(ValueError, match="supports K ≤ 3"):
        Discretized(DataSpec(K=4, condition_shape=(2,), lower=(-1.0,) * 4, upper=(1.0,) * 4))


def test_bad_bounds_and_bins_raise():
    with pytest.raises(ValueError, match="upper > lower"):
        Discretized(DataSpec(K=1, condition_shape=(2,), lower=(1.0,), upper=(1.0,)))
    with pytest.raises(ValueError, match="at least one bin"):
        Discretized(spec(1), bins=0)


@pytest.mark.parametrize("K, bins", [(1, 16), (2, 8)])
def test_samples_agree_with_bin_probs(K, bins):
    m = model(K, bins)
    n = 20_000
    x = conditions(m, 2)
    with torch.no_grad():
        probs = m.bin_probs(x).flatten(1).double().numpy()
        samples = m.sample(x, n, torch.Generator().manual_seed(0))
    lower, upper = torch.tensor(LOWER[:K]), torch.tensor(UPPER[:K])
    assert ((samples >= lower) & (samples <= upper)).all()
    for row in range(2):
        index = m.bin_index(samples[row]).numpy()
        counts = np.bincount(index, minlength=bins**K)
        assert stats.chisquare(counts, probs[row] * n / probs[row].sum()).pvalue > 1e-3
        # Within its bin, a sample is uniform.
        position = ((samples[row] - lower) / m.bin_width).numpy() % 1
        for k in range(K):
            assert stats.kstest(position[:, k], "uniform").pvalue > 1e-3


@pytest.mark.parametrize("K, bins", [(1, 16), (2, 8), (3, 6)])
def test_sampled_bin_is_the_flat_inverse_cdf(K, bins):
    m = model(K, bins).double()
    x = conditions(m, 3).double()
    u, v = m.noise(3, 2000, torch.Generator().manual_seed(2))
    with torch.no_grad():
        samples = m.sample_from_noise(x, u, v)
        cdf = m.bin_probs(x).flatten(1).cumsum(-1)
    flat = (u[..., None] > cdf[:, None]).sum(-1).clamp(max=bins**K - 1)
    index = m.bin_index(samples.reshape(-1, K)).reshape(3, -1)
    torch.testing.assert_close(index, flat, rtol=0, atol=0)


@pytest.mark.parametrize("K, condition_shape", [(1, (3,)), (2, (8, 8)), (3, (3,))])
def test_shapes_and_determinism(K, condition_shape):
    m = model(K, condition_shape=condition_shape).eval()
    x = conditions(m, 4)
    with torch.no_grad():
        assert m.log_prob(x, torch.zeros(4, K)).shape == (4,)
        noise = m.noise(4, 5, torch.Generator().manual_seed(3))
        assert [t.shape for t in noise] == [(4, 5), (4, 5, K)]
        samples = m.sample_from_noise(x, *noise)
        assert samples.shape == (4, 5, K)
        torch.testing.assert_close(m.sample_from_noise(x, *noise), samples, rtol=0, atol=0)
        again = m.sample(x, 5, torch.Generator().manual_seed(3))
    torch.testing.assert_close(again, samples, rtol=0, atol=0)


@pytest.mark.parametrize("K, condition_shape", [(1, (2,)), (2, (8, 8))])
def test_gradients_reach_every_parameter(K, condition_shape):
    m = model(K, bins=8, condition_shape=condition_shape)
    eps = torch.rand(16, K) * 6 - 2
    m.log_prob(conditions(m, 16), eps).mean().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("K", [1, 2])
def test_hyperparameters_rebuild_the_model(K):
    m = model(K)
    hyperparameters = m.hyperparameters()
    assert hyperparameters == {"width": 32, "depth": 2, "bins": DEFAULT_BINS[K]}
    copy = Discretized(spec(K), **hyperparameters)
    copy.load_state_dict(m.state_dict())
    x, eps = conditions(m, 4), torch.zeros(4, K)
    with torch.no_grad():
        torch.testing.assert_close(copy.log_prob(x, eps), m.log_prob(x, eps))


@pytest.mark.parametrize("K, bins", [(1, 16), (2, 16), (3, 8)])
def test_training_and_inference_layouts_give_the_same_density(K, bins):
    # At K = 2 training runs the decoder on channels-last activations, inference does not.
    m = model(K, bins)
    x = conditions(m, 64)
    eps = torch.rand(64, K) * (torch.tensor(UPPER[:K]) - torch.tensor(LOWER[:K])) + torch.tensor(
        LOWER[:K]
    )
    with torch.no_grad():
        training = m.train().log_prob(x, eps)
        inference = m.eval().log_prob(x, eps)
    torch.testing.assert_close(training, inference, atol=1e-5, rtol=1e-5)


def test_pixel_shuffle_moves_each_channel_to_its_sub_cell():
    from zoo.models.discretized import pixel_shuffle

    line = torch.arange(12.0).reshape(1, 4, 3)  # channels (c, r) = (2, 2), length 3
    assert pixel_shuffle(line, 1).tolist() == [[[0, 3, 1, 4, 2, 5], [6, 9, 7, 10, 8, 11]]]
    cube = torch.randn(2, 16, 3, 4, 5)
    shuffled = pixel_shuffle(cube, 3)
    assert shuffled.shape == (2, 2, 6, 8, 10)
    # Channel c * 8 + 4 a + 2 b + d of cell (i, j, k) lands in sub-cell (2i + a, 2j + b, 2k + d).
    for c, a, b, d in [(0, 0, 0, 0), (1, 1, 0, 1), (0, 0, 1, 1), (1, 1, 1, 0)]:
        torch.testing.assert_close(
            shuffled[:, c, a::2, b::2, d::2], cube[:, c * 8 + 4 * a + 2 * b + d]
        )
