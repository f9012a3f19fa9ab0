r"""A rewrite of an exported graph that makes onnxruntime's logistic sigmoid as accurate as its
exponential.

onnxruntime's CPU ``Sigmoid`` is a fast approximation: against float64 it errs by up to 2.8e-4
relative on :math:`[-8, 8]` (1.6e-7 absolute on :math:`[-20, 20]`), where its ``Exp`` errs by
7e-8 relative. Every SiLU of the condition encoders goes through it, and the error reaches the
log density: the five-member gmm ensemble of scalar-k6 (K = 6) erred by 1.4e-4 nats against
float64 where float32 torch erred by 6e-6, and failed parity. Written as
:math:`1 / (1 + e^{-x})`, the sigmoid errs by 1.4e-7 relative over :math:`[-20, 20]`, the
ensemble's log density by 3e-6; at :math:`x \to -\infty` the exponential overflows to
:math:`+\infty` and the reciprocal gives 0, as it should.
"""

__all__ = ["exact_sigmoids"]

import numpy as np
import onnx
from onnx import helper, numpy_helper


def exact_sigmoids(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    r"""Replaces every ``Sigmoid`` of the main graph, a float32 graph's, by
    ``Reciprocal(1 + Exp(-x))``.

    Returns:
        The rewritten model and the number of sigmoids replaced.
    """
    graph = model.graph
    one = f"{graph.name}_sigmoid_one"
    nodes: list[onnx.NodeProto] = []
    replaced = 0
    for node in graph.node:
        if node.op_type != "Sigmoid":
            nodes.append(node)
            continue
        (x,), (y,) = node.input, node.output
        stem = f"{y}_exact_sigmoid"
        nodes += [
            helper.make_node("Neg", [x], [f"{stem}_neg"]),
            helper.make_node("Exp", [f"{stem}_neg"], [f"{stem}_exp"]),
            helper.make_node("Add", [f"{stem}_exp", one], [f"{stem}_denominator"]),
            helper.make_node("Reciprocal", [f"{stem}_denominator"], [y]),
        ]
        replaced += 1
    if replaced:
        del graph.node[:]
        graph.node.extend(nodes)
        graph.initializer.append(numpy_helper.from_array(np.ones((), np.float32), one))
    return model, replaced
