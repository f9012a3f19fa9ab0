r"""Procedural reference maps of the terrain a TRN flight covers, at map and at capture time.

Each terrain renders square patches in float32 grey levels of :math:`[0, 1]`, vectorised over a
batch, as a pair: the reference map the landmark template is cut from, and the scene as the
camera sees it later. The pair differs only where the terrain itself changes with time: the
sun over mountain relief, harvested fields, waves on water. Camera effects come on top
(:mod:`zoo.trn.camera`).

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V: flights over urban, agricultural, grassland, forest, valley, lake and mountain)
"""

__all__ = ["TERRAINS", "render_terrain"]

from collections.abc import Callable

import numpy as np

from .noise import band_spectrum, power_spectrum, smooth_field, spectral_field

TERRAINS = ("urban", "agricultural", "grassland", "forest", "water", "mountain")
r"""The procedural terrain types, in the order of their integer labels."""

Pair = tuple[np.ndarray, np.ndarray]
F = np.float32

# Lookup tables of per-block values are indexed modulo this: far more blocks than a patch holds.
_TABLE = 16


class _Grid:
    r"""A grid of cells rotated by a random angle and offset at random over square patches.

    Cell coordinates are outer sums of two per-patch lines, one full-size addition each; a
    cell's index (modulo :data:`_TABLE` in each direction, offset by the patch) looks up its
    values in per-patch tables of :math:`_TABLE^2` entries.

    Attributes:
        fu, fv: Position inside the cell, as fractions in :math:`[0, 1)` of each period.
        cell: Flat indices into the ravelled tables :math:`(n, _TABLE^2)`.
    """

    def __init__(self, rng: np.random.Generator, n: int, size: int, period: np.ndarray) -> None:
        axis = np.arange(size, dtype=F) - F((size - 1) / 2)
        angle = rng.uniform(0, np.pi / 2, n)
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        shift = rng.uniform(0, 1000, (2, n, 1))
        # u = (c x + s y) / p_u and v = (c y - s x) / p_v; the shift keeps both positive, so
        # truncation is the floor.
        along_u = ((c * axis + shift[0]) / period[0]).astype(F)[:, None, :]
        along_v = ((shift[1] - s * axis) / period[1]).astype(F)[:, None, :]
        u = along_u + (s * axis / period[0]).astype(F)[:, :, None]
        v = along_v + (c * axis / period[1]).astype(F)[:, :, None]
        cu, cv = u.astype(np.int32), v.astype(np.int32)
        u -= cu
        v -= cv
        self.fu, self.fv = u, v
        cu &= _TABLE - 1
        cu <<= _TABLE.bit_length() - 1
        cv &= _TABLE - 1
        cu |= cv
        cu += (np.arange(n, dtype=np.int32) * _TABLE * _TABLE)[:, None, None]
        self.cell = cu

    def lookup(self, table: np.ndarray) -> np.ndarray:
        r"""The value of each pixel's cell in per-patch tables :math:`(n, _TABLE^2)`."""
        return table.ravel().take(self.cell)


