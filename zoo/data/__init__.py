r"""Recipes, HDF5 shards, manifests and readers of versioned datasets."""

__all__ = [
    "BuildResult",
    "Dataset",
    "Recipe",
    "Split",
    "build_dataset",
    "load_recipe",
    "read_manifest",
    "resolve_dataset",
]

from zoo.data.build import BuildResult, build_dataset
from zoo.data.dataset import Dataset, Split, resolve_dataset
from zoo.data.manifest import read_manifest
from zoo.data.recipe import Recipe, load_recipe
