r"""The camera's view of the search window: pose error, then the effects that break matching.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V-A: shadows, blur, occlusion, registration effects and content change)
"""

__all__ = ["CameraEffects", "capture", "warp"]

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .noise import smooth_field, triangular_noise

F = np.float32


@dataclass(frozen=True)
class CameraEffects:
    r"""Ranges and probabilities of what happens between the map and the camera image.

    Each row draws every range uniformly; a probability is the chance that a row has the
    effect at all.

    Arguments:
        gain: Multiplicative illumination / exposure change.
        brightness: Additive illumination change, in grey levels of :math:`[0, 1]`.
        gradient: Largest illumination gradient across the window, in grey levels.
        blur: Standard deviation of the optical Gaussian blur, in pixels.
        noise: Standard deviation of the sensor's read noise, in grey levels.
        shadow: Probability of cast shadows darkening 13 to 44% of the window by 20 to 60%.
        cloud: Probability of clouds over 13 to 60% of the window, 60 to 100% opaque.
        change: Probability of a content change: 17 to 41% of the window is different on the
            ground.
    """

    gain: tuple[float, float] = (0.75, 1.25)
    brightness: tuple[float, float] = (-0.1, 0.1)
    gradient: float = 0.05
    blur: tuple[float, float] = (0.0, 1.2)
    noise: tuple[float, float] = (0.005, 0.03)
    shadow: float = 0.25
    cloud: float = 0.1
    change: float = 0.12

    @classmethod
    def none(cls) -> "CameraEffects":
        r"""A perfect camera: the scene resampled and nothing else."""
        return cls((1.0, 1.0), (0.0, 0.0), 0.0, (0.0, 0.0), (0.0, 0.0), 0.0, 0.0, 0.0)


def warp(
    scene: np.ndarray,
    size: int,
    offset: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
) -> np.ndarray:
    r"""Resamples the window a camera sees from scene patches, bilinearly.

    Window pixel :math:`u` (row, column) sees the scene at
    :math:`c_P + s R(\theta) (u - c_W - \tau)`, where :math:`c_P, c_W` are the centres of the
    patch and of the window: the landmark at the patch centre appears at :math:`c_W + \tau`.

    Arguments:
        scene: Scene patches :math:`(n, P, P)`, large enough to hold the rotated window.
        size: The window side :math:`W`.
        offset: True offsets :math:`\tau` :math:`(n, 2)` of the landmark, in window pixels.
        angle: Rotation errors :math:`\theta` :math:`(n,)` in radians.
        scale: Scale factors :math:`s` :math:`(n,)`.

    Returns:
        Windows :math:`(n, W, W)`, float32.
    """
    n, P = scene.shape[0], scene.shape[1]
    axis = np.arange(size, dtype=F) - F((size - 1) / 2)
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    centre = (P - 1) / 2
    # y = c_P + c (a - t_0) - s (b - t_1) and x = c_P + s (a - t_0) + c (b - t_1) for window
    # pixel (a, b) about the window centre: outer sums of per-row lines, then in-place updates.
    y0 = (centre - c * offset[:, 0] + s * offset[:, 1]).astype(F)[:, None, None]
    x0 = (centre - s * offset[:, 0] - c * offset[:, 1]).astype(F)[:, None, None]
    along, across = c.astype(F)[:, None] * axis, s.astype(F)[:, None] * axis
    y = (y0 + along[:, :, None]) - across[:, None, :]
    x = (x0 + across[:, :, None]) + along[:, None, :]
    # The patch holds the whole window, so coordinates are positive and truncation floors.
    index = y.astype(np.int32)
    column = x.astype(np.int32)
    y -= index
    x -= column
    index *= P
    index += column
    index += (np.arange(n, dtype=np.int32) * (P * P))[:, None, None]
    flat = scene.ravel()
    top, right = flat.take(index), flat.take(index + 1)
    right -= top
    right *= x
    top += right
    index += P
    bottom, right = flat.take(index), flat.take(index + 1)
    right -= bottom
    right *= x
    bottom += right
    bottom -= top
    bottom *= y
    top += bottom
    return top


@lru_cache(maxsize=4)
def _distance(size: int) -> np.ndarray:
    axis = np.arange(size, dtype=F)
    return np.square(axis[:, None] - axis[None, :])


