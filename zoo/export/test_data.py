r"""``test_data_set_0/``: a graph's inputs and expected outputs as ``TensorProto`` files.

The layout of the ONNX model zoo (``input_0.pb``, ..., ``output_0.pb``, ...), so that any ONNX
runtime can check an exported graph without this package: each file is one tensor, named as the
graph's input or output it stands for.
"""

__all__ = ["TEST_DATA", "read_test_data", "write_test_data"]

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

TEST_DATA = "test_data_set_0"


def write_test_data(
    folder: Path,
    inputs: Sequence[tuple[str, np.ndarray]],
    outputs: Sequence[tuple[str, np.ndarray]],
) -> Path:
    r"""Writes named input and output arrays to ``folder / test_data_set_0``; returns it."""
    target = folder / TEST_DATA
    target.mkdir(parents=True, exist_ok=True)
    for kind, tensors in (("input", inputs), ("output", outputs)):
        for index, (name, array) in enumerate(tensors):
            proto = numpy_helper.from_array(np.ascontiguousarray(array), name=name)
            (target / f"{kind}_{index}.pb").write_bytes(proto.SerializeToString())
    return target


def read_test_data(folder: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    r"""The named inputs and outputs of a ``test_data_set_0`` folder."""
    tensors: dict[str, dict[str, np.ndarray]] = {"input": {}, "output": {}}
    for kind in tensors:
        for path in sorted(folder.glob(f"{kind}_*.pb"), key=lambda p: int(p.stem.split("_")[1])):
            proto = onnx.TensorProto()
            proto.ParseFromString(path.read_bytes())
            tensors[kind][proto.name] = numpy_helper.to_array(proto)
    return tensors["input"], tensors["output"]
