r"""Dataset recipes: the committed TOML file that fully determines a versioned dataset."""

__all__ = ["Recipe", "SOURCES", "load_recipe", "parse_recipe"]

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from zoo.core.files import read_toml, sha256_file
from zoo.errors import InputError
from zoo.sim import DEFAULT_BOUNDS, IMAGE_RANGES, SGEDRanges
from zoo.trn import TRNConfig
from zoo.trn.flight_recipe import load_flight_recipe
from zoo.trn.flight_surfaces import Offsets

SIMULATOR_SOURCES = ("sged-scalar", "sged-param", "sged-image", "trn-surface", "trn-flight")
TRN_SOURCES = ("trn-surface", "trn-flight")
SOURCES = (*SIMULATOR_SOURCES, "import")

TOP_LEVEL_FIELDS = {
    "name",
    "version",
    "source",
    "description",
    "K",
    "seed",
    "shard_rows",
    "bounds",
    "splits",
    "simulator",
    "import",
    "flight",
    "offsets",
}
SPLITS = ("train", "val", "test")
SOURCE_FIELDS = {
    "sged-scalar": {"modes", "knots"},
    "sged-param": set(),
    "sged-image": {"image_size"},
}
IMPORT_FIELDS = {"path", "condition_columns", "residual_columns", "val_fraction", "test_fraction"}
RANGE_FIELDS = {f.name for f in dataclasses.fields(SGEDRanges)}
NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9._-]*$")
VERSION_PATTERN = re.compile(r"^\d+\.\d+\.\d+$")


