r"""TRN-style synthetic similarity surfaces: terrain, camera effects and NCC matching.

Terrain-relative navigation matches a landmark template cut from a reference map against the
camera's view of a search window about the landmark's predicted location; the similarity
surface of that match is the condition :math:`x`, and the 2-D pixel error of its peak the
residual :math:`\epsilon` (true minus matched location, row then column). Per row:

1. :mod:`~zoo.trn.terrain` renders a map patch of one of :data:`TERRAINS` (urban road grids,
   agricultural fields, grassland, forest, nearly textureless water, shaded mountain relief),
   at map time and at flight time, or :mod:`~zoo.trn.image` cuts it from a user's orthophoto;
2. :mod:`~zoo.trn.camera` sees the search window with a sub-pixel true offset, a small rotation
   and scale error, content change, shadows, clouds, illumination change, blur, read noise and
   8-bit quantisation;
3. :mod:`~zoo.trn.ncc` computes the normalised cross-correlation surface by FFT;
4. :mod:`~zoo.trn.matching` re-centres it on its peak (a crop padded with -1), refines the peak
   to sub-pixel and labels the match ``inlier``, ``outlier`` or ``multi-peak``
   (:data:`CLASSES`).

Steps 2 to 4 are :func:`match_landmarks`, which a flight simulator calls on patches of a whole
map (:mod:`zoo.trn.flight`), and the ``trn-flight`` source on its landmarks, row by row
(:mod:`zoo.trn.flight_surfaces`).

With the defaults (:class:`TRNConfig`: 32 px template, 64 px window, true offsets within
±4 px, rotation within ±3°, scale within ±3%, the default terrain mix and camera effects) the
rows have the densities that make the paper's TRN data hard, sparse, multimodal and of extreme
kurtosis. Over the 1,800 rows of ``datasets/trn-tiny.toml`` (tested) and the 120,000 of
``datasets/trn-synthetic.toml``:

- 70–82% inliers, 9–18% outliers and 6–15% multi-peak surfaces;
- 78–90% of all residuals within 1 px of the truth; inliers have a median error of
  0.08–0.15 px and 90% of them are within 0.5 px;
- outliers spread over the whole window: median distance 10–20 px, 8–13 px RMS per axis;
- the kurtosis of each residual component lies between 6 and 20 (a Gaussian's is 3).

Water is where matching fails most (40% or more outliers); mountain relief least (under 10%).

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V: terrain relative navigation)
"""

__all__ = [
    "CLASSES",
    "TERRAINS",
    "CameraEffects",
    "LandmarkMatch",
    "SurfaceDraw",
    "SurfaceSimulator",
    "TRNConfig",
    "match_landmarks",
    "ncc_surface",
    "read_terrain_image",
    "recentre",
    "refine",
    "training_offsets_caveat",
]

from .camera import CameraEffects
from .config import TRNConfig
from .image import read_terrain_image
from .matching import CLASSES, recentre, refine
from .ncc import ncc_surface
from .source import (
    LandmarkMatch,
    SurfaceDraw,
    SurfaceSimulator,
    match_landmarks,
    training_offsets_caveat,
)
from .terrain import TERRAINS
