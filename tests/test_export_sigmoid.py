"""The sigmoid rewrite: onnxruntime's Sigmoid is an approximation, the rewritten graph is as
accurate as float32."""

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

from zoo.export.sigmoid import exact_sigmoids


def _sigmoid_graph() -> onnx.ModelProto:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n"])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n"])
    silu = [helper.make_node("Sigmoid", ["x"], ["s"]), helper.make_node("Mul", ["x", "s"], ["y"])]
    graph = helper.make_graph(silu, "silu", [x], [y])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def _relative_error(model: onnx.ModelProto, x: np.ndarray) -> float:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    (y,) = session.run(None, {"x": x})
    x64 = x.astype(np.float64)
    exact = x64 / (1 + np.exp(-x64))
    return float((np.abs(y - exact) / np.abs(exact)).max())


def test_the_rewritten_sigmoid_is_float32_accurate_where_onnxruntimes_is_not():
    x = np.random.default_rng(0).uniform(-20, 20, 100_000).astype(np.float32)
    x = x[x != 0]
    assert _relative_error(_sigmoid_graph(), x) > 1e-4
    model, replaced = exact_sigmoids(_sigmoid_graph())
    onnx.checker.check_model(model, full_check=True)
    assert replaced == 1 and "Sigmoid" not in {node.op_type for node in model.graph.node}
    assert _relative_error(model, x) < 5e-7


def test_the_rewritten_sigmoid_saturates_without_nans():
    model, _ = exact_sigmoids(_sigmoid_graph())
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    x = np.array([-1e30, -100.0, 0.0, 100.0, 1e30], np.float32)
    (y,) = session.run(None, {"x": x})
    np.testing.assert_array_equal(y, np.array([-0.0, -0.0, 0.0, 100.0, 1e30], np.float32))
