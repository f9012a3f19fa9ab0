r"""TRN-style rows: a landmark template matched over a camera window, surface and residual.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V: the similarity surface is the condition, the 2-D peak pixel error the residual)
"""

__all__ = [
    "LandmarkMatch",
    "SurfaceDraw",
    "SurfaceSimulator",
    "match_landmarks",
    "matcher_geometry",
    "training_offsets_caveat",
]

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .camera import capture
from .config import TRNConfig
from .image import cut_patches
from .matching import (
    CLASSES,
    MULTI_PEAK_RATIO,
    OUTLIER_RADIUS,
    STRONG_PEAK,
    classify,
    recentre,
    refine,
    second_peak,
)
from .ncc import ncc_surface
from .terrain import TERRAINS, render_terrain

# Rows simulated at a time: a block's map patches, 1.4 MB at P = 84, stay in a 2 MB L2 cache
# (blocks of 128 run at half the speed). Part of the data's definition: it orders the draws.
_BLOCK = 48


@dataclass
class LandmarkMatch:
    r"""Landmark templates matched over the camera's search windows.

    Arguments:
        condition: Similarity surfaces re-centred on their peaks :math:`(n, C, C)`, float32.
        match: Sub-pixel placement :math:`\hat d` of each template's top-left corner in its
            window :math:`(n, 2)` (row, column), float64; :math:`(W - T) / 2` is the window
            centre.
        residual: True minus matched placement :math:`(W - T) / 2 + \tau - \hat d`
            :math:`(n, 2)`, in pixels, float32.
        match_class: Indices into :data:`zoo.trn.CLASSES` :math:`(n,)`, int8.
    """

    condition: np.ndarray
    match: np.ndarray
    residual: np.ndarray
    match_class: np.ndarray


