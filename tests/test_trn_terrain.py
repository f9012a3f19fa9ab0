"""Terrain, camera and user images: ranges, time changes, warp geometry and image reading."""

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from zoo.trn import TERRAINS, CameraEffects, read_terrain_image
from zoo.trn.camera import capture, warp
from zoo.trn.terrain import render_terrain

CHANGING = {"agricultural", "water", "mountain"}


@pytest.mark.parametrize("kind", TERRAINS)
def test_terrain_patches(kind):
    reference, scene = render_terrain(np.random.default_rng(0), kind, 5, 84)
    again, _ = render_terrain(np.random.default_rng(0), kind, 5, 84)
    assert reference.shape == scene.shape == (5, 84, 84) and reference.dtype == np.float32
    assert np.array_equal(reference, again)
    assert reference.min() >= 0 and reference.max() <= 1
    assert np.all(reference.std(axis=(1, 2)) > 1e-4)
    # Only terrain that changes with time (sun, harvest, waves) differs between map and flight.
    assert np.array_equal(reference, scene) == (kind not in CHANGING)


def test_water_is_nearly_textureless_and_urban_is_not():
    rng = np.random.default_rng(1)
    water, _ = render_terrain(rng, "water", 64, 84)
    urban, _ = render_terrain(rng, "urban", 64, 84)
    open_water = water[:, 26:58, 26:58].std(axis=(1, 2))
    assert np.median(open_water) < 0.02 < np.median(urban[:, 26:58, 26:58].std(axis=(1, 2)))


def test_warp_agrees_with_scipy_affine_transform():
    rng = np.random.default_rng(2)
    scene = rng.random((3, 40, 40), dtype=np.float32)
    offset = np.array([[0.3, -1.7], [2.0, 1.0], [-0.6, 0.45]])
    angle = np.radians([2.5, 0.0, -4.0])
    scale = np.array([1.03, 1.0, 0.97])
    windows = warp(scene, 24, offset, angle, scale)
    for b in range(3):
        c, s = scale[b] * np.cos(angle[b]), scale[b] * np.sin(angle[b])
        matrix = np.array([[c, -s], [s, c]])
        start = 19.5 - matrix @ (np.array([11.5, 11.5]) + offset[b])
        expected = ndimage.affine_transform(
            scene[b].astype(np.float64), matrix, offset=start, output_shape=(24, 24), order=1
        )
        np.testing.assert_allclose(windows[b], expected, atol=2e-5)
    # Without rotation or scale an integer offset is a plain crop: the landmark at the scene
    # centre (19.5, 19.5) appears at the window centre plus the offset, (13.5, 12.5).
    np.testing.assert_array_equal(windows[1], scene[1, 6:30, 7:31])


def test_capture_effects():
    rng = np.random.default_rng(3)
    scene = rng.random((16, 84, 84), dtype=np.float32)
    pose = (np.zeros((16, 2)), np.zeros(16), np.ones(16))
    perfect = capture(rng, scene, 64, *pose, CameraEffects.none())
    np.testing.assert_array_equal(perfect, warp(scene, 64, *pose))
    seen = capture(rng, scene, 64, *pose, CameraEffects(cloud=1.0, shadow=1.0, change=1.0))
    assert seen.min() >= 0 and seen.max() <= 1
    np.testing.assert_allclose(seen * 255, np.round(seen * 255), atol=1e-3)  # 8-bit levels
    assert np.abs(seen - perfect).mean() > 0.05


def test_read_terrain_images(tmp_path):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "ortho.png")
    Image.fromarray(np.dstack([rgb, np.full((90, 120), 128, np.uint8)])).save(tmp_path / "a.png")
    Image.fromarray(rng.random((90, 120)).astype(np.float32)).save(tmp_path / "map.tif")
    np.save(tmp_path / "map.npy", rng.random((90, 120)) * 1000 - 50)
    luma = rgb @ np.array([0.299, 0.587, 0.114])
    expected = (luma - luma.min()) / np.ptp(luma)
    for name in ("ortho.png", "a.png"):
        image = read_terrain_image(tmp_path / name)
        assert image.shape == (90, 120) and image.dtype == np.float32
        np.testing.assert_allclose(image, expected, atol=1e-6)
    for name in ("map.tif", "map.npy"):
        image = read_terrain_image(tmp_path / name, min_size=90)
        assert image.min() == 0 and image.max() == 1


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("absent.png", None, "cannot read terrain image"),
        ("map.jpg", b"", "unsupported format"),
        ("flat.npy", np.full((100, 100), 0.4), "constant"),
        ("nan.npy", np.where(np.eye(100) > 0, np.nan, 0.5), "non-finite"),
        ("small.npy", np.random.default_rng(0).random((100, 60)), "smaller than"),
        ("cube.npy", np.zeros((4, 100, 100)), r"must be \(H, W\)"),
        ("text.png", b"not a png", "cannot read terrain image"),
    ],
)
def test_bad_terrain_images(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        np.save(path, content)
    with pytest.raises(ValueError, match=message):
        read_terrain_image(path, min_size=84)
