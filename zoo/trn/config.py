r"""The settings of the TRN surface simulator, validated, with the geometry they imply."""

__all__ = ["DEFAULT_TERRAIN_WEIGHTS", "TRNConfig"]

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from .camera import CameraEffects
from .terrain import TERRAINS

DEFAULT_TERRAIN_WEIGHTS: dict[str, float] = {
    "urban": 0.2,
    "agricultural": 0.22,
    "grassland": 0.16,
    "forest": 0.14,
    "water": 0.08,
    "mountain": 0.2,
}
r"""How often each procedural terrain is drawn: a mix like the paper's Colorado flights."""

_RANGES = ("gain", "brightness", "blur", "noise")
_PROBABILITIES = ("shadow", "cloud", "change")


@dataclass(frozen=True)
class TRNConfig:
    r"""What a TRN surface dataset is made of.

    Arguments:
        template_size: Side :math:`T` of the landmark template cut from the map, in pixels.
        window_size: Side :math:`W` of the camera's search window about the predicted landmark
            location; the surface has :math:`S = W - T + 1` placements per axis.
        max_offset: Largest true offset of the landmark from the window centre per axis, in
            pixels (the navigation prior's error); offsets are uniform and sub-pixel.
        near_fraction: The share of rows whose true offset is drawn within ``near_offset``
            instead, as a filter that holds its lock places most of its windows: the loop's
            offsets are mostly small and sometimes reach ``max_offset``.
        near_offset: Largest true offset per axis of those rows, in pixels.
        rotation: Largest rotation error between map and camera, in degrees.
        scale: Largest relative scale error between map and camera.
        terrain: Weight of each procedural terrain type (:data:`zoo.trn.TERRAINS`).
        image: A user's own orthophoto or map (PNG, TIFF or ``.npy``) to cut the reference
            patches from, instead of procedural terrain; ``None`` for procedural terrain.
        effects: The camera effects.
        bound: The residual bound :math:`B` in both dimensions, with :math:`2B` an odd number
            of pixels: the condition is :math:`2B \times 2B`. ``None`` for
            :math:`S / 2 + \lceil` ``max_offset`` :math:`\rceil`, which holds every residual,
            since a peak lies within :math:`S / 2` of the window centre and the truth within
            ``max_offset``.
        crop: The side :math:`C` of the re-centred surface, an odd number of pixels; ``None``
            for :math:`2B`, the whole surface about any peak. A smaller crop keeps the pixels
            about the peak, where an inlier's surface is, and leaves the bounds as they are.
    """

    template_size: int = 32
    window_size: int = 64
    max_offset: float = 4.0
    near_fraction: float = 0.0
    near_offset: float = 4.0
    rotation: float = 3.0
    scale: float = 0.03
    terrain: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TERRAIN_WEIGHTS))
    image: str | None = None
    effects: CameraEffects = field(default_factory=CameraEffects)
    bound: float | None = None
    crop: int | None = None

    def __post_init__(self) -> None:
        T, W = self.template_size, self.window_size
        for name, value in (("template_size", T), ("window_size", W)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 4:
                raise ValueError(f"{name} must be an integer of at least 4, got {value!r}")
        if T >= W:
            raise ValueError(
                f"template_size ({T}) must be smaller than window_size ({W}): the template "
                "is matched at every placement inside the search window"
            )
        if (W - T) % 2:
            raise ValueError(
                f"window_size - template_size must be even (got {W} - {T}), so the surface "
                "has a centre pixel"
            )
        search = (W - T) / 2
        if not 0 <= self.max_offset <= search:
            raise ValueError(
                f"max_offset must lie in [0, {search:g}] (half the search range "
                f"window_size - template_size), got {self.max_offset}"
            )
        if not 0 <= self.near_fraction <= 1:
            raise ValueError(f"near_fraction is a share in [0, 1], got {self.near_fraction}")
        if self.near_fraction > 0 and not 0 <= self.near_offset <= self.max_offset:
            raise ValueError(
                f"near_offset must lie in [0, max_offset = {self.max_offset:g}], got "
                f"{self.near_offset}"
            )
        if self.bound is not None and (
            not math.isfinite(self.bound)
            or 2 * self.bound != round(2 * self.bound)
            or round(2 * self.bound) % 2 == 0
            or self.bound < 1.5
        ):
            raise ValueError(
                f"the residual bound must be B with 2B an odd number of pixels, at least 3 "
                f"(for example 16.5 or {(W - T + 1) / 2 + math.ceil(self.max_offset):g}), so "
                f"residual bins of one pixel line up with surface pixels; got {self.bound}"
            )
        if self.crop is not None and (
            isinstance(self.crop, bool)
            or not isinstance(self.crop, int)
            or self.crop < 3
            or self.crop % 2 == 0
        ):
            raise ValueError(
                f"crop must be an odd number of pixels of at least 3, so the peak is the "
                f"centre pixel; got {self.crop!r}"
            )
        if not 0 <= self.rotation <= 45:
            raise ValueError(f"rotation must lie in [0, 45] degrees, got {self.rotation}")
        if not 0 <= self.scale < 0.5:
            raise ValueError(f"scale must lie in [0, 0.5), got {self.scale}")
        unknown = sorted(set(self.terrain) - set(TERRAINS))
        if unknown:
            raise ValueError(f"unknown terrain {unknown[0]!r}; terrains: {', '.join(TERRAINS)}")
        weights = list(self.terrain.values())
        if any(not math.isfinite(w) or w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError("terrain weights must be non-negative with a positive sum")
        if self.image is not None and self.terrain != DEFAULT_TERRAIN_WEIGHTS:
            raise ValueError("give either image or terrain weights, not both")
        effects = self.effects
        for name in _RANGES:
            low, high = getattr(effects, name)
            if not (math.isfinite(low) and math.isfinite(high)) or low > high:
                raise ValueError(f"{name} must be a [low, high] pair, got {[low, high]}")
        for name in ("gain", "blur", "noise"):
            if getattr(effects, name)[0] < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(effects, name)}")
        for name in _PROBABILITIES:
            if not 0 <= getattr(effects, name) <= 1:
                value = getattr(effects, name)
                raise ValueError(f"{name} is a probability in [0, 1], got {value}")
        if not 0 <= effects.gradient <= 1:
            raise ValueError(f"gradient must lie in [0, 1], got {effects.gradient}")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> "TRNConfig":
        r"""Settings from a recipe's ``[simulator]`` table; effects are flat keys in it.

        Raises:
            ValueError: An unknown key or an invalid value.
        """
        effect_keys = {f for f in CameraEffects.__dataclass_fields__}
        own = set(cls.__dataclass_fields__) - {"effects", "bound"}
        unknown = sorted(set(table) - own - effect_keys)
        if unknown:
            raise ValueError(f"unknown simulator field {unknown[0]!r} for source 'trn-surface'")
        effects = {}
        for key in effect_keys & set(table):
            value = table[key]
            if key in _RANGES:
                if not isinstance(value, list | tuple) or len(value) != 2:
                    raise ValueError(f"{key} must be a [low, high] pair, got {value!r}")
                value = tuple(_number(v, key) for v in value)
            else:
                value = _number(value, key)
            effects[key] = value
        options = {key: table[key] for key in own & set(table)}
        for key in ("max_offset", "near_fraction", "near_offset", "rotation", "scale"):
            if key in options:
                options[key] = _number(options[key], key)
        if "terrain" in options:
            if not isinstance(options["terrain"], Mapping):
                raise ValueError("terrain must be a table of weights, e.g. {urban = 1.0}")
            terrain = options["terrain"].items()
            options["terrain"] = {k: _number(v, f"terrain {k}") for k, v in terrain}
        if options.get("image") is not None and not isinstance(options["image"], str):
            raise ValueError(f"image must be a path, got {options['image']!r}")
        return cls(**options, effects=CameraEffects(**effects))

    def to_mapping(self) -> dict[str, Any]:
        r"""The flat, JSON-ready form :meth:`from_mapping` reads."""
        data = asdict(self)
        data.pop("bound")
        # Recipes written before the crop and the near offsets existed keep their hash.
        if data["crop"] is None:
            data.pop("crop")
        if data["near_fraction"] == 0:
            data.pop("near_fraction")
            data.pop("near_offset")
        effects = data.pop("effects")
        data.update({k: list(v) if isinstance(v, tuple) else v for k, v in effects.items()})
        return data

    @property
    def surface_size(self) -> int:
        r"""Placements per axis :math:`S = W - T + 1`."""
        return self.window_size - self.template_size + 1

    @property
    def residual_bound(self) -> float:
        r"""The residual bound :math:`B`: residuals lie in :math:`[-B, B]^2` (see ``bound``)."""
        if self.bound is not None:
            return self.bound
        return self.surface_size / 2 + math.ceil(self.max_offset)

    @property
    def condition_size(self) -> int:
        r"""Side :math:`C` of the re-centred surface: ``crop``, or :math:`2B`, one pixel per
        residual bin."""
        if self.crop is not None:
            return self.crop
        return round(2 * self.residual_bound)

    @property
    def patch_size(self) -> int:
        r"""Side :math:`P` of the map patch that holds the rotated, scaled, offset window."""
        theta = math.radians(self.rotation)
        reach = (self.window_size / 2 + self.max_offset) * (1 + self.scale)
        half = reach * (math.cos(theta) + math.sin(theta)) + 2
        size = max(2 * math.ceil(half), self.template_size + 2)
        # An even size with small prime factors keeps the terrain's FFTs fast.
        while (size - self.template_size) % 2 or not _smooth(size):
            size += 1
        return size


def _smooth(size: int) -> bool:
    r"""Whether ``size`` has no prime factor above 7."""
    for prime in (2, 3, 5, 7):
        while size % prime == 0:
            size //= prime
    return size == 1


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return float(value)
