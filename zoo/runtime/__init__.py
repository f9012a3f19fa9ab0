r"""The torch-free runtime: exported models run with numpy and onnxruntime, for estimators.

:class:`DensityModel` (:mod:`zoo.runtime.model`) opens an export folder or a registry's model by
name and scores, samples and encodes with its ONNX graphs; :mod:`zoo.runtime.condition_range`
flags conditions unlike the training data; :mod:`zoo.runtime.binding` keeps the bound buffers of
repeated small calls. Nothing here imports torch or onnx.
"""

__all__ = [
    "OUT_OF_RANGE_POLICIES",
    "DensityModel",
    "OutOfRangeError",
    "OutOfRangeWarning",
    "check_manifest",
    "timings",
]

from zoo.runtime.model import (
    OUT_OF_RANGE_POLICIES,
    DensityModel,
    OutOfRangeError,
    OutOfRangeWarning,
    check_manifest,
    timings,
)
