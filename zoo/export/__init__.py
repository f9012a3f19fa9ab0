r"""Trained models to ONNX graphs that :mod:`zoo.runtime` runs without torch.

One graph per operation (``log_prob``, ``grid_log_prob``, ``sample`` with its noise as inputs,
``params`` or ``bin_probs``), a ``test_data_set_0`` beside each and ``manifest.json``; export
fails unless onnxruntime reproduces the torch model.
"""

__all__ = ["EXPORT_FORMAT", "ExportResult", "ParityError", "export_run", "parity_table"]

from zoo.export.exporter import ExportResult, export_run
from zoo.export.manifest import EXPORT_FORMAT, parity_table
from zoo.export.parity import ParityError
