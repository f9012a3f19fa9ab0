r"""Row sources: what fills the shards of a recipe, a simulator or an imported residual log."""

__all__ = ["FlightRows", "RowSource", "SimulatorRows", "SurfaceRows", "open_source"]

import dataclasses
from typing import Protocol

import numpy as np

from zoo.data.importer import ImportedRows
from zoo.data.recipe import RANGE_FIELDS, Recipe
from zoo.data.shards import ShardRows
from zoo.errors import InputError
from zoo.sim import ImageConditioned, ParameterConditioned, ScalarConditioned, SGEDRanges
from zoo.sim.parameter import condition_names
from zoo.trn import SurfaceSimulator, TRNConfig, read_terrain_image
from zoo.trn.flight import Flight
from zoo.trn.flight_recipe import load_flight_recipe
from zoo.trn.flight_surfaces import FlightSurfaces, Offsets


class RowSource(Protocol):
    r"""Fills shards. ``rows`` must depend only on its arguments, so any worker or shard job
    produces the same bytes.

    A source may also have ``geometry`` (a dictionary the manifest records) and
    ``label_names`` (the names of its integer labels' values); both default to ``None``.
    """

    K: int
    condition_shape: tuple[int, ...]
    condition_names: list[str] | None
    split_rows: dict[str, int]
    bounds: tuple[np.ndarray, np.ndarray]
    truth_modes: int | None

    def rows(
        self, split: str, start: int, stop: int, seed: np.random.SeedSequence
    ) -> ShardRows: ...


class SimulatorRows:
    r"""Draws fresh (condition, residual) pairs with their ground truth from a simulator.

    Arguments:
        recipe: A recipe of one of the ``sged-*`` sources.
    """

    def __init__(self, recipe: Recipe) -> None:
        options = dict(recipe.options)
        ranges = SGEDRanges.from_mapping(
            {key: tuple(options.pop(key)) for key in list(options) if key in RANGE_FIELDS}
        )
        K = recipe.K
        # The first child of the root seed fixes the conditional density itself (the scalar
        # source's knots); the shards draw from later children.
        world = np.random.SeedSequence(recipe.seed, spawn_key=(0,))
        if recipe.source == "sged-scalar":
            self.simulator = ScalarConditioned(K, seed=world, ranges=ranges, **options)
            self.condition_names = ["x"]
            self.truth_modes = options["modes"]
        elif recipe.source == "sged-param":
            self.simulator = ParameterConditioned(K, ranges=ranges)
            self.condition_names = condition_names(K)
            self.truth_modes = 1
        else:
            lower, upper = recipe.bounds
            if len(set(lower)) != 1 or len(set(upper)) != 1:
                raise ValueError("source 'sged-image' needs the same bounds in both dimensions")
            self.simulator = ImageConditioned(
                ranges=ranges, bounds=(lower[0], upper[0]), **options
            )
            self.condition_names = None
            self.truth_modes = 1
        self.K = K
        self.condition_shape = tuple(self.simulator.condition_shape)
        self.split_rows = dict(recipe.splits)
        self.bounds = tuple(np.asarray(b, dtype=np.float32) for b in recipe.bounds)

    def rows(self, split: str, start: int, stop: int, seed: np.random.SeedSequence) -> ShardRows:
        r"""Draws ``stop - start`` rows from the stream ``seed``."""
        draw = self.simulator.draw(np.random.default_rng(seed), stop - start)
        return ShardRows(draw.condition, draw.residual, draw.truth)


class _MatchRows:
    r"""Rows of a TRN match simulator, labelled by match class and terrain.

    Arguments:
        simulator: The simulator: ``draw(rng, n)``, its ``condition_shape``, ``geometry``,
            ``class_names`` and ``terrain_names``.
        recipe: The recipe, for its splits and bounds.
    """

    K = 2
    truth_modes = None
    condition_names = None

    def __init__(self, simulator: SurfaceSimulator | FlightSurfaces, recipe: Recipe) -> None:
        self.simulator = simulator
        self.condition_shape = simulator.condition_shape
        self.split_rows = dict(recipe.splits)
        self.bounds = tuple(np.asarray(b, dtype=np.float32) for b in recipe.bounds)
        self.geometry = simulator.geometry
        self.label_names = {
            "match_class": list(simulator.class_names),
            "terrain": list(simulator.terrain_names),
        }

    def rows(self, split: str, start: int, stop: int, seed: np.random.SeedSequence) -> ShardRows:
        r"""Matches ``stop - start`` landmarks from the stream ``seed``."""
        draw = self.simulator.draw(np.random.default_rng(seed), stop - start)
        labels = {"match_class": draw.match_class, "terrain": draw.terrain}
        return ShardRows(
            draw.condition, draw.residual, labels=labels, label_names=self.label_names
        )


class SurfaceRows(_MatchRows):
    r"""TRN-style similarity surfaces and their peak errors, labelled by match class and terrain.

    Arguments:
        recipe: A ``trn-surface`` recipe; its terrain image, if any, is read and checked here.

    Raises:
        ValueError: The terrain image is missing, unreadable, too small, non-finite or constant.
    """

    def __init__(self, recipe: Recipe) -> None:
        config = TRNConfig.from_mapping(recipe.options)
        config = dataclasses.replace(config, bound=recipe.bounds[1][0])
        image = None
        if config.image is not None:
            image = read_terrain_image(recipe.folder / config.image, config.patch_size)
        super().__init__(SurfaceSimulator(config, image), recipe)


class FlightRows(_MatchRows):
    r"""Surfaces of a flight's own landmarks on its own map, labelled by match class and
    terrain (:mod:`zoo.trn.flight_surfaces`, where a recipe is shown).

    The flight's map and landmark database are built once, here
    (:meth:`zoo.trn.flight.Flight.from_recipe`); each row then draws a landmark of the database,
    its true offset, rotation and scale error and is matched as the flight matches it.

    Arguments:
        recipe: A ``trn-flight`` recipe; its flight recipe is read again here.

    Raises:
        InputError: The flight recipe or its map image can no longer be read, or its
            procedural map would not fit in memory.
        ValueError: The flight has no landmarks.
    """

    def __init__(self, recipe: Recipe) -> None:
        options = recipe.options
        flight = load_flight_recipe(recipe.folder / options["flight"]["recipe"])
        surfaces = FlightSurfaces(Flight.from_recipe(flight), Offsets(**options["offsets"]))
        super().__init__(surfaces, recipe)


def open_source(recipe: Recipe) -> RowSource:
    r"""The row source a recipe names; an imported log, a terrain image or a flight's map is
    read and validated here.

    Raises:
        InputError: The imported log, terrain image or flight recipe is unreadable or
            invalid, or a flight's map would not fit in memory. The simulator rejects the
            recipe's parameters.
    """
    if recipe.source == "import":
        return ImportedRows(recipe)
    try:
        if recipe.source == "trn-surface":
            return SurfaceRows(recipe)
        if recipe.source == "trn-flight":
            return FlightRows(recipe)
        return SimulatorRows(recipe)
    except (InputError, ValueError) as error:
        raise InputError(f"recipe {recipe.identifier}: {error}") from None
