r"""A continuous map for flights: procedural terrain regions or a user's orthophoto.

A flight's camera sees one large map rather than the independent patches of the
``trn-surface`` source. The procedural map is a mosaic of square tiles, each of one terrain type
of :data:`zoo.trn.TERRAINS` drawn by its weight and rendered by
:func:`zoo.trn.terrain.render_terrain`, so its texture is exactly that of the dataset's patches;
the borders between tiles are displaced by a smooth random field, so regions meet along
irregular lines (shores, field edges) and not along straight seams that would make the best
landmarks of the whole map.
"""

__all__ = ["TerrainMap", "crop", "texture"]

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zoo.errors import InputError

from .config import DEFAULT_TERRAIN_WEIGHTS
from .image import read_terrain_image
from .noise import smooth_field
from .terrain import TERRAINS, render_terrain

# Tiles rendered at a time: a 640 px tile's temporaries take some 40 MB each.
_CHUNK = 4
# Peak bytes per map pixel of TerrainMap.procedural: reference and scene (float32), terrain
# (int8), region (int32) and one float32 temporary of the displaced borders; and per pixel of
# a chunk of rendered tiles, with their temporaries. Measured with tracemalloc at 1024 to
# 8192 px, the estimate is 9-24% above the peak.
_MAP_BYTES = 4 + 4 + 1 + 4 + 4
_TILE_BYTES = 48
# Candidate templates scored at a time by texture().
_BATCH = 4096


