r"""Pretrained models by name: registries (a folder or an ``http(s)://`` URL with an index),
``zoo pull`` into a verified cache, and ``zoo publish``.

Torch-free: a model pulled by name is opened by :meth:`zoo.runtime.DensityModel.load`.

Example:
    >>> from zoo.runtime import DensityModel
    >>> model = DensityModel.load("gmm.trn-loop")  # fetched once  # doctest: +SKIP
"""

__all__ = [
    "RegistryUnreachable",
    "cache_root",
    "cached_versions",
    "default_registry",
    "publish",
    "pull",
    "read_index",
]

from zoo.registry.fetch import cache_root, cached_versions, pull
from zoo.registry.index import RegistryUnreachable, default_registry, read_index
from zoo.registry.publish import publish
