r"""Flight recipes: the TOML file that fully determines a simulated TRN flight.

A recipe names the map, the camera and its matcher, the landmark database, the odometry's drift
and the prior on the start; nothing about the estimator that flies it. Every key is optional
but ``name`` and ``seed``; unknown keys are refused::

    name = "tiny"
    seed = 11
    frames = 12

    [map]
    size = 1024          # or image = "ortho.npy", relative to the recipe's folder
    tile = 256
    terrain = {urban = 1.0, mountain = 1.0}

    [camera]
    frame_rate = 2.0     # Hz
    speed = 40.0         # px per second: m/s at 1 m per pixel
    footprint = 384      # side of the camera image, px
    template_size = 32   # and every other key of a trn-surface [simulator] table
    rotation = 3.0

    [landmarks]
    per_frame = 10
    spacing = 32
    keep = 0.5

    [odometry]
    noise = 0.5
    bias = 0.1
    bias_walk = 0.01

    [start]
    std = 3.0
"""

__all__ = [
    "CameraSettings",
    "FlightRecipe",
    "LandmarkSettings",
    "MapSettings",
    "OdometrySettings",
    "StartSettings",
    "load_flight_recipe",
    "parse_flight_recipe",
]

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from zoo.core.files import read_toml
from zoo.errors import InputError

from .camera import CameraEffects
from .config import DEFAULT_TERRAIN_WEIGHTS, TRNConfig
from .terrain import TERRAINS
from .terrain_map import TerrainMap

NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9._-]*$")

# The [simulator] keys of a trn-surface recipe that describe the matcher and the camera; the
# terrain belongs to [map].
_MATCHER_KEYS = (
    set(TRNConfig.__dataclass_fields__) - {"terrain", "image", "effects", "bound"}
) | set(CameraEffects.__dataclass_fields__)


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    return (_whole(value) or isinstance(value, float)) and math.isfinite(value)


@dataclass(frozen=True)
class MapSettings:
    r"""The map the flight covers: procedural terrain regions or a user's orthophoto.

    Arguments:
        size: Side of the square procedural map in pixels (1 px = 1 m); at least the camera
            footprint plus a matching patch, so the camera can fly in it.
        tile: Side of a procedural terrain region in pixels, at least 64.
        terrain: Weight of each terrain type of :data:`zoo.trn.TERRAINS` among the regions.
        image: A user's orthophoto or map (PNG, TIFF or ``.npy``) instead of procedural
            terrain; ``None`` for procedural terrain. In a recipe file it is relative to the
            recipe's folder, and ``size``, ``tile`` and ``terrain`` may not be given with it.
    """

    size: int = 4096
    tile: int = 512
    terrain: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TERRAIN_WEIGHTS))
    image: Path | None = None

    def __post_init__(self) -> None:
        _check(
            _whole(self.size) and self.size >= 128,
            f"size must be an integer of at least 128, got {self.size!r}",
        )
        _check(
            _whole(self.tile) and 64 <= self.tile,
            f"tile must be an integer of at least 64, got {self.tile!r}",
        )
        unknown = sorted(set(self.terrain) - set(TERRAINS))
        _check(not unknown, f"unknown terrain {unknown[:1]}; terrains: {', '.join(TERRAINS)}")
        weights = list(self.terrain.values())
        _check(
            all(_finite(w) and w >= 0 for w in weights) and sum(weights) > 0,
            "terrain weights must be non-negative numbers with a positive sum",
        )


@dataclass(frozen=True)
class CameraSettings:
    r"""The nadir camera, its frames and the landmark matcher.

    Arguments:
        frame_rate: Camera frames per second, in Hz.
        speed: Ground speed in pixels per second (m/s at 1 m per pixel); the camera moves
            ``speed / frame_rate`` pixels between frames.
        footprint: Side of the square camera image on the ground, in pixels; a landmark is in
            view when its whole search window is in the image.
        matcher: Template and window sizes, the largest offset the re-centred condition is
            sized for, the rotation and scale error ranges and the camera effects: the keys
            of a ``trn-surface`` recipe's ``[simulator]`` table but ``terrain`` and ``image``
            (:meth:`zoo.trn.TRNConfig.from_mapping`), flat in ``[camera]``.
    """

    frame_rate: float = 2.0
    speed: float = 40.0
    footprint: int = 640
    matcher: TRNConfig = field(default_factory=TRNConfig)

    def __post_init__(self) -> None:
        for key in ("frame_rate", "speed"):
            value = getattr(self, key)
            _check(_finite(value) and value > 0, f"{key} must be positive, got {value}")
        W = self.matcher.window_size
        _check(
            _whole(self.footprint) and self.footprint > W,
            f"footprint must be an integer above window_size ({W}), got {self.footprint}",
        )
        _check(self.matcher.image is None, "the map image belongs in [map], not [camera]")

    @property
    def step(self) -> float:
        r"""Ground distance between consecutive frames, in pixels."""
        return self.speed / self.frame_rate


