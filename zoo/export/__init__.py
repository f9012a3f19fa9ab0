r"""Trained models to ONNX graphs that :mod:`zoo.runtime` runs without torch.

One graph per operation (``log_prob``, ``grid_log_prob``, ``sample`` with its noise as inputs,
``params`` or ``bin_probs``), a ``test_data_set_0`` beside each and ``manifest.json``; export
fails unless onnxruntime reproduces the torch model.

The names below import torch on first use, so that the torch-free modules of the package
(:mod:`zoo.export.test_data`, which reads the test data with onnx alone) import without it.
"""

__all__ = ["EXPORT_FORMAT", "ExportResult", "ParityError", "export_run", "parity_table"]

import importlib
from typing import Any

_HOMES = {
    "EXPORT_FORMAT": "zoo.export.manifest",
    "ExportResult": "zoo.export.exporter",
    "ParityError": "zoo.export.parity",
    "export_run": "zoo.export.exporter",
    "parity_table": "zoo.export.manifest",
}


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'zoo.export' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)