def _blur(window: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    r"""Separable Gaussian blur, one matrix product per axis; rows renormalised at the border."""
    variance = np.maximum(sigma.astype(F), F(1e-3)) ** 2
    # Clamped above float32's denormals, which are slow.
    exponent = -_distance(window.shape[-1])[None] / (2 * variance[:, None, None])
    kernel = np.exp(np.maximum(exponent, F(-80)))
    kernel /= kernel.sum(axis=2, keepdims=True)
    return kernel @ window @ np.ascontiguousarray(kernel.transpose(0, 2, 1))


def _mask(
    rng: np.random.Generator, n: int, size: int, cells: int, level: np.ndarray
) -> np.ndarray:
    r"""Soft blob masks in :math:`[0, 1]` that cover a fraction rising with ``level``: 0.13 of
    the window at 0.1, 0.28 at 0.3, 0.44 at 0.5, 0.60 at 0.7."""
    field = smooth_field(rng, n, size, cells)
    # Thresholds in units of 0.33, a little above smooth_field's spread; a 0.1-wide soft edge.
    threshold = F(0.33) * (F(1) - F(2) * level.astype(F))[:, None, None]
    return np.clip((field - threshold) * F(10), 0, 1)


def _some(rng: np.random.Generator, n: int, probability: float) -> np.ndarray:
    return np.flatnonzero(rng.random(n) < probability)


def capture(
    rng: np.random.Generator,
    scene: np.ndarray,
    size: int,
    offset: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
    effects: CameraEffects,
) -> np.ndarray:
    r"""The camera image of the search window, with 8-bit grey levels.

    In order: the pose error (:func:`warp`), content change, cast shadows, clouds,
    illumination (gain, brightness and a gentle gradient), optical blur (skipped below 0.2 px),
    read noise and quantisation to 8 bits (a camera without read noise is ideal, and not
    quantised either).

    Arguments:
        rng: The random generator.
        scene: Scene patches :math:`(n, P, P)` at capture time.
        size: The window side :math:`W`.
        offset: True offsets :math:`(n, 2)` of the landmark from the window centre.
        angle: Rotation errors :math:`(n,)` in radians.
        scale: Scale factors :math:`(n,)`.
        effects: What degrades the image.

    Returns:
        Windows :math:`(n, W, W)` in :math:`[0, 1]`, float32.
    """
    window = warp(scene, size, offset, angle, scale)
    n = len(window)

    rows = _some(rng, n, effects.change)
    if len(rows):
        region = _mask(rng, len(rows), size, 3, rng.uniform(0.15, 0.45, len(rows)))
        tone = rng.uniform(0.15, 0.85, (len(rows), 1, 1)).astype(F)
        new = tone + F(0.1) * smooth_field(rng, len(rows), size, max(2, size // 4))
        window[rows] += region * (new - window[rows])

    rows = _some(rng, n, effects.shadow)
    if len(rows):
        region = _mask(rng, len(rows), size, 3, rng.uniform(0.1, 0.5, len(rows)))
        depth = rng.uniform(0.2, 0.6, (len(rows), 1, 1)).astype(F)
        window[rows] *= 1 - depth * region

    rows = _some(rng, n, effects.cloud)
    if len(rows):
        region = _mask(rng, len(rows), size, 4, rng.uniform(0.1, 0.7, len(rows)))
        opacity = rng.uniform(0.6, 1.0, (len(rows), 1, 1)).astype(F)
        white = rng.uniform(0.8, 1.0, (len(rows), 1, 1)).astype(F)
        window[rows] += opacity * region * (white - window[rows])

    gain = rng.uniform(*effects.gain, (n, 1, 1)).astype(F)
    brightness = rng.uniform(*effects.brightness, (n, 1, 1)).astype(F)
    slope = rng.uniform(-1, 1, (2, n, 1, 1)).astype(F) * F(effects.gradient)
    axis = (np.arange(size, dtype=F) - F((size - 1) / 2)) / F(size)
    window = gain * window + brightness + slope[0] * axis[:, None] + slope[1] * axis

    sigma = rng.uniform(*effects.blur, n)
    rows = np.flatnonzero(sigma > 0.2)
    if len(rows):
        window[rows] = _blur(window[rows], sigma[rows])

    if effects.noise[1] > 0:
        noise = rng.uniform(*effects.noise, (n, 1, 1)).astype(F)
        window += noise * triangular_noise(rng, window.shape)
        np.round(window * F(255), out=window)
        window *= F(1 / 255)
    return np.clip(window, 0, 1, out=window)
