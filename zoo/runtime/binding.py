r"""Pre-bound onnxruntime calls: a repeated small call at the cost of the session itself.

An estimator calls a density once per measurement with inputs of the same shapes every time.
``InferenceSession.run`` pays about 10 µs a call in Python around the session (validating the
feed's names, wrapping every array, building the outputs), more than a small graph's own
arithmetic. A :class:`BoundCall` pays it once: it binds preallocated input and output buffers
to the session with an :class:`onnxruntime.IOBinding`, so that a call copies its inputs into
place, runs the binding and copies its outputs out. The inputs share one flat float32 buffer,
so that one pass says whether every value is finite: in Python for a few values, since a numpy
reduction between two runs costs the next run several microseconds more than its own (the
session's code and data are evicted from the caches).

A binding belongs to one thread: :class:`DensityModel <zoo.runtime.DensityModel>` keeps one
set per thread, so that threads sharing a model never share buffers.

References:
    | onnxruntime, "I/O Binding" (https://onnxruntime.ai/docs/api/python/api_summary.html)
"""

__all__ = ["BOUND_ELEMENTS", "BoundCall"]

import math
from collections.abc import Sequence

import numpy as np
import onnxruntime as ort

BOUND_ELEMENTS = 16384
r"""The most input values a bound call takes: beyond it the copies cost more than the
Python that binding saves, and a graph's own work dwarfs both."""

_LARGEST = float(np.finfo(np.float32).max)
_FEW = 64
r"""Up to this many values, finiteness is checked on Python floats."""
_ALIGNMENT = 16
r"""Each input starts at a multiple of 16 float32 values (64 bytes) in the flat buffer."""


class BoundCall:
    r"""One graph's call on one or two inputs of fixed shapes, through preallocated bound
    buffers.

    Arguments:
        session: The graph's session.
        inputs: The graph's input names, in the order of :meth:`load`'s arrays.
        examples: Arrays of the inputs' shapes, float32.
        outputs: The graph's output names.
        results: The outputs of one checked call on inputs of these shapes, whose shapes and
            dtypes the output buffers take.
    """

    __slots__ = ("_binding", "_flat", "_magnitudes", "_outputs", "_run", "first", "second")

    def __init__(
        self,
        session: ort.InferenceSession,
        inputs: Sequence[str],
        examples: Sequence[np.ndarray],
        outputs: Sequence[str],
        results: Sequence[np.ndarray],
    ) -> None:
        starts, size = [], 0
        for example in examples:
            starts.append(size)
            size += -(-example.size // _ALIGNMENT) * _ALIGNMENT
        # Zeros between the inputs: finite, so they never fail the check of the values.
        self._flat = np.zeros(size, dtype=np.float32)
        self._magnitudes = None if size <= _FEW else np.zeros(size, dtype=np.float32)
        buffers = [
            self._flat[start : start + example.size].reshape(example.shape)
            for start, example in zip(starts, examples, strict=True)
        ]
        self.first: np.ndarray = buffers[0]
        r"""The first input's buffer."""
        self.second: np.ndarray | None = buffers[1] if len(buffers) > 1 else None
        r"""The second input's buffer, if the graph takes two."""
        self._outputs = tuple(np.empty_like(result) for result in results)
        self._binding = session.io_binding()
        self._run = session.run_with_iobinding
        for name, buffer in zip(inputs, buffers, strict=True):
            self._binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(buffer))
        for name, buffer in zip(outputs, self._outputs, strict=True):
            self._binding.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(buffer))

    def load(self, first: np.ndarray, second: np.ndarray | None = None) -> bool:
        r"""Copies the inputs, of the bound shapes, into their buffers; returns whether every
        value is finite."""
        np.copyto(self.first, first)
        if second is not None:
            np.copyto(self.second, second)
        if self._magnitudes is None:
            # float32 values cannot overflow a sum in float64, which is finite exactly when
            # every value is.
            return math.isfinite(sum(self._flat.tolist()))
        # The largest magnitude is NaN or infinite exactly when some value is, and neither
        # raises a floating-point warning on the way.
        magnitudes = np.abs(self._flat, out=self._magnitudes)
        return float(np.maximum.reduce(magnitudes)) <= _LARGEST

    def run(self) -> list[np.ndarray]:
        r"""Runs the graph on the loaded inputs; returns copies of its outputs, which the next
        call overwrites in the buffers."""
        self._run(self._binding)
        return [output.copy() for output in self._outputs]
