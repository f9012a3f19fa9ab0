"""NCC surfaces: the FFT computation against a direct one, and its invariances."""

import numpy as np
import pytest

from zoo.trn import ncc_surface


def direct_ncc(template, window):
    T, W = template.shape[-1], window.shape[-1]
    S = W - T + 1
    t = template.astype(np.float64) - template.mean()
    surface = np.zeros((S, S))
    for i in range(S):
        for j in range(S):
            w = window[i : i + T, j : j + T].astype(np.float64)
            w = w - w.mean()
            denominator = np.sqrt((t * t).sum() * (w * w).sum())
            surface[i, j] = (t * w).sum() / denominator if denominator > 1e-9 else 0.0
    return surface


@pytest.mark.parametrize(("T", "W"), [(3, 7), (4, 9), (5, 16), (8, 12), (6, 6)])
def test_fft_ncc_matches_the_direct_sum(T, W):
    rng = np.random.default_rng(T * W)
    template = rng.random((3, T, T), dtype=np.float32)
    window = rng.random((3, W, W), dtype=np.float32)
    # A window holding the template exactly somewhere, with a gain and an offset.
    window[1, W - T :, :T] = 2.5 * template[1] + 0.3
    surface = ncc_surface(template, window)
    assert surface.shape == (3, W - T + 1, W - T + 1) and surface.dtype == np.float32
    for b in range(3):
        np.testing.assert_allclose(surface[b], direct_ncc(template[b], window[b]), atol=2e-5)
    assert surface[1, W - T, 0] == pytest.approx(1.0, abs=1e-5)


def test_constant_regions_have_zero_similarity():
    rng = np.random.default_rng(0)
    window = rng.random((2, 12, 12), dtype=np.float32)
    window[0, :6, :6] = 0.7  # a flat (saturated) corner
    template = rng.random((2, 4, 4), dtype=np.float32)
    template[1] = 0.25  # a featureless template
    surface = ncc_surface(template, window)
    assert np.all(surface[0, :3, :3] == 0) and np.all(surface[1] == 0)
    assert np.all(np.isfinite(surface)) and np.abs(surface).max() <= 1


def test_ncc_ignores_gain_and_brightness_of_the_window():
    rng = np.random.default_rng(1)
    template = rng.random((4, 8, 8), dtype=np.float32)
    window = rng.random((4, 24, 24), dtype=np.float32)
    changed = 0.6 * window + 0.2
    np.testing.assert_allclose(
        ncc_surface(template, changed), ncc_surface(template, window), atol=2e-5
    )