@dataclass(frozen=True)
class LandmarkSettings:
    r"""The landmark database and how many landmarks a frame matches.

    Candidate landmarks lie on a square grid over the map; those with the most texture (the
    weakest direction of their template's gradient, :func:`zoo.trn.terrain_map.texture`)
    are kept.

    Arguments:
        per_frame: Most landmarks matched per frame :math:`L`, drawn at random among those in
            view.
        spacing: Distance between candidate landmark centres in pixels.
        keep: Fraction of the candidates kept, the most textured first, in :math:`(0, 1]`.
        min_texture: Least texture score of a kept landmark, in grey levels per pixel (water
            scores about 0.005, grassland 0.015, urban 0.07); 0 keeps ``keep`` of them all.
    """

    per_frame: int = 30
    spacing: int = 32
    keep: float = 0.5
    min_texture: float = 0.0

    def __post_init__(self) -> None:
        for key in ("per_frame", "spacing"):
            value = getattr(self, key)
            _check(
                _whole(value) and value >= 1,
                f"{key} must be an integer of at least 1, got {value!r}",
            )
        _check(
            _finite(self.keep) and 0 < self.keep <= 1, f"keep must lie in (0, 1], got {self.keep}"
        )
        _check(
            _finite(self.min_texture) and self.min_texture >= 0,
            f"min_texture must be non-negative, got {self.min_texture}",
        )


@dataclass(frozen=True)
class OdometrySettings:
    r"""INS-like drift of the measured displacement between frames.

    The odometry of frame :math:`t` to :math:`t + 1` is the true displacement plus a bias
    :math:`b_t` and white noise; :math:`b_0` is Gaussian and :math:`b_t` a Gaussian random
    walk, independently per axis.

    Arguments:
        noise: Standard deviation of the white noise per frame, in pixels.
        bias: Standard deviation of the initial bias :math:`b_0`, in pixels per frame.
        bias_walk: Standard deviation of the bias's step per frame, in pixels per frame.
    """

    noise: float = 0.5
    bias: float = 0.1
    bias_walk: float = 0.01

    def __post_init__(self) -> None:
        for key in ("noise", "bias", "bias_walk"):
            value = getattr(self, key)
            _check(_finite(value) and value >= 0, f"{key} must be non-negative, got {value}")


@dataclass(frozen=True)
class StartSettings:
    r"""The estimator's prior on the first camera position.

    Arguments:
        std: Standard deviation of the initial position error per axis, in pixels: the
            flight's start estimate is the truth plus Gaussian noise of this spread.
    """

    std: float = 3.0

    def __post_init__(self) -> None:
        _check(_finite(self.std) and self.std >= 0, f"std must be non-negative, got {self.std}")


