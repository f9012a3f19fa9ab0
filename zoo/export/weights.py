r"""One copy of an export's weights: every graph's large initializers moved to ``weights.bin``.

Every graph of a model is traced with the whole model inside it, so each ``.onnx`` file would
carry its own copy of the weights (seven copies for a Gaussian-family export). After the graphs
are written, :func:`share_weights` stores each distinct initializer of 1 KiB or more once in
``weights.bin``, at a 64-byte aligned offset, and rewrites every graph to reference it as ONNX
external data (``location``, ``offset``, ``length``). A graph so rewritten still loads in any
ONNX runtime from its folder; :mod:`zoo.runtime` instead reads ``weights.bin`` once and hands the
same buffers to every session, from the table the manifest keeps (so that it needs no ONNX
parser).

References:
    ONNX external data: https://onnx.ai/onnx/repo-docs/ExternalData.html
"""

__all__ = ["ALIGNMENT", "MIN_BYTES", "WEIGHTS", "share_weights"]

import hashlib
from pathlib import Path
from typing import Any

import onnx
from onnx import TensorProto

from zoo.core.files import sha256_file

WEIGHTS = "weights.bin"
MIN_BYTES = 1024
r"""Initializers smaller than this stay inside their graph: ONNX's own default threshold."""
ALIGNMENT = 64
r"""Offsets of ``weights.bin`` are multiples of this: aligned for any SIMD load."""

# The numpy dtypes of the initializer types an export holds, by ONNX data type.
_DTYPES = {
    TensorProto.FLOAT: "float32",
    TensorProto.DOUBLE: "float64",
    TensorProto.INT64: "int64",
    TensorProto.INT32: "int32",
    TensorProto.BOOL: "bool",
}


def share_weights(folder: Path, files: list[str]) -> dict[str, Any]:
    r"""Moves the large initializers of the graphs ``files`` in ``folder`` to one
    ``weights.bin``, each distinct tensor once, and rewrites the graphs to reference it.

    Returns:
        The manifest's ``weights`` entry: ``file``, ``sha256``, ``bytes``, ``tensors`` (each
        distinct tensor's ``offset``, ``length``, ``dtype``, ``shape``) and ``graphs`` (each
        graph file's initializer names, by the index of their tensor).
    """
    blob = bytearray()
    offsets: dict[bytes, int] = {}
    tensors: list[dict[str, Any]] = []
    index: dict[tuple[int, str, tuple[int, ...]], int] = {}
    graphs: dict[str, dict[str, int]] = {}
    for file in files:
        model = onnx.load(str(folder / file))
        names: dict[str, int] = {}
        for tensor in model.graph.initializer:
            data = tensor.raw_data
            if tensor.data_type not in _DTYPES or len(data) < MIN_BYTES:
                continue
            digest = hashlib.sha256(data).digest()
            if digest not in offsets:
                blob.extend(b"\0" * (-len(blob) % ALIGNMENT))
                offsets[digest] = len(blob)
                blob.extend(data)
            dtype, shape = _DTYPES[tensor.data_type], tuple(tensor.dims)
            key = (offsets[digest], dtype, shape)
            if key not in index:
                index[key] = len(tensors)
                tensors.append(
                    {"offset": key[0], "length": len(data), "dtype": dtype, "shape": list(shape)}
                )
            names[tensor.name] = index[key]
            _reference(tensor, offsets[digest], len(data))
        onnx.save_model(model, str(folder / file))
        graphs[file] = names
    path = folder / WEIGHTS
    path.write_bytes(bytes(blob))
    return {
        "file": WEIGHTS,
        "sha256": sha256_file(path),
        "bytes": len(blob),
        "tensors": tensors,
        "graphs": graphs,
    }


def _reference(tensor: TensorProto, offset: int, length: int) -> None:
    r"""Points ``tensor`` at ``length`` bytes of ``weights.bin`` from ``offset``."""
    tensor.ClearField("raw_data")
    tensor.data_location = TensorProto.EXTERNAL
    del tensor.external_data[:]
    for key, value in (("location", WEIGHTS), ("offset", str(offset)), ("length", str(length))):
        entry = tensor.external_data.add()
        entry.key, entry.value = key, value
