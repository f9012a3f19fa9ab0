r"""From a similarity surface to a match: its peak, the re-centred condition and its class.

The condition a model sees is the surface re-centred on its integer peak :math:`p` by a crop
with padding (not a circular roll, which would wrap far placements next to the peak): pixel
:math:`(c + i, c + j)` of a :math:`C \times C` condition, :math:`c = (C - 1) / 2`, holds
surface pixel :math:`(p_0 + i, p_1 + j)` where it exists and :data:`PAD` elsewhere. The
sub-pixel peak is then :math:`c + \delta` with :math:`\delta` the parabolic refinement of the
condition's central pixels (:func:`refine`, so the condition alone determines it), and a
residual :math:`\epsilon` puts the true location at condition pixel :math:`c + \delta +
\epsilon`: residual bins of one pixel over :math:`\pm C / 2` line up with the condition's
pixels to within :math:`|\delta| \leq 1/2`.
"""

__all__ = [
    "CLASSES",
    "MULTI_PEAK_RATIO",
    "OUTLIER_RADIUS",
    "PAD",
    "STRONG_PEAK",
    "classify",
    "recentre",
    "refine",
    "second_peak",
]

import numpy as np

CLASSES = ("inlier", "outlier", "multi-peak")
r"""The match classes, in the order of their integer labels."""

PAD = -1.0
r"""The value of condition pixels outside the search window: no placement, no similarity."""

OUTLIER_RADIUS = 3.0
r"""A peak farther than this (pixels) from the true location is a false match."""

MULTI_PEAK_RATIO = 0.85
r"""A surface whose second peak reaches this fraction of its highest has several peaks..."""

STRONG_PEAK = 0.5
r"""...if that second peak is strong, at least this similarity; weak ones are noise."""

SEPARATION = 3.0
r"""Local maxima closer than this (pixels) to the highest belong to its own peak."""


def recentre(surface: np.ndarray, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    r"""Crops surfaces about their highest pixel, padding with :data:`PAD`.

    Arguments:
        surface: Surfaces :math:`(n, S, S)`.
        size: The odd side :math:`C` of the crop; by default :math:`S`.

    Returns:
        The conditions :math:`(n, C, C)`, float32, and the integer peaks :math:`(n, 2)`.
    """
    n, S = surface.shape[0], surface.shape[-1]
    size = S if size is None else size
    if size % 2 == 0:
        raise ValueError(f"a re-centred surface needs a centre pixel: size {size} is even")
    c = size // 2
    flat = surface.reshape(n, -1).argmax(axis=1)
    peak = np.stack([flat // S, flat % S], axis=1)
    padded = np.full((n, S + 2 * c, S + 2 * c), PAD, dtype=np.float32)
    padded[:, c : c + S, c : c + S] = surface
    axis = np.arange(size)
    rows = (peak[:, 0, None] + axis)[:, :, None]
    cols = (peak[:, 1, None] + axis)[:, None, :]
    condition = padded[np.arange(n)[:, None, None], rows, cols]
    return condition, peak


def refine(condition: np.ndarray) -> np.ndarray:
    r"""Sub-pixel offsets of re-centred peaks: the stationary point of a quadric fitted to the
    central 3 × 3 pixels.

    The least-squares quadric :math:`a + g^T x + x^T H x / 2` over the nine pixels is
    stationary at :math:`-H^{-1} g`. Its cross term follows peaks elongated along a diagonal,
    where separate parabolas per axis are biased; on noise-free matches it halves their error
    (median 0.04 px against 0.07 px over the procedural terrains). Where :math:`H` is
    singular the offset is 0; offsets are clipped to :math:`[-1/2, 1/2]`, the highest pixel's
    own extent.

    Arguments:
        condition: Re-centred surfaces :math:`(n, C, C)` from :func:`recentre`.

    Returns:
        Offsets :math:`\delta` :math:`(n, 2)` (row, column), float64.
    """
    c = condition.shape[-1] // 2
    v = condition[:, c - 1 : c + 2, c - 1 : c + 2].astype(np.float64)
    rows, cols = v.sum(axis=2), v.sum(axis=1)
    # The least-squares coefficients on the stencil, in closed form.
    gy, gx = (rows[:, 2] - rows[:, 0]) / 6, (cols[:, 2] - cols[:, 0]) / 6
    hyy = (rows[:, 0] - 2 * rows[:, 1] + rows[:, 2]) / 3
    hxx = (cols[:, 0] - 2 * cols[:, 1] + cols[:, 2]) / 3
    hxy = (v[:, 0, 0] + v[:, 2, 2] - v[:, 0, 2] - v[:, 2, 0]) / 4
    det = hyy * hxx - hxy * hxy
    regular = np.abs(det) > 1e-12
    safe = np.where(regular, det, 1.0)
    offsets = np.stack([(hxy * gx - hxx * gy) / safe, (hxy * gy - hyy * gx) / safe], axis=1)
    return np.clip(np.where(regular[:, None], offsets, 0.0), -0.5, 0.5)


def second_peak(surface: np.ndarray, peak: np.ndarray) -> np.ndarray:
    r"""The height of each surface's highest local maximum away from its highest pixel.

    Only maxima inside the surface count: on its border a slope that is cut off looks like a
    maximum.

    Arguments:
        surface: Surfaces :math:`(n, S, S)`.
        peak: Their highest pixels :math:`(n, 2)`.

    Returns:
        Heights :math:`(n,)`; :data:`PAD` where no other local maximum exists.
    """
    n, S = surface.shape[0], surface.shape[-1]
    padded = np.full((n, S + 2, S + 2), -np.inf, dtype=np.float32)
    padded[:, 1:-1, 1:-1] = surface
    maximum = np.ones(surface.shape, dtype=bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                maximum &= surface >= padded[:, dy : dy + S, dx : dx + S]
    axis = np.arange(S)
    distance2 = (axis[None, :, None] - peak[:, 0, None, None]) ** 2
    distance2 = distance2 + (axis[None, None, :] - peak[:, 1, None, None]) ** 2
    maximum &= distance2 >= SEPARATION**2
    maximum[:, [0, -1], :] = False
    maximum[:, :, [0, -1]] = False
    heights = np.where(maximum, surface, np.float32(PAD)).reshape(n, -1)
    return heights.max(axis=1)


def classify(residual: np.ndarray, highest: np.ndarray, second: np.ndarray) -> np.ndarray:
    r"""Match classes (indices into :data:`CLASSES`).

    A surface whose second peak is strong (at least :data:`STRONG_PEAK`) and reaches
    :data:`MULTI_PEAK_RATIO` of the highest is ``multi-peak`` (repeated texture: the surface
    itself is ambiguous), whichever peak won; otherwise a peak more than
    :data:`OUTLIER_RADIUS` pixels from the truth is an ``outlier`` and the rest are
    ``inlier``.

    Arguments:
        residual: True minus matched location :math:`(n, 2)`.
        highest: The surfaces' highest values :math:`(n,)`.
        second: Their second peaks' heights :math:`(n,)` from :func:`second_peak`.

    Returns:
        Labels :math:`(n,)`, int8.
    """
    outlier = np.hypot(residual[:, 0], residual[:, 1]) > OUTLIER_RADIUS
    multi = (second >= STRONG_PEAK) & (second >= MULTI_PEAK_RATIO * highest)
    return np.where(multi, 2, np.where(outlier, 1, 0)).astype(np.int8)
