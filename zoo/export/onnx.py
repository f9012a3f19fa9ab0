r"""Tracing one graph to a self-contained ONNX file with the dynamo exporter."""

__all__ = ["OPSET", "export_graph"]

import contextlib
import io
import logging
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path

import onnx
import torch
from torch import Tensor

from zoo.export.rewrite import expand_two_sided_broadcasts
from zoo.export.sigmoid import exact_sigmoids
from zoo.export.wrappers import GraphSpec

OPSET = 18
r"""The ONNX opset of every graph: the dynamo exporter's own, and run by onnxruntime ≥ 1.14."""


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    r"""Silences the exporter's progress lines and warnings about optional packages."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with contextlib.redirect_stdout(io.StringIO()):
                yield
    finally:
        logger.setLevel(level)


def export_graph(
    spec: GraphSpec, example: tuple[Tensor, ...], path: Path, metadata: Mapping[str, str]
) -> onnx.ModelProto:
    r"""Exports a graph to ``path``, one file with its weights inside, and checks it.

    The graph is rewritten by :func:`~zoo.export.rewrite.expand_two_sided_broadcasts`, which
    changes no value, and by :func:`~zoo.export.sigmoid.exact_sigmoids`, which takes
    onnxruntime's sigmoids to float32 accuracy.

    Arguments:
        spec: The graph: its wrapper and its inputs' and outputs' names and shapes.
        example: Example inputs to trace with; every dynamic axis must be longer than one,
            which the tracer would otherwise fix to one.
        path: The ``.onnx`` file to write.
        metadata: Strings for the graph's ``metadata_props``.

    Returns:
        The written model.
    """
    dims = {name: torch.export.Dim(name) for name in ("batch", "grid", "samples")}
    dynamic_shapes = tuple(
        {axis: dims[size] for axis, size in enumerate(tensor.shape) if isinstance(size, str)}
        for tensor in spec.inputs
    )
    with _quiet(), torch.no_grad():
        program = torch.onnx.export(
            spec.module,
            example,
            dynamo=True,
            dynamic_shapes=dynamic_shapes,
            opset_version=OPSET,
            input_names=[tensor.name for tensor in spec.inputs],
            output_names=[tensor.name for tensor in spec.outputs],
            external_data=False,
            optimize=True,
            verbose=False,
        )
    model, _ = expand_two_sided_broadcasts(program.model_proto)
    model, _ = exact_sigmoids(model)
    _strip_traces(model)
    onnx.helper.set_model_props(model, dict(metadata))
    model.doc_string = f"aleatoric-zoo {spec.name} graph"
    onnx.checker.check_model(model, full_check=True)
    onnx.save_model(model, str(path))
    return model


def _strip_traces(model: onnx.ModelProto) -> None:
    r"""Drops what the exporter keeps of each node's origin (its Python stack trace, module
    path and doc string): it names source files of the machine that exported the graph."""
    graphs = [model.graph]
    while graphs:
        graph = graphs.pop()
        for node in graph.node:
            del node.metadata_props[:]
            node.doc_string = ""
            graphs += [attribute.g for attribute in node.attribute if attribute.HasField("g")]
    for function in model.functions:
        for node in function.node:
            del node.metadata_props[:]
            node.doc_string = ""