def match_landmarks(
    rng: np.random.Generator,
    reference: np.ndarray,
    scene: np.ndarray,
    offset: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
    config: TRNConfig,
) -> LandmarkMatch:
    r"""Matches landmarks: the camera's view of each window, NCC, re-centring and the class.

    The template is the :math:`T \times T` centre of each reference patch; the camera sees the
    :math:`W \times W` window of the scene patch with the landmark, at the patch centre, at the
    true offset :math:`\tau` from the window centre, with the rotation and scale error and
    ``config.effects`` (:func:`zoo.trn.camera.capture`: the only draws from ``rng``, and
    the same whatever the patches and offsets). The surface is re-centred to
    :math:`C \times C` (:attr:`TRNConfig.condition_size`) and its refined peak is the match.

    Arguments:
        rng: The random generator of the camera effects.
        reference: Map patches :math:`(n, R, R)`, :math:`R - T` even, landmark at the centre.
        scene: Scene patches :math:`(n, P, P)` at capture time, landmark at the centre, large
            enough to hold the rotated, scaled and offset window (:attr:`TRNConfig.patch_size`
            holds offsets up to ``config.max_offset``).
        offset: True offsets :math:`\tau` :math:`(n, 2)` of the landmark from the window
            centre, in pixels.
        angle: Rotation errors :math:`(n,)` in radians.
        scale: Scale factors :math:`(n,)`.
        config: The template and window sizes, condition size and camera effects.

    Returns:
        The conditions, matches, residuals and match classes.
    """
    T, W = config.template_size, config.window_size
    window = capture(rng, scene, W, offset, angle, scale, config.effects)
    corner = (reference.shape[-1] - T) // 2
    template = reference[:, corner : corner + T, corner : corner + T]

    surface = ncc_surface(template, window)
    C = config.condition_size
    condition, peak = recentre(surface, C)
    match = peak + refine(condition)
    residual = ((W - T) / 2 + offset - match).astype(np.float32)
    labels = classify(residual, condition[:, C // 2, C // 2], second_peak(surface, peak))
    return LandmarkMatch(condition, match, residual, labels)


@dataclass
class SurfaceDraw:
    r"""Rows of the TRN surface simulator.

    Arguments:
        condition: Similarity surfaces re-centred on their peaks :math:`(n, S, S)`, float32.
        residual: True minus matched landmark location :math:`(n, 2)` (row, column), in
            pixels, float32.
        match_class: Indices into :data:`zoo.trn.CLASSES` :math:`(n,)`, int8.
        terrain: Indices into the simulator's ``terrain_names`` :math:`(n,)`, int8.
    """

    condition: np.ndarray
    residual: np.ndarray
    match_class: np.ndarray
    terrain: np.ndarray


class SurfaceSimulator:
    r"""Simulates terrain-relative navigation matches.

    For each row: a terrain type is drawn by its weight and a map patch rendered (or cut from
    the user's image); the landmark template is the :math:`T \times T` centre of the map
    patch; the camera sees the :math:`W \times W` search window of the scene with a sub-pixel
    true offset :math:`\tau` of the landmark from the window centre, a small rotation and
    scale error and the camera effects; normalised cross-correlation gives the surface, whose
    quadric-refined peak :math:`\hat d` is the match. The true placement is
    :math:`d^* = (W - T) / 2 + \tau`, and the residual is :math:`d^* - \hat d`. The condition
    is the surface re-centred on its peak (:mod:`zoo.trn.matching`).

    Arguments:
        config: The settings.
        image: The user's terrain image (:func:`zoo.trn.read_terrain_image`) when
            ``config.image`` names one, else ``None``.

    Example:
        >>> simulator = SurfaceSimulator(TRNConfig())
        >>> draw = simulator.draw(np.random.default_rng(0), 4)
        >>> draw.condition.shape, draw.residual.shape
        ((4, 41, 41), (4, 2))
    """

    K = 2
    class_names: tuple[str, ...] = CLASSES

    def __init__(self, config: TRNConfig, image: np.ndarray | None = None) -> None:
        if (config.image is None) != (image is None):
            raise ValueError("give the terrain image exactly when the config names one")
        self.config = config
        self.image = image
        C = config.condition_size
        self.condition_shape = (C, C)
        if image is None:
            self.terrain_names = TERRAINS
            weights = np.array([config.terrain.get(name, 0.0) for name in TERRAINS])
            self.terrain_weights = weights / weights.sum()
        else:
            self.terrain_names = ("image",)
            self.terrain_weights = np.ones(1)
            if min(image.shape) < config.patch_size:
                raise ValueError(
                    f"terrain image is {image.shape[0]}×{image.shape[1]} pixels, smaller than "
                    f"the {config.patch_size}×{config.patch_size} map patch a "
                    f"{config.window_size}-pixel search window needs"
                )

    def draw(self, rng: np.random.Generator, n: int) -> SurfaceDraw:
        r"""Draws :math:`n` rows, in blocks of 48.

        Arguments:
            rng: The random generator, consumed block after block.
            n: The number of rows.
        """
        if n < 1:
            C = self.condition_shape[0]
            none = np.zeros(0, dtype=np.int8)
            return SurfaceDraw(
                np.zeros((0, C, C), np.float32), np.zeros((0, 2), np.float32), none, none
            )
        blocks = [self._block(rng, min(_BLOCK, n - i)) for i in range(0, n, _BLOCK)]
        keys = SurfaceDraw.__dataclass_fields__
        return SurfaceDraw(*(np.concatenate([getattr(b, k) for b in blocks]) for k in keys))

    def _patches(
        self, rng: np.random.Generator, kinds: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        P = self.config.patch_size
        if self.image is not None:
            patches = cut_patches(rng, self.image, len(kinds), P)
            return patches, patches  # an orthophoto does not change: the scene is the map
        reference = np.empty((len(kinds), P, P), dtype=np.float32)
        scene = np.empty_like(reference)
        for kind in np.unique(kinds):
            rows = np.flatnonzero(kinds == kind)
            reference[rows], scene[rows] = render_terrain(rng, TERRAINS[kind], len(rows), P)
        return reference, scene

    def _block(self, rng: np.random.Generator, n: int) -> SurfaceDraw:
        config = self.config
        kinds = rng.choice(len(self.terrain_names), n, p=self.terrain_weights).astype(np.int8)
        reference, scene = self._patches(rng, kinds)
        offset = rng.uniform(-config.max_offset, config.max_offset, (n, 2))
        if config.near_fraction > 0:
            near = rng.random(n) < config.near_fraction
            offset[near] = rng.uniform(-config.near_offset, config.near_offset, (near.sum(), 2))
        angle = np.radians(rng.uniform(-config.rotation, config.rotation, n))
        scale = 1 + rng.uniform(-config.scale, config.scale, n)
        match = match_landmarks(rng, reference, scene, offset, angle, scale, config)
        return SurfaceDraw(match.condition, match.residual, match.match_class, kinds)

    def draw_at(self, rng: np.random.Generator, offset: np.ndarray) -> SurfaceDraw:
        r"""Draws rows whose landmarks lie at given true offsets from their window centres, as
        a filter's prediction error places them in the loop, instead of the recipe's uniform
        ones; everything else is drawn as :meth:`draw` draws it.

        Arguments:
            rng: The random generator.
            offset: True offsets :math:`\tau` :math:`(n, 2)` in pixels, each within
                ``config.max_offset`` per axis, so that the map patch holds the window.

        Raises:
            ValueError: An offset beyond ``config.max_offset``.
        """
        offset = np.asarray(offset, dtype=np.float64)
        if offset.ndim != 2 or offset.shape[1] != 2:
            raise ValueError(f"offsets must be of shape (n, 2), not {offset.shape}")
        if np.abs(offset).max(initial=0.0) > self.config.max_offset:
            raise ValueError(
                f"offsets reach {np.abs(offset).max():g} px, beyond the config's max_offset "
                f"{self.config.max_offset:g}, which sizes the map patch"
            )
        n = len(offset)
        kinds = rng.choice(len(self.terrain_names), n, p=self.terrain_weights).astype(np.int8)
        reference, scene = self._patches(rng, kinds)
        angle = np.radians(rng.uniform(-self.config.rotation, self.config.rotation, n))
        scale = 1 + rng.uniform(-self.config.scale, self.config.scale, n)
        match = match_landmarks(rng, reference, scene, offset, angle, scale, self.config)
        return SurfaceDraw(match.condition, match.residual, match.match_class, kinds)

    @property
    def bounds(self) -> tuple[float, float]:
        r"""The residual bounds :math:`\pm B` in both dimensions."""
        return -self.config.residual_bound, self.config.residual_bound

    @property
    def geometry(self) -> dict[str, object]:
        r"""Template, window and surface sizes, for the manifest."""
        config = self.config
        return matcher_geometry(
            config, config.max_offset, config.near_fraction, config.near_offset
        )


def matcher_geometry(
    config: TRNConfig, max_offset: float, near_fraction: float, near_offset: float
) -> dict[str, object]:
    r"""Template, window, surface and condition sizes, the true offsets and the classes'
    thresholds of rows matched with ``config``: what a dataset's manifest records as its
    ``geometry``.

    Arguments:
        config: The matcher's settings.
        max_offset: Largest true offset per axis of the rows, in pixels.
        near_fraction: Share of the rows whose offsets are drawn within ``near_offset``.
        near_offset: Largest true offset per axis of those rows, in pixels.
    """
    return {
        "template_size": config.template_size,
        "window_size": config.window_size,
        "search_range": config.window_size - config.template_size,
        "surface_shape": [config.surface_size] * 2,
        "condition_shape": [config.condition_size] * 2,
        "patch_size": config.patch_size,
        "max_offset": max_offset,
        "near_fraction": near_fraction,
        "near_offset": near_offset,
        "recentring": "crop about the integer peak, padded with -1",
        "residual": "true minus sub-pixel peak location (row, column), pixels",
        "outlier_radius": OUTLIER_RADIUS,
        "multi_peak_ratio": MULTI_PEAK_RATIO,
        "strong_peak": STRONG_PEAK,
    }


def training_offsets_caveat(
    geometry: Mapping[str, Any], radius: float | None = None
) -> str | None:
    r"""One line for a model of TRN surfaces whose training offsets fall short of the search
    radius, as a card, ``zoo models`` and ``zoo fly`` say it; ``None`` for one that covers it.

    Its density of the surfaces beyond those offsets is an extrapolation: the learned
    ``trn-synthetic`` models (±4 px) lose track when the filter drifts beyond them
    (``benchmarks/flight.py --suite stress``), where the ``trn-loop`` models (±16 px) hold it.

    Arguments:
        geometry: A dataset's :attr:`SurfaceSimulator.geometry`, as its manifest records it.
        radius: The search radius in pixels; by default the geometry's own, half its
            ``search_range``.
    """
    offset = geometry.get("max_offset")
    if radius is None and geometry.get("search_range") is not None:
        radius = geometry["search_range"] / 2
    if offset is None or radius is None or offset >= radius:
        return None
    return (
        f"trained on true offsets within ±{offset:g} px of the window centre, short of the "
        f"{radius:g} px search radius: beyond ±{offset:g} px its density is an extrapolation, "
        "where the learned ±4 px models lose track and the trn-loop models hold it"
    )