@dataclass(frozen=True)
class Recipe:
    r"""A validated recipe with every default filled in.

    Arguments:
        name: Dataset name, lower-case letters, digits, ``.``, ``_`` and ``-``.
        version: Semantic version ``MAJOR.MINOR.PATCH`` of the dataset.
        source: One of :data:`SOURCES`.
        K: Residual dimension; for ``import`` it is read from the log when not given.
        seed: Root of every random stream of the build.
        shard_rows: Rows per HDF5 shard (the last shard of a split may hold fewer).
        bounds: Lower and upper residual bound per dimension, or ``None`` for an import
            recipe that takes them from the data. A ``trn-surface`` recipe's bounds are
            :math:`\pm B` in both dimensions with :math:`2B` an odd number of pixels, by
            default the whole residual window (:class:`zoo.trn.TRNConfig`); a ``trn-flight``
            recipe's too, by default :math:`S / 2 + \lceil` ``max`` :math:`\rceil` for its
            flight's matcher and its largest offset.
        splits: Rows per split for simulator sources, ``None`` for ``import``.
        options: The ``[simulator]`` or ``[import]`` table with defaults filled in; for
            ``trn-flight``, ``flight`` (the flight recipe's path as the recipe gives it and
            the sha256 of its bytes) and ``offsets`` (:class:`zoo.trn.flight_surfaces.Offsets`).
        description: Free text for the dataset card.
        folder: Folder of the recipe file, against which an import path is resolved.
        data_sha256: Checksum of the imported log or of the terrain image (a ``trn-flight``
            recipe's flight's map image), part of the recipe hash.
    """

    name: str
    version: str
    source: str
    K: int | None
    seed: int
    shard_rows: int
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None
    splits: dict[str, int] | None
    options: dict[str, Any]
    description: str = ""
    folder: Path = field(default=Path("."), compare=False)
    data_sha256: str | None = None

    @property
    def identifier(self) -> str:
        r"""``name@version``."""
        return f"{self.name}@{self.version}"

    def normalised(self) -> dict[str, Any]:
        r"""The recipe as plain JSON-ready data, defaults filled in; what the hash covers."""
        data = dataclasses.asdict(self)
        data.pop("folder")
        return data

    @property
    def hash(self) -> str:
        r"""sha256 of the canonical JSON of :meth:`normalised`."""
        text = json.dumps(self.normalised(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def load_recipe(path: str | Path) -> Recipe:
    r"""Reads and validates a recipe file.

    Raises:
        InputError: The file is missing, does not parse, or holds an unknown or invalid field.
    """
    path = Path(path)
    data = read_toml(path, "recipe")
    try:
        return parse_recipe(data, folder=path.parent)
    except InputError as error:
        raise InputError(f"recipe {path}: {error}") from None


def parse_recipe(data: dict[str, Any], folder: Path = Path(".")) -> Recipe:
    r"""Validates the parsed TOML of a recipe and fills in defaults.

    Raises:
        InputError: An unknown or invalid field.
    """
    unknown = sorted(set(data) - TOP_LEVEL_FIELDS)
    if unknown:
        raise InputError(f"unknown field {unknown[0]!r}")
    name = _required(data, "name", str)
    if not NAME_PATTERN.match(name):
        raise InputError(f"name {name!r} must be lower-case letters, digits, '.', '_' or '-'")
    version = _required(data, "version", str)
    if not VERSION_PATTERN.match(version):
        raise InputError(f"version {version!r} must be MAJOR.MINOR.PATCH, for example '1.0.0'")
    source = _required(data, "source", str)
    if source not in SOURCES:
        raise InputError(f"unknown source {source!r}; known sources: {', '.join(SOURCES)}")
    seed = _required(data, "seed", int)
    if seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed}")
    shard_rows = _optional(data, "shard_rows", int, 25_000)
    if shard_rows < 1:
        raise InputError(f"shard_rows must be at least 1, got {shard_rows}")
    description = _optional(data, "description", str, "")
    bounds = data.get("bounds")

    if source == "import":
        if "simulator" in data or "splits" in data:
            raise InputError(
                "an import recipe takes no [simulator] or [splits] table; "
                "set val_fraction and test_fraction in [import]"
            )
        K = _optional(data, "K", int, None)
        options = _import_options(data.get("import"), folder)
        splits = None
    else:
        if "import" in data:
            raise InputError(f"source {source!r} takes no [import] table")
        for table in ("flight", "offsets"):
            if table in data and source != "trn-flight":
                raise InputError(f"source {source!r} takes no [{table}] table")
        K = _optional(data, "K", int, 2) if source in TRN_SOURCES else _required(data, "K", int)
        data_sha256 = None
        if source == "trn-surface":
            options, bounds = _trn_options(data.get("simulator", {}), bounds, K)
        elif source == "trn-flight":
            options, bounds, data_sha256 = _flight_options(data, bounds, K, folder)
        else:
            options = _simulator_options(source, data.get("simulator", {}), K)
        splits = _splits(data.get("splits"))
    if K is not None and K < 1:
        raise InputError(f"K must be at least 1, got {K}")
    if bounds is None and source != "import":
        bounds = list(DEFAULT_BOUNDS)
    if source == "import":
        data_sha256 = _file_sha256(options["path"], folder, "residual log")
    elif source == "trn-surface" and options["image"] is not None:
        data_sha256 = _file_sha256(options["image"], folder, "terrain image")
    return Recipe(
        name=name,
        version=version,
        source=source,
        K=K,
        seed=seed,
        shard_rows=shard_rows,
        bounds=None if bounds is None else _bounds(bounds, K),
        splits=splits,
        options=options,
        description=description,
        folder=folder,
        data_sha256=data_sha256,
    )


def _required(data: dict[str, Any], key: str, kind: type) -> Any:
    if key not in data:
        raise InputError(f"missing field {key!r}")
    return _optional(data, key, kind, None)


def _optional(data: dict[str, Any], key: str, kind: type, default: Any) -> Any:
    value = data.get(key, default)
    if value is None:
        return default
    if kind is int and isinstance(value, bool) or not isinstance(value, kind):
        raise InputError(f"field {key!r} must be {kind.__name__}, got {value!r}")
    return value


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _splits(table: Any) -> dict[str, int]:
    if not isinstance(table, dict):
        raise InputError("missing table [splits] with train, val and test row counts")
    unknown = sorted(set(table) - set(SPLITS))
    if unknown:
        raise InputError(f"unknown split {unknown[0]!r}; splits are {', '.join(SPLITS)}")
    splits = {}
    for split in SPLITS:
        rows = _required(table, split, int)
        if rows < 1:
            raise InputError(f"split {split!r} must have at least 1 row, got {rows}")
        splits[split] = rows
    return splits


def _simulator_options(source: str, table: Any, K: int) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise InputError("[simulator] must be a table")
    unknown = sorted(set(table) - SOURCE_FIELDS[source] - RANGE_FIELDS)
    if unknown:
        raise InputError(f"unknown simulator field {unknown[0]!r} for source {source!r}")
    ranges = {key: value for key, value in table.items() if key in RANGE_FIELDS}
    for key, value in ranges.items():
        if not isinstance(value, list) or len(value) != 2:
            raise InputError(f"simulator field {key!r} must be a [low, high] pair, got {value!r}")
        ranges[key] = tuple(_number(v, f"simulator field {key!r}") for v in value)
    try:
        base = IMAGE_RANGES if source == "sged-image" else None
        options = dataclasses.asdict(SGEDRanges.from_mapping(ranges, base=base))
    except ValueError as error:
        raise InputError(str(error)) from None
    options = {key: list(value) for key, value in options.items()}
    if source == "sged-scalar":
        options["modes"] = _optional(table, "modes", int, 3)
        options["knots"] = _optional(table, "knots", int, 8)
        if not 1 <= options["modes"] <= 8:
            raise InputError(f"modes must lie in [1, 8], got {options['modes']}")
        if options["knots"] < 2:
            raise InputError(f"knots must be at least 2, got {options['knots']}")
    if source == "sged-image":
        if K != 2:
            raise InputError(f"source 'sged-image' is two-dimensional: K must be 2, got {K}")
        options["image_size"] = _optional(table, "image_size", int, 32)
        if not 4 <= options["image_size"] <= 256:
            raise InputError(f"image_size must lie in [4, 256], got {options['image_size']}")
    return options


def _trn_options(table: Any, bounds: Any, K: int) -> tuple[dict[str, Any], Any]:
    r"""The ``trn-surface`` settings as plain data, and the bounds they imply or accept."""
    _two_dimensional("trn-surface", K)
    if not isinstance(table, dict):
        raise InputError("[simulator] must be a table")
    try:
        config = TRNConfig.from_mapping(table)
    except ValueError as error:
        raise InputError(str(error)) from None
    config = _square_bounds("trn-surface", config, bounds)
    bound = config.residual_bound
    return config.to_mapping(), [-bound, bound]


def _flight_options(
    data: dict[str, Any], bounds: Any, K: int, folder: Path
) -> tuple[dict[str, Any], Any, str | None]:
    r"""The ``trn-flight`` settings as plain data, the bounds they imply or accept, and the
    checksum of the flight's map image, if it has one."""
    _two_dimensional("trn-flight", K)
    if "simulator" in data:
        raise InputError(
            "source 'trn-flight' takes no [simulator] table: its matcher and camera are the "
            "flight recipe's [camera]"
        )
    table = data.get("flight")
    if not isinstance(table, dict) or "recipe" not in table:
        raise InputError(
            "source 'trn-flight' needs a [flight] table naming its flight recipe, "
            'e.g. recipe = "flights/tiny.toml"'
        )
    unknown = sorted(set(table) - {"recipe"})
    if unknown:
        raise InputError(f"unknown flight field {unknown[0]!r}; [flight] takes recipe")
    path = _required(table, "recipe", str)
    flight = load_flight_recipe(folder / path)
    matcher = flight.camera.matcher
    offsets = data.get("offsets", {})
    if not isinstance(offsets, dict):
        raise InputError("[offsets] must be a table")
    try:
        offsets = Offsets.from_mapping(offsets, matcher)
    except ValueError as error:
        raise InputError(f"[offsets] {error}") from None
    if bounds is None:
        bound = matcher.surface_size / 2 + math.ceil(offsets.max)
    else:
        bound = _square_bounds("trn-flight", matcher, bounds).residual_bound
    options = {
        "flight": {"recipe": path, "sha256": _file_sha256(path, folder, "flight recipe")},
        "offsets": dataclasses.asdict(offsets),
    }
    image = flight.map.image
    image_sha256 = None if image is None else _file_sha256(image.name, image.parent, "map image")
    return options, [-bound, bound], image_sha256


def _two_dimensional(source: str, K: int) -> None:
    if K != 2:
        raise InputError(f"source {source!r} is two-dimensional: K must be 2, got {K}")


def _square_bounds(source: str, config: TRNConfig, bounds: Any) -> TRNConfig:
    r"""The matcher with a recipe's bounds :math:`[-B, B]^2`, checked, if it gives them."""
    if bounds is None:
        return config
    lower, upper = _bounds(bounds, 2)
    try:
        if len(set(upper)) != 1 or any(low != -upper[0] for low in lower):
            raise ValueError(
                f"source {source!r} needs bounds [-B, B] in both dimensions, got {bounds!r}"
            )
        return dataclasses.replace(config, bound=upper[0])
    except ValueError as error:
        raise InputError(str(error)) from None


def _import_options(table: Any, folder: Path) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise InputError("an import recipe needs an [import] table naming the log's path")
    unknown = sorted(set(table) - IMPORT_FIELDS)
    if unknown:
        raise InputError(f"unknown import field {unknown[0]!r}")
    path = _required(table, "path", str)
    options: dict[str, Any] = {"path": path}
    for key in ("condition_columns", "residual_columns"):
        columns = table.get(key)
        if columns is not None and (
            not isinstance(columns, list)
            or not columns
            or not all(isinstance(column, str) for column in columns)
        ):
            raise InputError(f"import field {key!r} must be a non-empty list of column names")
        options[key] = columns
    if Path(path).suffix.lower() == ".csv" and None in (
        options["condition_columns"],
        options["residual_columns"],
    ):
        raise InputError("a CSV log needs condition_columns and residual_columns in [import]")
    for key in ("val_fraction", "test_fraction"):
        fraction = _number(table.get(key, 0.1), f"import field {key!r}")
        if not 0.0 < fraction < 1.0:
            raise InputError(f"import field {key!r} must lie in (0, 1), got {fraction}")
        options[key] = fraction
    if options["val_fraction"] + options["test_fraction"] >= 1.0:
        raise InputError("val_fraction + test_fraction must leave rows for training")
    return options


def _bounds(value: Any, K: int | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    r"""Accepts ``[low, high]`` for every dimension or ``[[low, high], ...]`` one per dimension."""
    if isinstance(value, list) and len(value) == 2 and not isinstance(value[0], list):
        pairs = [value] * (K or 1)
    elif isinstance(value, list) and all(isinstance(v, list) and len(v) == 2 for v in value):
        pairs = value
        if K is not None and len(pairs) != K:
            raise InputError(f"bounds has {len(pairs)} [low, high] pairs but K is {K}")
    else:
        raise InputError(f"bounds must be [low, high] or a list of K such pairs, got {value!r}")
    lower = tuple(_number(low, "bounds") for low, _ in pairs)
    upper = tuple(_number(high, "bounds") for _, high in pairs)
    if any(low >= high for low, high in zip(lower, upper, strict=True)):
        raise InputError(f"every lower bound must be below its upper bound, got {value!r}")
    return lower, upper


def _file_sha256(path: str | Path, folder: Path, what: str) -> str:
    resolved = folder / path
    try:
        return sha256_file(resolved)
    except OSError as error:
        raise InputError(f"cannot read {what} {resolved}: {error.strerror}") from None
