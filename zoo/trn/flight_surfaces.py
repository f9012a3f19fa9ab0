r"""Surfaces drawn the way a flight draws them: its own landmarks matched on its own map.

A flight (:class:`~zoo.trn.flight.Flight`) keeps the most textured of its candidate
landmarks (``[landmarks] keep``) and matches them on one map, where the ``trn-surface``
source matches random patches; a model trained on random patches of a user's map flies that
map worse than one trained on the surfaces the flight's own observation draws. Per row,
:class:`FlightSurfaces` draws a landmark uniformly from the flight's database, a true offset
of it from its window centre (:class:`Offsets`), a rotation and a scale error within the
matcher's ranges, and matches it as :meth:`Flight.observe <zoo.trn.flight.Flight.observe>`
does: the reference patch and the scene patch cut from the map about the landmark, the scene
patch grown to hold an offset beyond the matcher's ``max_offset``, then
:func:`zoo.trn.match_landmarks`. Unlike a frame, every row draws its own offset, rotation and
scale.

A dataset recipe of source ``trn-flight`` names the flight recipe (``flights/*.toml``; its map
may be procedural or the user's own ``[map] image``) and the offsets; the matcher, the camera
effects and the map come from the flight recipe, so it takes no ``[simulator]`` table::

    name = "trn-flight-ortho"
    version = "1.0.0"
    source = "trn-flight"
    description = "The ortho flight's own landmarks, offsets over the whole search range."
    seed = 7
    K = 2                      # the default, and the only choice
    shard_rows = 10000
    bounds = [-32.5, 32.5]     # optional: ±B with 2B odd; by default S / 2 + ceil(max)

    [splits]
    train = 100000
    val = 10000
    test = 10000

    [flight]
    recipe = "../flights/ortho.toml"   # relative to this recipe's folder

    [offsets]
    max = 16.0           # px per axis; by default the matcher's search radius (W - T) / 2
    near_fraction = 0.5  # the share of rows drawn within ±near instead; by default 0
    near = 4.0           # px; by default 4, or max if that is smaller

The recipe's hash covers the flight recipe's bytes and its map image's, so a changed flight
or map needs a new dataset version.
"""

__all__ = ["FlightDraw", "FlightSurfaces", "Offsets"]

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import TRNConfig
from .flight import Flight, scene_growth
from .matching import CLASSES
from .source import _BLOCK, match_landmarks, matcher_geometry
from .terrain_map import crop