@dataclass(frozen=True)
class TerrainMap:
    r"""A map at map time and at flight time, with the terrain type of every pixel.

    Map coordinates are (row, column) in pixels, pixel :math:`(i, j)` centred on
    :math:`(i, j)`.

    Arguments:
        reference: The map the landmark templates are cut from :math:`(H, W)`, float32 in
            :math:`[0, 1]`.
        scene: The ground as the camera sees it at flight time :math:`(H, W)`, float32; it
            differs from ``reference`` where the terrain changes with time.
        terrain: Index of each pixel's terrain into ``terrain_names`` :math:`(H, W)`, int8.
        terrain_names: The terrain types: :data:`zoo.trn.TERRAINS`, or ``("image",)`` for a
            user's orthophoto.
    """

    reference: np.ndarray
    scene: np.ndarray
    terrain: np.ndarray
    terrain_names: tuple[str, ...]

    @property
    def shape(self) -> tuple[int, int]:
        r"""Height and width :math:`(H, W)` in pixels."""
        return self.reference.shape

    @classmethod
    def procedural(
        cls,
        rng: np.random.Generator,
        size: int = 4096,
        tile: int = 512,
        weights: Mapping[str, float] = DEFAULT_TERRAIN_WEIGHTS,
    ) -> "TerrainMap":
        r"""Renders a square mosaic of terrain regions.

        Each tile of :math:`tile \times tile` pixels draws a terrain type by ``weights`` and is
        rendered with a margin of :math:`tile / 8` on each side; a pixel belongs to the tile
        under it after a smooth displacement of at most that margin, so every pixel is covered
        by its own tile's rendering. Tiles are rendered per terrain type, a few at a time.

        Arguments:
            rng: The random generator.
            size: The side of the map in pixels.
            tile: The side of a terrain region in pixels, before its border is displaced.
            weights: Weight of each terrain type of :data:`zoo.trn.TERRAINS`.

        Returns:
            The map; ``terrain_names`` is :data:`zoo.trn.TERRAINS`.
        """
        p = np.array([weights.get(name, 0.0) for name in TERRAINS], dtype=np.float64)
        count = math.ceil(size / tile)
        kinds = rng.choice(len(TERRAINS), count * count, p=p / p.sum()).astype(np.int8)
        margin = tile // 8
        # B-spline fields lie within [-1, 1]: the displacement never exceeds the margin; its
        # wiggles are about half a tile long.
        cells = max(2, 2 * size // tile)
        axis = np.arange(size, dtype=np.float32)
        row = np.clip(
            (axis[:, None] + margin * smooth_field(rng, 1, size, cells)[0]) // tile, 0, count - 1
        )
        region = row.astype(np.int32)
        del row
        column = (axis[None, :] + margin * smooth_field(rng, 1, size, cells)[0]) // tile
        region *= count
        region += np.clip(column, 0, count - 1).astype(np.int32)
        del column

        reference = np.empty((size, size), dtype=np.float32)
        scene = np.empty_like(reference)
        side = tile + 2 * margin
        for kind in np.unique(kinds):
            tiles = np.flatnonzero(kinds == kind)
            for start in range(0, len(tiles), _CHUNK):
                chunk = tiles[start : start + _CHUNK]
                rendered = render_terrain(rng, TERRAINS[kind], len(chunk), side)
                for k, index in enumerate(chunk):
                    top, left = divmod(int(index), count)
                    top, left = top * tile - margin, left * tile - margin
                    rows = slice(max(top, 0), min(top + side, size))
                    cols = slice(max(left, 0), min(left + side, size))
                    mine = region[rows, cols] == index
                    local = (slice(rows.start - top, rows.stop - top),) + (
                        slice(cols.start - left, cols.stop - left),
                    )
                    for layer, patches in zip((reference, scene), rendered, strict=True):
                        layer[rows, cols][mine] = patches[k][local][mine]
        return cls(reference, scene, kinds[region], TERRAINS)

    @staticmethod
    def procedural_bytes(size: int, tile: int = 512) -> int:
        r"""About the most memory :meth:`procedural` holds at once, in bytes, an upper bound:
        17 bytes a map pixel (the map's layers, its regions and a temporary of their borders)
        and 48 bytes a pixel of the tiles rendered at a time.

        Arguments:
            size: The side of the map in pixels.
            tile: The side of a terrain region in pixels.
        """
        side = tile + 2 * (tile // 8)
        tiles = min(_CHUNK, math.ceil(size / tile) ** 2)
        return _MAP_BYTES * size * size + _TILE_BYTES * tiles * side * side

    @classmethod
    def from_image(cls, path: Path, min_size: int = 1) -> "TerrainMap":
        r"""A user's orthophoto or map as the terrain (:func:`zoo.trn.read_terrain_image`).

        An orthophoto does not change between map and flight: the scene is the reference, as
        in the ``trn-surface`` source.

        Arguments:
            path: The image file: PNG, TIFF or ``.npy``.
            min_size: The smallest height and width accepted, in pixels.

        Raises:
            InputError: The file is missing, unreadable, too small, non-finite or constant.
        """
        path = Path(path)
        try:
            image = read_terrain_image(path, min_size)
        except ValueError as error:
            message = str(error)
            # numpy's own errors on a file that is not an array do not name it.
            if str(path) not in message:
                message = f"cannot read terrain image {path}: {message}"
            raise InputError(message) from None
        return cls(image, image, np.zeros(image.shape, dtype=np.int8), ("image",))

    def label(self, points: np.ndarray) -> np.ndarray:
        r"""The terrain index at map points :math:`(n, 2)`, by their nearest pixel."""
        index = np.rint(points).astype(np.intp)
        height, width = self.shape
        return self.terrain[
            np.clip(index[:, 0], 0, height - 1), np.clip(index[:, 1], 0, width - 1)
        ]


def crop(image: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    r"""Square patches of an image centred on map points; pixels beyond the border repeat it.

    Arguments:
        image: The map layer :math:`(H, W)`.
        centres: Patch centres :math:`(n, 2)` (row, column); :math:`c - (size - 1) / 2` must be
            a whole number of pixels.
        size: The side of the patches.

    Returns:
        Patches :math:`(n, size, size)`, of the image's dtype.
    """
    corner = np.rint(np.asarray(centres) - (size - 1) / 2).astype(np.intp)
    axis = np.arange(size)
    rows = np.clip(corner[:, 0, None] + axis, 0, image.shape[0] - 1)
    cols = np.clip(corner[:, 1, None] + axis, 0, image.shape[1] - 1)
    return image[rows[:, :, None], cols[:, None, :]]


def texture(image: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    r"""How well a template pins down its location: the weakest direction's gradient.

    The square root of the smaller eigenvalue of the structure tensor (the mean outer product
    of the central-difference gradient over the :math:`size \times size` template), in grey
    levels per pixel: high only where the template has texture in every direction, low on flat
    ground and on a lone straight edge, which a match can slide along.

    Arguments:
        image: The map layer :math:`(H, W)`.
        centres: Template centres :math:`(n, 2)`, as for :func:`crop`.
        size: The template side :math:`T`.

    Returns:
        Scores :math:`(n,)`, float64.

    References:
        | Good Features to Track (Shi et al., 1994)
        | https://doi.org/10.1109/CVPR.1994.323794
    """
    scores = np.empty(len(centres))
    for start in range(0, len(centres), _BATCH):
        patch = crop(image, centres[start : start + _BATCH], size + 2).astype(np.float32)
        gy = (patch[:, 2:, 1:-1] - patch[:, :-2, 1:-1]) / 2
        gx = (patch[:, 1:-1, 2:] - patch[:, 1:-1, :-2]) / 2
        yy, xx = (gy * gy).mean(axis=(1, 2)), (gx * gx).mean(axis=(1, 2))
        xy = (gy * gx).mean(axis=(1, 2))
        smaller = (yy + xx) / 2 - np.sqrt(((yy - xx) / 2) ** 2 + xy * xy)
        scores[start : start + _BATCH] = np.sqrt(np.maximum(smaller, 0))
    return scores
