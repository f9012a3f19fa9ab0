r"""Rewrites of an exported graph that make onnxruntime faster and leave every value unchanged.

onnxruntime broadcasts an elementwise operation fast when one operand is broadcast, and slowly
(about 10 ns a value) when both are, as in ``(1, G, 1, K) - (C, 1, N, K)`` of a grid log
density: so the operand whose broadcast axes leave the shorter contiguous run is expanded to the
other's shape first. The expansion is a copy, so outputs stay bit for bit the same; the 50-surface
TRN frame of a Gaussian mixture gets about 20% faster.
"""

__all__ = ["expand_two_sided_broadcasts"]

import onnx
from onnx import helper

_ELEMENTWISE = ("Add", "Sub", "Mul", "Div")


def _shape(value: onnx.ValueInfoProto) -> list[int | str] | None:
    r"""The dimensions of a value (a number, or the name of a dynamic axis), None if unknown."""
    if not value.type.tensor_type.HasField("shape"):
        return None
    dims: list[int | str] = []
    for dim in value.type.tensor_type.shape.dim:
        if dim.HasField("dim_value"):
            dims.append(dim.dim_value)
        elif dim.HasField("dim_param"):
            dims.append(dim.dim_param)
        else:
            return None
    return dims


def expand_two_sided_broadcasts(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    r"""Expands one operand of every elementwise operation whose operands both broadcast.

    ``Op(A, B)`` becomes ``Op(Expand(A, Shape(B)), B)`` (or the mirror image): ``Expand``
    broadcasts both ways, so the expanded operand has the output's shape and the operation
    broadcasts one side only. Operations in subgraphs and operands of unknown shape are left
    alone.

    Returns:
        The model, with inferred shapes, and how many operations were rewritten.
    """
    model = onnx.shape_inference.infer_shapes(model)
    graph = model.graph
    shapes = {
        value.name: _shape(value) for value in (*graph.value_info, *graph.input, *graph.output)
    }
    shapes.update({tensor.name: list(tensor.dims) for tensor in graph.initializer})
    nodes, rewritten = [], 0
    for node in graph.node:
        operands = [shapes.get(name) for name in node.input]
        if node.op_type in _ELEMENTWISE and len(operands) == 2 and None not in operands:
            rank = max(len(s) for s in operands)
            a, b = ([1] * (rank - len(s)) + s for s in operands)
            a_broadcast = [i for i in range(rank) if a[i] == 1 and b[i] != 1]
            b_broadcast = [i for i in range(rank) if b[i] == 1 and a[i] != 1]
            if a_broadcast and b_broadcast:
                # The operand broadcast nearer the last axis has the shorter contiguous run.
                side = 0 if max(a_broadcast) > max(b_broadcast) else 1
                shape, expanded = f"{node.output[0]}_shape", f"{node.output[0]}_expanded"
                nodes += [
                    helper.make_node("Shape", [node.input[1 - side]], [shape]),
                    helper.make_node("Expand", [node.input[side], shape], [expanded]),
                ]
                node.input[side] = expanded
                rewritten += 1
        nodes.append(node)
    del graph.node[:]
    graph.node.extend(nodes)
    return model, rewritten
