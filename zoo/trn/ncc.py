r"""Normalised cross-correlation of a template over a search window, by FFT and integral images.

References:
    | Fast Normalized Cross-Correlation (Lewis, 1995)
    | http://scribblethink.org/Work/nvisionInterface/nip.pdf
"""

__all__ = ["ncc_surface"]

from functools import lru_cache

import numpy as np
import scipy.fft

# A template, or the window under it, whose grey levels vary by less than this standard
# deviation is constant: its correlation is undefined and reported as 0.
FLAT = 1e-4


@lru_cache(maxsize=8)
def _band(size: int, block: int) -> np.ndarray:
    r"""The 0/1 matrix :math:`(size - block + 1, size)` that sums ``block`` consecutive rows."""
    index = np.arange(size)
    start = np.arange(size - block + 1)[:, None]
    return ((index >= start) & (index < start + block)).astype(np.float32)


def _box_sums(image: np.ndarray, block: int) -> np.ndarray:
    r"""Sums over every ``block`` × ``block`` square inside square images: :math:`B X B^T`."""
    band = _band(image.shape[-1], block)
    return band @ image @ band.T


def ncc_surface(template: np.ndarray, window: np.ndarray) -> np.ndarray:
    r"""The similarity surface of templates matched over windows.

    .. math:: \gamma(d) = \frac{\sum_i (t_i - \bar t)(w_{d+i} - \bar w_d)}
        {\sqrt{\sum_i (t_i - \bar t)^2 \sum_i (w_{d+i} - \bar w_d)^2}}

    for every placement :math:`d` of the template wholly inside the window, where
    :math:`\bar w_d` is the mean of the window under the template. The numerator is one
    batched real FFT correlation of size :math:`W` (no wrap-around reaches a valid placement);
    the window's local energies are box sums, two products with a band matrix. Where the
    template or the window under it is constant, :math:`\gamma` is 0.

    Arguments:
        template: Templates :math:`(n, T, T)`.
        window: Search windows :math:`(n, W, W)`, :math:`W \geq T`.

    Returns:
        Surfaces :math:`(n, W - T + 1, W - T + 1)` in :math:`[-1, 1]`, float32; index
        :math:`d` is the template's top-left corner in the window.
    """
    T, W = template.shape[-1], window.shape[-1]
    S = W - T + 1
    # Centring the window first keeps its local energies (float32 sums of squares) free of
    # cancellation: their error stays below 1e-3 of the surface even on flat regions.
    window = window.astype(np.float32)
    window = window - window.mean(axis=(1, 2), keepdims=True)
    zero_mean = template.astype(np.float32) - template.mean(axis=(1, 2), keepdims=True)
    energy = np.square(zero_mean).sum(axis=(1, 2), dtype=np.float64).astype(np.float32)

    spectrum = scipy.fft.rfft2(window, workers=1)
    spectrum *= scipy.fft.rfft2(zero_mean, s=(W, W), workers=1).conj()
    numerator = scipy.fft.irfft2(spectrum, s=(W, W), workers=1)[:, :S, :S]

    sums = _box_sums(window, T)
    local = _box_sums(np.square(window), T) - sums * sums / np.float32(T * T)
    denominator = np.sqrt(np.maximum(local, 0) * energy[:, None, None])
    floor = T * T * FLAT**2
    flat = (local <= floor) | (energy <= floor)[:, None, None]
    surface = numerator / np.where(flat, np.float32(1), denominator)
    surface[flat] = 0
    return np.clip(surface, -1, 1, out=surface)
