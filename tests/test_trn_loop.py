"""The loop's regime: the trn-loop recipe's offsets over the whole search range, and surfaces
drawn at chosen offsets."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from zoo.data.recipe import load_recipe
from zoo.data.sources import open_source
from zoo.trn import SurfaceSimulator, TRNConfig, training_offsets_caveat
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


def test_the_loop_recipe_covers_the_search_range_and_holds_half_its_rows_near_the_centre():
    recipe = load_recipe(RECIPE)
    source = open_source(recipe)
    config = source.simulator.config
    search = config.surface_size // 2
    assert config.max_offset == search == 16
    # Since 2.0.0 the conditions are cropped to trn-synthetic's 41 x 41; the bounds still hold
    # every residual of the whole search range.
    assert config.residual_bound == 32.5 and source.condition_shape == (41, 41)

    # Uncropped, the padding shows both edges of the window, and so the peak's offset.
    whole = SurfaceSimulator(dataclasses.replace(config, crop=None))
    draw = whole.draw(np.random.default_rng(0), 240)
    assert np.abs(draw.residual).max() <= 32.5  # the bounds hold every residual
    inlier = draw.match_class == 0
    # An inlier's peak is the truth to within a pixel or so: its offset is the true one, and
    # those reach the whole ±16 px per axis.
    offsets = _peak_offsets(draw.condition[inlier], search).ravel()
    assert inlier.sum() > 120
    assert offsets.min() <= -13 and offsets.max() >= 13
    # Half the rows within ±4 px per axis, half uniform over ±16: the share of inliers whose
    # peaks lie beyond 5 px on some axis is that of the uniform half, 0.5 * (1 - 11 / 32)^2.
    assert config.near_fraction == 0.5 and config.near_offset == 4.0
    peaks = _peak_offsets(draw.condition[inlier], search)
    far = np.abs(peaks).max(axis=1) > 5
    expected = 0.5 * (1 - (11 / 32) ** 2)
    assert abs(far.mean() - expected) < 4 * np.sqrt(expected * (1 - expected) / len(far))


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


def test_a_crop_draws_nothing_and_keeps_the_pixels_about_the_peak():
    whole = SurfaceSimulator(TRNConfig(max_offset=16.0))
    cropped = SurfaceSimulator(TRNConfig(max_offset=16.0, crop=41))
    a, b = (s.draw(np.random.default_rng(7), 96) for s in (whole, cropped))
    assert a.condition.shape[1:] == (65, 65) and b.condition.shape[1:] == (41, 41)
    assert np.array_equal(a.residual, b.residual)
    assert np.array_equal(a.match_class, b.match_class)
    assert np.array_equal(a.condition[:, 12:53, 12:53], b.condition)
    # Wherever the peak lies in the ±16 px window, a window edge is within 16 px of it, so
    # the crop's padding still shows where the window is.
    edge = (b.condition == PAD).any(axis=(1, 2))
    assert edge.all()


def test_a_model_trained_short_of_the_search_radius_gets_its_caveat():
    synthetic = SurfaceSimulator(TRNConfig()).geometry
    loop = SurfaceSimulator(TRNConfig(max_offset=16.0, crop=41)).geometry
    caveat = training_offsets_caveat(synthetic)
    assert caveat.startswith("trained on true offsets within ±4 px") and "16 px" in caveat
    assert training_offsets_caveat(loop) is None
    # A flight's radius, where given, is the one that counts.
    assert "short of the 24 px search radius" in training_offsets_caveat(loop, radius=24)
    assert training_offsets_caveat(synthetic, radius=4) is None
    assert training_offsets_caveat({}) is None  # no TRN geometry: nothing to say
