"""Matching: re-centring, sub-pixel refinement, match classes and noise-free accuracy."""

import numpy as np
import pytest
from scipy import ndimage

from zoo.trn import TERRAINS, CameraEffects, SurfaceSimulator, TRNConfig, recentre, refine
from zoo.trn.matching import PAD, classify, second_peak


def test_recentre_crops_about_the_peak_with_padding():
    rng = np.random.default_rng(0)
    surface = rng.uniform(-0.5, 0.5, (2, 9, 9)).astype(np.float32)
    surface[0, 2, 7] = surface[1, 4, 4] = 0.9
    condition, peak = recentre(surface, 13)
    assert condition.shape == (2, 13, 13) and peak.tolist() == [[2, 7], [4, 4]]
    assert np.all(condition[:, 6, 6] == np.float32(0.9))
    # Pixel (6 + i, 6 + j) is surface pixel (peak + (i, j)), PAD where that is outside.
    for i in range(-6, 7):
        for j in range(-6, 7):
            y, x = 2 + i, 7 + j
            inside = 0 <= y < 9 and 0 <= x < 9
            assert condition[0, 6 + i, 6 + j] == (surface[0, y, x] if inside else PAD)
    with pytest.raises(ValueError, match="size 8 is even"):
        recentre(surface, 8)


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.31, -0.22), (-0.45, 0.4), (0.12, 0.49)])
def test_refine_finds_the_maximum_of_a_quadric_exactly(offset):
    # A rotated, elongated quadric peak: the cross term matters.
    y, x = np.mgrid[-4:5, -4:5].astype(np.float64)
    dy, dx = y - offset[0], x - offset[1]
    surface = 1 - (0.09 * dy**2 + 0.05 * dx**2 + 0.06 * dx * dy)
    found = refine(surface[None])[0]
    np.testing.assert_allclose(found, offset, atol=1e-9)


def test_second_peak_and_classes():
    y, x = np.mgrid[0:21, 0:21]
    bump = lambda cy, cx, h: h * np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / 4.0)  # noqa: E731
    surfaces = np.stack(
        [
            bump(10, 10, 0.9),  # one peak
            np.maximum(bump(10, 10, 0.9), bump(3, 15, 0.85)),  # two strong peaks
            np.maximum(bump(10, 10, 0.3), bump(3, 15, 0.28)),  # two weak ones: noise
            np.maximum(bump(10, 10, 0.9), bump(0, 20, 0.89)),  # the other on the border
        ]
    ).astype(np.float32)
    peak = np.array([[10, 10]] * 4)
    second = second_peak(surfaces, peak)
    assert second[0] == PAD and second[1] == pytest.approx(0.85, abs=1e-6)
    assert second[2] == pytest.approx(0.28, abs=1e-6) and second[3] < 0.1
    near, far = np.array([[0.5, -0.4]] * 4), np.array([[2.5, 2.5]] * 4)
    highest = surfaces.max(axis=(1, 2))
    assert classify(near, highest, second).tolist() == [0, 2, 0, 0]
    assert classify(far, highest, second).tolist() == [1, 2, 1, 1]


def test_noise_free_matches_recover_known_subpixel_offsets():
    # A smooth orthophoto seen by a perfect camera with no pose error: the matches recover
    # the known offsets to well within 0.05 px, without bias.
    rng = np.random.default_rng(0)
    image = ndimage.gaussian_filter(rng.standard_normal((300, 300)), 2.0).astype(np.float32)
    config = TRNConfig(rotation=0, scale=0, image="smooth.npy", effects=CameraEffects.none())
    draw = SurfaceSimulator(config, (image - image.min()) / np.ptp(image)).draw(rng, 128)
    error = np.abs(draw.residual)
    assert np.median(error) < 0.015 and np.quantile(error, 0.99) < 0.05 and error.max() < 0.1
    assert np.abs(draw.residual.mean(axis=0)).max() < 0.005
    assert np.all(draw.match_class == 0)


@pytest.mark.parametrize("terrain", [t for t in TERRAINS if t != "water"])
def test_noise_free_matches_on_procedural_terrain(terrain):
    # Sharp edges and rough textures cost the 3 x 3 fit some peak locking, but no offset.
    config = TRNConfig(rotation=0, scale=0, terrain={terrain: 1.0}, effects=CameraEffects.none())
    draw = SurfaceSimulator(config).draw(np.random.default_rng(1), 64)
    error = draw.residual[np.hypot(*draw.residual.T) < 3]
    assert len(error) >= 60
    assert np.median(np.abs(error)) < 0.06
    assert np.abs(error.mean(axis=0)).max() < 0.03
