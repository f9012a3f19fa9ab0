"""The loop's regime: the trn-loop recipe's offsets over the whole search range, and surfaces
drawn at chosen offsets."""

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from zoo.data.recipe import load_recipe
from zoo.data.sources import open_source
from zoo.trn import SurfaceSimulator, TRNConfig
from zoo.trn.matching import PAD

RECIPE = Path(__file__).parent.parent / "datasets" / "trn-loop.toml"


def _peak_offsets(condition: np.ndarray, search: int) -> np.ndarray:
    r"""The integer peak's offset from the window centre, per axis, read off the padding of
    re-centred surfaces: the crop's centre is the peak, so the surface's first real row lies
    ``search + offset`` rows above it."""
    c = condition.shape[-1] // 2
    real = condition[:, :, c] != PAD
    first_row = real.argmax(axis=1)
    real = condition[:, c, :] != PAD
    first_col = real.argmax(axis=1)
    return np.stack([c - first_row - search, c - first_col - search], axis=1)


def test_the_loop_recipe_covers_the_search_range():
    recipe = load_recipe(RECIPE)
    source = open_source(recipe)
    config = source.simulator.config
    search = config.surface_size // 2
    assert config.max_offset == search == 16
    assert config.residual_bound == 32.5 and source.condition_shape == (65, 65)

    draw = source.simulator.draw(np.random.default_rng(0), 240)
    assert np.abs(draw.residual).max() <= 32.5  # the bounds hold every residual
    inlier = draw.match_class == 0
    # An inlier's peak is the truth to within a pixel or so: its offset is the true one, and
    # those spread uniformly over ±16 px per axis.
    offsets = _peak_offsets(draw.condition[inlier], search).ravel()
    assert inlier.sum() > 120
    assert offsets.min() <= -13 and offsets.max() >= 13
    uniform = stats.uniform(loc=-search - 0.5, scale=2 * search + 1)
    assert stats.kstest(offsets + np.random.default_rng(1).uniform(-0.5, 0.5, offsets.size),
                        uniform.cdf).pvalue > 1e-3  # fmt: skip


def test_surfaces_drawn_at_chosen_offsets():
    simulator = SurfaceSimulator(TRNConfig(max_offset=16.0))
    offset = np.array([[0.0, 0.0], [12.0, -9.0], [-15.5, 15.5]]).repeat(40, axis=0)
    draw = simulator.draw_at(np.random.default_rng(3), offset)
    inlier = draw.match_class == 0
    peaks = _peak_offsets(draw.condition, 16)
    # Inliers peak where the landmark is, within a pixel of the offset asked for.
    assert inlier.sum() > 60
    assert np.abs(peaks[inlier] - offset[inlier]).max() <= 1.5
    again = simulator.draw_at(np.random.default_rng(3), offset)
    assert np.array_equal(again.condition, draw.condition)
    with pytest.raises(ValueError, match="beyond the config's max_offset 4"):
        SurfaceSimulator(TRNConfig()).draw_at(np.random.default_rng(0), offset)
    with pytest.raises(ValueError, match=r"offsets must be of shape \(n, 2\)"):
        simulator.draw_at(np.random.default_rng(0), np.zeros(3))