@dataclass(frozen=True)
class Offsets:
    r"""The true offsets of the landmarks from their window centres, uniform per axis.

    A share ``near_fraction`` of the rows draws its offsets within :math:`\pm` ``near``, as a
    filter that holds its lock places its windows, the others within :math:`\pm` ``max``.

    Arguments:
        max: Largest offset per axis, in pixels, above 0.
        near_fraction: Share of the rows drawn within ``near``, in :math:`[0, 1]`.
        near: Largest offset per axis of those rows, in pixels, in :math:`(0, max]`.
    """

    max: float
    near_fraction: float = 0.0
    near: float = 4.0

    def __post_init__(self) -> None:
        for key in ("max", "near_fraction", "near"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{key} must be finite, got {value!r}")
        if not self.max > 0:
            raise ValueError(f"max must be above 0 px, got {self.max:g}")
        if not 0 <= self.near_fraction <= 1:
            raise ValueError(f"near_fraction is a share in [0, 1], got {self.near_fraction:g}")
        if not 0 < self.near <= self.max:
            raise ValueError(f"near must lie in (0, max = {self.max:g}] px, got {self.near:g}")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], config: TRNConfig) -> "Offsets":
        r"""The offsets of a recipe's ``[offsets]`` table, defaults filled in for a matcher.

        Arguments:
            table: The table: ``max``, ``near_fraction`` and ``near``, each optional.
            config: The matcher, whose search radius :math:`(W - T) / 2` is the default and
                the largest ``max``.

        Raises:
            ValueError: An unknown key, or a value of the wrong type or out of range.
        """
        unknown = sorted(set(table) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; known keys: max, near, near_fraction")
        radius = (config.window_size - config.template_size) / 2
        values = {key: float(v) if _whole(v) else v for key, v in table.items()}
        largest = values.get("max", radius)
        near = min(4.0, largest) if isinstance(largest, float) else 4.0
        offsets = cls(**{"max": radius, "near": near, **values})
        if offsets.max > radius:
            raise ValueError(
                f"max = {offsets.max:g} px exceeds the matcher's {radius:g} px search radius "
                "(half of window_size - template_size)"
            )
        return offsets

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        r"""Offsets :math:`(n, 2)` in pixels, float64."""
        offset = rng.uniform(-self.max, self.max, (n, 2))
        if self.near_fraction > 0:
            near = rng.random(n) < self.near_fraction
            offset[near] = rng.uniform(-self.near, self.near, (near.sum(), 2))
        return offset


@dataclass
class FlightDraw:
    r"""Rows of :class:`FlightSurfaces`.

    Arguments:
        condition: Similarity surfaces re-centred on their peaks :math:`(n, C, C)`, float32.
        residual: True minus matched landmark location :math:`(n, 2)` (row, column), in
            pixels, float32.
        match_class: Indices into :data:`zoo.trn.CLASSES` :math:`(n,)`, int8.
        terrain: Indices into the flight's ``terrain_names`` :math:`(n,)`, int8.
        landmark: Indices into the flight's landmark database :math:`(n,)`.
        offset: True offsets of the landmarks from their window centres :math:`(n, 2)`, in
            pixels, float64.
    """

    condition: np.ndarray
    residual: np.ndarray
    match_class: np.ndarray
    terrain: np.ndarray
    landmark: np.ndarray
    offset: np.ndarray


class FlightSurfaces:
    r"""Matches of a flight's landmarks, drawn independently row by row.

    Arguments:
        flight: The flight, whose map, landmark database and matcher the rows use.
        offsets: The true offsets, within the matcher's search radius.

    Raises:
        ValueError: ``offsets.max`` exceeds the search radius, or the flight has no landmarks.

    Example:
        >>> from zoo.trn.flight import Flight
        >>> from zoo.trn.flight_recipe import parse_flight_recipe
        >>> recipe = parse_flight_recipe(
        ...     {"name": "x", "seed": 1, "map": {"size": 512, "tile": 128},
        ...      "camera": {"footprint": 384}}
        ... )
        >>> surfaces = FlightSurfaces(Flight.from_recipe(recipe), Offsets(16.0))
        >>> draw = surfaces.draw(np.random.default_rng(0), 4)
        >>> draw.condition.shape, draw.residual.shape
        ((4, 41, 41), (4, 2))
    """

    K = 2
    class_names: tuple[str, ...] = CLASSES

    def __init__(self, flight: Flight, offsets: Offsets) -> None:
        config = flight.config
        radius = (config.window_size - config.template_size) / 2
        if offsets.max > radius:
            raise ValueError(
                f"offsets reach {offsets.max:g} px, beyond the matcher's {radius:g} px search "
                "radius"
            )
        if len(flight.landmarks) == 0:
            raise ValueError(
                f"flight {flight.recipe.name!r} has no landmarks: lower its [landmarks] "
                "min_texture"
            )
        self.flight = flight
        self.offsets = offsets
        self.config = config
        C = config.condition_size
        self.condition_shape = (C, C)
        self.terrain_names = flight.terrain_names

    def draw(self, rng: np.random.Generator, n: int) -> FlightDraw:
        r"""Draws :math:`n` rows, in blocks of 48.

        Arguments:
            rng: The random generator, consumed block after block.
            n: The number of rows.
        """
        blocks = [self._block(rng, min(_BLOCK, n - i)) for i in range(0, n, _BLOCK)]
        if not blocks:
            blocks = [self._empty()]
        keys = FlightDraw.__dataclass_fields__
        return FlightDraw(*(np.concatenate([getattr(b, k) for b in blocks]) for k in keys))

    def _block(self, rng: np.random.Generator, n: int) -> FlightDraw:
        config, flight = self.config, self.flight
        landmark = rng.integers(len(flight.landmarks), size=n)
        offset = self.offsets.draw(rng, n)
        angle = np.radians(rng.uniform(-config.rotation, config.rotation, n))
        scale = 1 + rng.uniform(-config.scale, config.scale, n)
        # As Flight.observe grows a frame's scene patch: by the block's largest offset.
        grow = scene_growth(config, offset)
        points = flight.landmarks[landmark]
        P = config.patch_size
        reference = crop(flight.map.reference, points, P)
        scene = crop(flight.map.scene, points, P + 2 * grow)
        match = match_landmarks(rng, reference, scene, offset, angle, scale, config)
        terrain = flight.landmark_terrain[landmark]
        return FlightDraw(
            match.condition, match.residual, match.match_class, terrain, landmark, offset
        )

    def _empty(self) -> FlightDraw:
        C = self.condition_shape[0]
        none = np.zeros(0, dtype=np.int8)
        return FlightDraw(
            np.zeros((0, C, C), np.float32),
            np.zeros((0, 2), np.float32),
            none,
            none,
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 2)),
        )

    @property
    def geometry(self) -> dict[str, object]:
        r"""The matcher's sizes, the offsets, and the flight's name, map and database, for the
        manifest; no path."""
        config, flight, offsets = self.config, self.flight, self.offsets
        return {
            **matcher_geometry(config, offsets.max, offsets.near_fraction, offsets.near),
            "flight": flight.recipe.name,
            "map": "procedural" if flight.recipe.map.image is None else "image",
            "map_size": list(flight.map.shape),
            "landmarks": len(flight.landmarks),
            "landmark_choice": "uniform over the flight's landmark database",
            "matcher_max_offset": config.max_offset,
        }


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