def _texture(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    r"""Fine ground texture with features of about two pixels, standard deviation about 0.8."""
    return smooth_field(rng, n, size, size // 2) * F(3)


def urban(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""Road grids with building blocks of varied size and a few open lots; a fifth of the
    districts have near-identical roofs, whose repeated texture makes several strong peaks."""
    period = rng.uniform(11, 19, (2, n, 1))
    grid = _Grid(rng, n, size, period)
    cells = (n, _TABLE * _TABLE)
    # In fractions of a period: the road along the low edge of each cell, the lot beyond it
    # with its centre, and each building's half-extent about that centre (none on open lots).
    road = rng.uniform(1.8, 3.5, (n, 1)) / period
    centre = (1 + road) / 2
    margin = np.where(rng.random(cells) < 0.12, 10.0, rng.uniform(0.8, 3.0, cells))
    half = [
        grid.lookup((c - r - margin / p).astype(F))
        for c, r, p in zip(centre, road, period, strict=True)
    ]
    du = grid.fu - centre[0].astype(F)[:, :, None]
    dv = grid.fv - centre[1].astype(F)[:, :, None]
    au, av = np.abs(du), np.abs(dv)
    lot_u, lot_v = ((1 - road) / 2).astype(F)[:, :, :, None]
    lot = (au <= lot_u) & (av <= lot_v)
    across = av < half[1]
    building = (au < half[0]) & across
    # The sun casts each building's shadow onto its lot beyond the far edge.
    shadow = (du >= half[0]) & (du < half[0] + road[0].astype(F)[:, :, None]) & across
    regular = rng.random(n) < 0.2
    spread = np.where(regular, 0.03, rng.uniform(0.25, 0.6, n)).astype(F)[:, None]
    roofs = rng.uniform(0.35, 0.8, (n, 1)).astype(F)
    roofs = roofs + spread * (rng.random(cells, dtype=F) - F(0.5))
    yard = rng.uniform(0.3, 0.45, (n, 1, 1)).astype(F)
    image = np.where(building, grid.lookup(roofs), np.where(shadow, F(0.12), yard))
    image = np.where(lot, image, rng.uniform(0.55, 0.7, (n, 1, 1)).astype(F))
    image += F(0.03) * _texture(rng, n, size)
    return image, image


def agricultural(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""A patchwork of fields, plain or (two in five) striped with crop rows of 3 to 7 pixels,
    some of which are harvested between the map and the flight."""
    period = rng.uniform(18, 40, (2, n, 1))
    grid = _Grid(rng, n, size, period)
    cells = (n, _TABLE * _TABLE)
    tone = rng.uniform(0.25, 0.75, cells).astype(F)
    amplitude = np.where(rng.random(cells) < 0.4, rng.uniform(0.03, 0.12, cells), 0).astype(F)
    along_u = rng.random(cells) < 0.5
    # Radians of crop-row phase per unit of the cell fraction, along u or along v.
    wavelength = rng.uniform(3, 7, cells)
    frequency = (2 * np.pi * np.where(along_u, period[0], period[1]) / wavelength).astype(F)
    harvested = rng.random(cells) < 0.15
    change = np.where(harvested, rng.uniform(-0.25, 0.25, cells), 0).astype(F)
    later_amplitude = np.where(harvested, amplitude * rng.random(cells), amplitude).astype(F)

    rows = np.sin(np.where(grid.lookup(along_u), grid.fu, grid.fv) * grid.lookup(frequency))
    # Half the patchworks have hedges, a pixel wide, along the field edges.
    edge_u, edge_v = (1 / period).astype(F)[:, :, :, None]
    hedges = (rng.random((n, 1, 1)) < 0.5) & ((grid.fu < edge_u) | (grid.fv < edge_v))
    ground = grid.lookup(tone) + F(0.03) * _texture(rng, n, size)
    reference = np.where(hedges, F(0.15), ground + grid.lookup(amplitude) * rows)
    later = ground + grid.lookup(change) + grid.lookup(later_amplitude) * rows
    return reference, np.where(hedges, F(0.15), later)


def grassland(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""Low-contrast fractal texture with paths and bushes: the peak is broad and weak."""
    beta = rng.uniform(2.2, 3.0, n)
    image = rng.uniform(0.4, 0.6, (n, 1, 1)).astype(F)
    image = image + F(0.06) * spectral_field(rng, power_spectrum(size, beta))
    patches = smooth_field(rng, n, size, max(2, size // 12))
    image += np.where(patches > 0.35, F(-0.12), F(0))
    return image, image


def forest(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""Dark canopy of tree crowns 3.5 to 7 pixels across, with lighter clearings."""
    crowns = np.tanh(2 * spectral_field(rng, band_spectrum(size, rng.uniform(3.5, 7, n))))
    image = rng.uniform(0.12, 0.25, (n, 1, 1)).astype(F) + F(0.09) * crowns
    clearing = smooth_field(rng, n, size, 3) > rng.uniform(0.15, 0.5, (n, 1, 1))
    image = np.where(clearing, F(0.45) + F(0.3) * (image - F(0.2)), image)
    return image, image


def water(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""Almost textureless water whose faint ripples change between map and flight; two in
    five patches hold a shoreline, the only feature that can be matched."""
    tone = rng.uniform(0.1, 0.3, (n, 1, 1)).astype(F)
    ripples = F(0.006) * spectral_field(rng, band_spectrum(size, rng.uniform(2.5, 5, n)))
    # The synthesised field is periodic: half a period away it is another, unrelated sea.
    later = np.roll(ripples, (size // 2, size // 2), axis=(1, 2))
    shore = rng.random((n, 1, 1)) < 0.4
    land = shore & (smooth_field(rng, n, size, 2) > rng.uniform(-0.15, 0.15, (n, 1, 1)))
    ground = F(0.45) + F(0.08) * _texture(rng, n, size)
    return np.where(land, ground, tone + ripples), np.where(land, ground, tone + later)


def mountain(rng: np.random.Generator, n: int, size: int) -> Pair:
    r"""Fractal relief under Lambertian hill shading; the sun moves between map and flight, so
    slopes brighten, darken and fall into shadow."""
    height = spectral_field(rng, power_spectrum(size, rng.uniform(3.4, 4.2, n)))
    # Central differences (twice the slope) of a relief of 4 to 16 pixels per standard deviation.
    height *= rng.uniform(2, 8, (n, 1, 1)).astype(F)
    gy, gx = np.empty_like(height), np.empty_like(height)
    np.subtract(height[:, 2:], height[:, :-2], out=gy[:, 1:-1])
    np.subtract(height[:, :, 2:], height[:, :, :-2], out=gx[:, :, 1:-1])
    gy[:, 0], gy[:, -1], gx[:, :, 0], gx[:, :, -1] = gy[:, 1], gy[:, -2], gx[:, :, 1], gx[:, :, -2]
    # Unit normals (-gx, -gy, 1) / |.|, scaled by the 0.8 of the shading's contrast.
    scale = F(0.8) / np.sqrt(gx * gx + gy * gy + 1)
    gx *= scale
    gy *= scale
    azimuth = rng.uniform(0, 2 * np.pi, n)
    elevation = rng.uniform(np.radians(25), np.radians(60), n)
    later_azimuth = azimuth + rng.uniform(-1, 1, n) * np.radians(35)
    later_elevation = np.clip(elevation + rng.uniform(-1, 1, n) * np.radians(10), 0.2, 1.3)
    images = []
    for a, e in ((azimuth, elevation), (later_azimuth, later_elevation)):
        sx, sy, sz = (
            x.astype(F)[:, None, None]
            for x in (np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e))
        )
        shade = sz * scale - sx * gx - sy * gy
        images.append(np.maximum(shade, 0, out=shade) + F(0.08))
    return images[0], images[1]


RENDERERS: dict[str, Callable[[np.random.Generator, int, int], Pair]] = {
    "urban": urban,
    "agricultural": agricultural,
    "grassland": grassland,
    "forest": forest,
    "water": water,
    "mountain": mountain,
}


def render_terrain(rng: np.random.Generator, kind: str, n: int, size: int) -> Pair:
    r"""Renders :math:`n` patches of one terrain type.

    Arguments:
        rng: The random generator.
        kind: One of :data:`TERRAINS`.
        n: The number of patches.
        size: The side of each square patch in pixels.

    Returns:
        The reference maps and the scenes at capture time, each :math:`(n, size, size)`,
        float32, clipped to :math:`[0, 1]`.
    """
    reference, scene = RENDERERS[kind](rng, n, size)
    if scene is reference:
        return (np.clip(reference, 0, 1, out=reference),) * 2
    return np.clip(reference, 0, 1, out=reference), np.clip(scene, 0, 1, out=scene)
