r"""Row sources: what fills the shards of a recipe, a simulator or an imported residual log."""

__all__ = ["RowSource", "SimulatorRows", "open_source"]

from typing import Protocol

import numpy as np

from zoo.data.importer import ImportedRows
from zoo.data.recipe import RANGE_FIELDS, Recipe
from zoo.data.shards import ShardRows
from zoo.errors import InputError
from zoo.sim import ImageConditioned, ParameterConditioned, ScalarConditioned, SGEDRanges
from zoo.sim.parameter import condition_names


class RowSource(Protocol):
    r"""Fills shards. ``rows`` must depend only on its arguments, so any worker or shard job
    produces the same bytes."""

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


def open_source(recipe: Recipe) -> RowSource:
    r"""The row source a recipe names; an imported log is read and validated here.

    Raises:
        InputError: The imported log is unreadable or invalid.
            The simulator rejects the recipe's parameters.
    """
    if recipe.source == "import":
        return ImportedRows(recipe)
    try:
        return SimulatorRows(recipe)
    except ValueError as error:
        raise InputError(f"recipe {recipe.identifier}: {error}") from None
