r"""Analytic error simulation: the SGED family and its conditioning schemes."""

__all__ = [
    "DEFAULT_BOUNDS",
    "DEFAULT_RANGES",
    "Draw",
    "IMAGE_RANGES",
    "ImageConditioned",
    "MMSGED",
    "MVSGED",
    "ParameterConditioned",
    "SGEDRanges",
    "ScalarConditioned",
    "Source",
    "condition_names",
    "generator_size",
    "rotation_from_generator",
]

from .image import IMAGE_RANGES, ImageConditioned
from .mixture import MMSGED
from .mvsged import MVSGED
from .parameter import ParameterConditioned, condition_names
from .ranges import DEFAULT_BOUNDS, DEFAULT_RANGES, SGEDRanges
from .rotation import generator_size, rotation_from_generator
from .scalar import ScalarConditioned
from .source import Draw, Source
