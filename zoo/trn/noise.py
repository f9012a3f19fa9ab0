r"""Random fields that terrain, clouds and shadows are made of, batched and in float32."""

__all__ = [
    "band_spectrum",
    "power_spectrum",
    "smooth_field",
    "spectral_field",
    "triangular_noise",
]

from functools import lru_cache

import numpy as np
import scipy.fft


@lru_cache(maxsize=64)
def _spline_matrix(size: int, cells: int) -> np.ndarray:
    r"""Cubic B-spline weights :math:`(size, cells + 3)` from control points to pixels.

    Pixel :math:`i` sits at :math:`t = (i + 1/2) \, cells / size` control-point spacings, so
    the control points extend one spacing beyond the image on each side.
    """
    t = (np.arange(size) + 0.5) * cells / size
    base = np.floor(t).astype(int)
    f = t - base
    weights = (
        np.stack([(1 - f) ** 3, 3 * f**3 - 6 * f**2 + 4, -3 * f**3 + 3 * f**2 + 3 * f + 1, f**3])
        / 6
    )
    matrix = np.zeros((size, cells + 3))
    for tap in range(4):
        matrix[np.arange(size), base + tap] = weights[tap]
    return matrix.astype(np.float32)


def smooth_field(rng: np.random.Generator, n: int, size: int, cells: int) -> np.ndarray:
    r"""Smooth random fields: uniform control points joined by a cubic B-spline.

    A field varies over about :math:`size / cells` pixels; two matrix products per field make
    it far cheaper than spectral synthesis for masks (clouds, shadows, clearings, shores).

    Arguments:
        rng: The random generator.
        n: The number of fields.
        size: The side of each square field in pixels.
        cells: The number of spline spacings across a field.

    Returns:
        Fields :math:`(n, size, size)` of mean about 0 and standard deviation about 0.28.
    """
    matrix = _spline_matrix(size, cells)
    control = rng.random((n, cells + 3, cells + 3), dtype=np.float32) * 2 - 1
    return matrix @ control @ matrix.T


@lru_cache(maxsize=16)
def _frequency(size: int) -> np.ndarray:
    r"""Radial frequency :math:`|f|` in cycles per pixel on the ``rfft2`` grid."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    return np.sqrt(fy**2 + fx**2).astype(np.float32)


def power_spectrum(size: int, beta: np.ndarray, lowest: float = 1.0) -> np.ndarray:
    r"""Amplitudes :math:`|f|^{-\beta / 2}` of fractal (power-law) noise, per field.

    Arguments:
        size: The side of each field.
        beta: Spectral exponents :math:`(n,)`: 2 is Brownian, larger is smoother.
        lowest: Frequencies below :math:`lowest / size` get the amplitude of that frequency,
            so no single coefficient dominates a field.

    Returns:
        Amplitudes :math:`(n, size, size // 2 + 1)`.
    """
    f = np.maximum(_frequency(size), lowest / size)
    return np.exp(-0.5 * np.asarray(beta, dtype=np.float32)[:, None, None] * np.log(f))


def band_spectrum(size: int, wavelength: np.ndarray, width: float = 0.35) -> np.ndarray:
    r"""Amplitudes of band-pass noise peaked at a wavelength, per field.

    Arguments:
        size: The side of each field.
        wavelength: Peak wavelengths in pixels :math:`(n,)`.
        width: Relative width of the band (Gaussian in :math:`\log |f|`).

    Returns:
        Amplitudes :math:`(n, size, size // 2 + 1)`.
    """
    f = np.maximum(_frequency(size), 0.5 / size)
    peak = 1.0 / np.asarray(wavelength, dtype=np.float32)[:, None, None]
    return np.exp(-0.5 * (np.log(f / peak) / width) ** 2)


def spectral_field(rng: np.random.Generator, amplitude: np.ndarray) -> np.ndarray:
    r"""Spectral synthesis of random fields with the given amplitude spectra.

    Each coefficient is the amplitude times a complex number with independent uniform real
    and imaginary parts (cheaper than Gaussian ones; their sums are Gaussian all the same);
    the fields are normalised to zero mean and unit standard deviation.

    Arguments:
        rng: The random generator.
        amplitude: Amplitudes :math:`(n, size, size // 2 + 1)`.

    Returns:
        Fields :math:`(n, size, size)`, float32.
    """
    n, size = amplitude.shape[0], amplitude.shape[1]
    parts = rng.random((*amplitude.shape, 2), dtype=np.float32)
    parts -= np.float32(0.5)
    spectrum = parts.view(np.complex64)[..., 0]
    spectrum *= amplitude
    spectrum[:, 0, 0] = 0
    field = scipy.fft.irfft2(spectrum, s=(size, size), workers=1)
    field /= field.reshape(n, -1).std(axis=1)[:, None, None] + np.float32(1e-12)
    return field


def triangular_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    r"""Zero-mean, unit-variance noise: the difference of two uniforms, times :math:`\sqrt 6`.

    A bounded stand-in (within :math:`\pm 2.45`) for Gaussian read noise at a fifth of the cost
    of ``standard_normal`` in float32.
    """
    noise = rng.random(shape, dtype=np.float32)
    noise -= rng.random(shape, dtype=np.float32)
    noise *= np.float32(np.sqrt(6.0))
    return noise