@dataclass(frozen=True)
class FlightRecipe:
    r"""A validated flight recipe with every default filled in.

    Arguments:
        name: Flight name, lower-case letters, digits, ``.``, ``_`` and ``-``.
        seed: Root of every random stream of the flight (map, trajectory, landmarks, odometry
            and each frame's camera).
        frames: Number of camera frames.
        map: The map.
        camera: The camera and matcher.
        landmarks: The landmark database.
        odometry: The odometry's drift.
        start: The prior on the start.
        description: Free text.
    """

    name: str
    seed: int
    frames: int = 200
    map: MapSettings = field(default_factory=MapSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    landmarks: LandmarkSettings = field(default_factory=LandmarkSettings)
    odometry: OdometrySettings = field(default_factory=OdometrySettings)
    start: StartSettings = field(default_factory=StartSettings)
    description: str = ""

    def __post_init__(self) -> None:
        _check(
            isinstance(self.name, str) and bool(NAME_PATTERN.match(self.name)),
            f"name {self.name!r} must be lower-case letters, digits, '.', '_' or '-'",
        )
        _check(
            _whole(self.seed) and self.seed >= 0,
            f"seed must be a non-negative integer, got {self.seed!r}",
        )
        _check(
            _whole(self.frames) and self.frames >= 1,
            f"frames must be an integer of at least 1, got {self.frames!r}",
        )
        # A start or a step of drift beyond the search radius puts every search window where
        # the landmark is not: no match can be right, and the flight measures nothing.
        radius = self.camera.matcher.surface_size // 2
        _check(
            self.start.std <= radius,
            f"[start] std = {self.start.std:g} px exceeds the matcher's {radius} px search "
            "radius: the windows would miss the landmarks from the first frame",
        )
        for key in ("noise", "bias"):
            value = getattr(self.odometry, key)
            _check(
                value <= radius,
                f"[odometry] {key} = {value:g} px a frame exceeds the matcher's {radius} px "
                "search radius: one frame's drift would take the windows off the landmarks",
            )
        least = self.min_map_size
        _check(
            self.map.image is not None or self.map.size >= least,
            f"[map] size {self.map.size} is smaller than the {least} px the "
            f"{self.camera.footprint} px footprint and its matching patches need",
        )

    @property
    def min_map_size(self) -> int:
        r"""The least map side: the camera footprint and a matching patch beyond its windows."""
        return self.camera.footprint + self.camera.matcher.patch_size


def load_flight_recipe(path: str | Path) -> FlightRecipe:
    r"""Reads and validates a flight recipe; a map image is read and checked too.

    Raises:
        InputError: The file is missing or does not parse; a key is unknown, of the wrong type
            or out of range; the map image cannot be read or is smaller than the footprint
            and its matching patches.
    """
    path = Path(path)
    data = read_toml(path, "flight recipe")
    try:
        recipe = parse_flight_recipe(data, folder=path.parent)
    except InputError as error:
        raise InputError(f"flight recipe {path}: {error}") from None
    if recipe.map.image is not None:
        try:
            TerrainMap.from_image(recipe.map.image, recipe.min_map_size)
        except InputError as error:
            raise InputError(f"flight recipe {path}: [map] image: {error}") from None
    return recipe


_TOP = {"name": str, "seed": int, "frames": int, "description": str}
_SECTIONS = ("map", "camera", "landmarks", "odometry", "start")
_KINDS: dict[str, dict[str, type]] = {
    "map": {"size": int, "tile": int},
    "camera": {"frame_rate": float, "speed": float, "footprint": int},
    "landmarks": {"per_frame": int, "spacing": int, "keep": float, "min_texture": float},
    "odometry": {"noise": float, "bias": float, "bias_walk": float},
    "start": {"std": float},
}
_SETTINGS = {
    "landmarks": LandmarkSettings,
    "odometry": OdometrySettings,
    "start": StartSettings,
}


def parse_flight_recipe(data: Mapping[str, Any], folder: Path = Path(".")) -> FlightRecipe:
    r"""Validates the parsed TOML of a flight recipe and fills in defaults.

    Arguments:
        data: The parsed TOML.
        folder: The folder a map image path is relative to.

    Raises:
        InputError: An unknown key, a value of the wrong type or out of range.
    """
    try:
        _known(data, {*_TOP, *_SECTIONS})
        for key in ("name", "seed"):
            if key not in data:
                raise ValueError(f"missing key {key!r}")
        top = {key: _typed(data[key], kind, key) for key, kind in _TOP.items() if key in data}
    except ValueError as error:
        raise InputError(str(error)) from None
    sections: dict[str, Any] = {}
    for section in _SECTIONS:
        table = data.get(section, {})
        try:
            if not isinstance(table, Mapping):
                raise ValueError("must be a table")
            if section == "map":
                sections[section] = _map(table, folder)
            elif section == "camera":
                sections[section] = _camera(table)
            else:
                sections[section] = _SETTINGS[section](**_fields(table, _KINDS[section]))
        except ValueError as error:
            raise InputError(f"[{section}] {error}") from None
    try:
        return FlightRecipe(**top, **sections)
    except ValueError as error:
        raise InputError(str(error)) from None


def _known(table: Mapping[str, Any], keys: set[str]) -> None:
    unknown = sorted(set(table) - keys)
    if unknown:
        raise ValueError(f"unknown key {unknown[0]!r}; known keys: {', '.join(sorted(keys))}")


def _typed(value: Any, kind: type, key: str) -> Any:
    if kind is float and _whole(value):
        return float(value)
    if isinstance(value, bool) or not isinstance(value, kind):
        names = {int: "an integer", float: "a number", str: "a string"}
        raise ValueError(f"{key} must be {names[kind]}, got {value!r}")
    return value


def _fields(table: Mapping[str, Any], kinds: Mapping[str, type]) -> dict[str, Any]:
    _known(table, set(kinds))
    return {key: _typed(value, kinds[key], key) for key, value in table.items()}


def _map(table: Mapping[str, Any], folder: Path) -> MapSettings:
    _known(table, {*_KINDS["map"], "terrain", "image"})
    if "image" in table:
        others = sorted(set(table) - {"image"})
        if others:
            raise ValueError(f"give either image or {others[0]}, not both")
        return MapSettings(image=folder / _typed(table["image"], str, "image"))
    options = dict(table)
    terrain = options.pop("terrain", None)
    settings = _fields(options, _KINDS["map"])
    if terrain is not None:
        if not isinstance(terrain, Mapping):
            raise ValueError("terrain must be a table of weights, e.g. {urban = 1.0}")
        settings["terrain"] = {
            name: _typed(weight, float, f"terrain weight {name!r}")
            for name, weight in terrain.items()
        }
    return MapSettings(**settings)


def _camera(table: Mapping[str, Any]) -> CameraSettings:
    own = _KINDS["camera"]
    _known(table, set(own) | _MATCHER_KEYS)
    settings = _fields({k: v for k, v in table.items() if k in own}, own)
    matcher = TRNConfig.from_mapping({k: v for k, v in table.items() if k not in own})
    return CameraSettings(**settings, matcher=matcher)
