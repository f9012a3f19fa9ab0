r"""A torch-free runtime for exported models: numpy and onnxruntime, for estimators to embed.

:meth:`DensityModel.load` opens an export folder written by ``zoo export --onnx``, or a
registry's model by name (:mod:`zoo.registry`): it checks the manifest, the sha256 of every
graph and of ``weights.bin`` against it and each graph's own metadata, and keeps one long-lived
:class:`onnxruntime.InferenceSession` per graph, all of them reading the one copy of the
weights. Inputs are validated (shape,
float32, finiteness) before they reach a graph, with one clear :class:`~zoo.errors.InputError`.

Sampling draws the family's noise with numpy and feeds it to ``sample.onnx``: the runtime's
samples equal the torch model's for the same noise (:meth:`DensityModel.sample_from_noise`),
not for the same seed, since numpy and torch draw different streams. The MV-SGED mixture has
no ``sample`` graph (its Gamma variates' shapes depend on the condition): the runtime samples
it exactly from ``params.onnx`` with :class:`zoo.sim.MMSGED`, and its samples agree with the
torch model's in distribution only.

Conditions unlike the training data are flagged (:mod:`zoo.runtime.condition_range`): where the
export records the training conditions' range, every call that takes conditions scores them,
and the model's ``out_of_range`` policy says what a condition beyond it gets: ``"warn"`` (once
per model, the default), ``"raise"`` or ``"ignore"``.

How unfamiliar a condition is, as the model sees it, is :meth:`DensityModel.unfamiliarity`:
an export of format 3 carries a Gaussian of its encoder's features fitted after training
(:mod:`zoo.export.unfamiliarity`), with the threshold beyond which a condition is unfamiliar.

Example:
    >>> model = DensityModel.load("export/gmm.quickstart")  # doctest: +SKIP
    >>> model.log_prob(x, eps)  # (B, *C), (B, K) -> (B,)  # doctest: +SKIP
"""

__all__ = [
    "OUT_OF_RANGE_POLICIES",
    "DensityModel",
    "OutOfRangeError",
    "OutOfRangeWarning",
    "check_manifest",
    "timings",
]

import hashlib
import json
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from zoo.errors import ChecksumError, InputError
from zoo.runtime.binding import BOUND_ELEMENTS, BoundCall
from zoo.runtime.condition_range import MARGIN, ConditionRange

OUT_OF_RANGE_POLICIES = ("warn", "raise", "ignore")
r"""What a condition beyond the training range gets: a warning (once per model), an error,
or nothing."""


class OutOfRangeError(InputError):
    r"""Conditions lie outside the training data and the model's policy is ``"raise"``."""


class OutOfRangeWarning(UserWarning):
    r"""Conditions lie outside the training data: the density there is a guess."""


EXPORT_FORMAT = "aleatoric-zoo/export/3"
r"""The format of the exports this version writes: format 2 with the unfamiliarity score
(:mod:`zoo.export.unfamiliarity`), its graphs and its manifest entry."""
SHARED_WEIGHTS_FORMATS = ("aleatoric-zoo/export/2", EXPORT_FORMAT)
r"""The formats whose graphs reference one copy of the weights, ``weights.bin``
(:mod:`zoo.export.weights`)."""
READABLE_FORMATS = ("aleatoric-zoo/export/1", *SHARED_WEIGHTS_FORMATS)
r"""The formats :meth:`DensityModel.load` opens: format 1's graphs each hold their weights."""
MANIFEST = "manifest.json"
_WEIGHT_DTYPES = ("float32", "float64", "int64", "int32", "bool")
_GRAPH_KEYS = ("file", "sha256", "inputs", "outputs")
_MODEL_KEYS = ("format", "model_id", "family", "K", "condition_shape", "bounds", "graphs")
_FLOAT32 = np.dtype(np.float32)
_CONDITIONED = ("condition", "residual")
_BOUND_GRAPHS = {
    "log_prob": _CONDITIONED,
    "grid_log_prob": _CONDITIONED,
    "set_log_prob": _CONDITIONED,
    "member_log_prob": _CONDITIONED,
    "encoded_set_log_prob": ("features", "residual"),
    "encode": ("condition",),
    "unfamiliarity": ("condition",),
    "encoded_unfamiliarity": ("features",),
    "params": ("condition",),
    "bin_probs": ("condition",),
}
r"""The graphs whose repeated small calls go through bound buffers (:mod:`zoo.runtime.binding`),
with their inputs in the order the methods pass them."""
_BOUND_SHAPES = 8
r"""The input shapes a thread keeps bound per graph: an estimator repeats a few."""
_JUDGES = ("unfamiliarity",)
r"""The graphs that score how unfamiliar a condition is: they judge conditions beyond the
training range rather than warn of them."""


def check_manifest(manifest: Any, where: str = MANIFEST) -> None:
    r"""Checks that an export manifest has the fields the runtime relies on.

    Raises:
        InputError: A field is missing or of the wrong kind.
    """

    def fail(what: str) -> None:
        raise InputError(f"{where} is not an aleatoric-zoo export manifest: {what}")

    if not isinstance(manifest, dict):
        fail("not a JSON object")
    missing = [key for key in _MODEL_KEYS if key not in manifest]
    if missing:
        fail(f"no {', '.join(missing)}")
    if manifest["format"] not in READABLE_FORMATS:
        fail(f"format {manifest['format']!r}, want one of {', '.join(READABLE_FORMATS)}")
    if not isinstance(manifest["K"], int) or manifest["K"] < 1:
        fail(f"K = {manifest['K']!r}")
    shape = manifest["condition_shape"]
    if not isinstance(shape, list) or not all(isinstance(s, int) and s > 0 for s in shape):
        fail(f"condition_shape = {shape!r}")
    bounds = manifest["bounds"]
    if not isinstance(bounds, dict) or any(
        len(bounds.get(side, ())) != manifest["K"] for side in ("lower", "upper")
    ):
        fail("bounds need K lower and K upper values")
    graphs = manifest["graphs"]
    if not isinstance(graphs, dict) or "log_prob" not in graphs:
        fail("no log_prob graph")
    for name, graph in graphs.items():
        if not isinstance(graph, dict) or any(key not in graph for key in _GRAPH_KEYS):
            fail(f"graph {name!r} needs {', '.join(_GRAPH_KEYS)}")
        file = graph["file"]
        # A file of the folder itself: a manifest cannot point elsewhere on the disk.
        if not isinstance(file, str) or Path(file).name != file or not file.endswith(".onnx"):
            fail(f"graph {name!r} has file {file!r}, not an .onnx file of the folder")
        if name == "sample":
            noise = graph.get("noise")
            if not isinstance(noise, list) or not noise:
                fail("the sample graph lists no noise")
            for spec in noise:
                if not isinstance(spec, dict) or spec.get("distribution") not in (
                    "uniform",
                    "normal",
                ):
                    fail(f"noise {spec!r} is neither uniform nor normal")
    if manifest["format"] in SHARED_WEIGHTS_FORMATS:
        _check_weights(manifest, fail)
    score = manifest.get("unfamiliarity")
    if score is not None and (
        not isinstance(score, dict)
        or not isinstance(score.get("threshold"), int | float)
        or not isinstance(score.get("quantiles"), dict)
        or "unfamiliarity" not in graphs
    ):
        fail("unfamiliarity needs a threshold, quantiles and the unfamiliarity graph")
    condition_range = manifest.get("condition_range")
    if condition_range is not None:
        try:
            ConditionRange.from_json(condition_range)
        except (KeyError, TypeError, ValueError):
            fail("condition_range is not a range of the training conditions")


def _check_weights(manifest: dict[str, Any], fail: Callable[[str], None]) -> None:
    r"""Checks the ``weights`` entry and every graph's table of initializers into it."""
    weights = manifest.get("weights")
    if not isinstance(weights, dict) or any(
        key not in weights for key in ("file", "sha256", "bytes", "tensors")
    ):
        fail("weights need file, sha256, bytes and tensors")
    file = weights["file"]
    if not isinstance(file, str) or Path(file).name != file or file.endswith(".onnx"):
        fail(f"weights file {file!r} is not a file of the folder")
    tensors = weights["tensors"]
    if not isinstance(tensors, list):
        fail("weights tensors is not a list")
    for tensor in tensors:
        try:
            dtype = np.dtype(tensor["dtype"])
            shape = [int(s) for s in tensor["shape"]]
            offset, length = int(tensor["offset"]), int(tensor["length"])
        except (KeyError, TypeError, ValueError):
            fail(f"weight tensor {tensor!r} needs offset, length, dtype and shape")
        if (
            tensor["dtype"] not in _WEIGHT_DTYPES
            or offset < 0
            or offset + length > weights["bytes"]
            or length != dtype.itemsize * int(np.prod(shape))
        ):
            fail(f"weight tensor {tensor!r} does not lie in {file}")
    for name, graph in manifest["graphs"].items():
        table = graph.get("initializers")
        if not isinstance(table, dict) or not all(
            isinstance(i, int) and 0 <= i < len(tensors) for i in table.values()
        ):
            fail(f"graph {name!r} has no table of its initializers in {file}")


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST
    if not folder.is_dir():
        raise InputError(f"{folder} is not an export folder (not a directory)")
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{folder} is not an export folder (no {MANIFEST})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"cannot read {path}: {error}") from None
    check_manifest(manifest, str(path))
    return manifest


def _folder(path: str | Path, registry: str | None) -> Path:
    r"""The export folder of ``path``: itself if it is a folder, else the cached copy of the
    registry model it names (:func:`zoo.registry.pull`)."""
    folder = Path(path)
    text = str(path)
    if folder.is_dir() or "/" in text or "\\" in text or text.startswith("."):
        return folder
    from zoo.registry import pull
    from zoo.registry.index import UnknownModel

    try:
        return pull(text, registry=registry)
    except UnknownModel as error:
        raise InputError(f"{text} is not an export folder, and {error}") from None


def _read_file(file: Path) -> bytes:
    try:
        return file.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{file} is missing; the export folder is incomplete") from None
    except OSError as error:
        raise InputError(f"cannot read {file}: {error.strerror}") from None


def _read_weights(folder: Path, manifest: dict[str, Any]) -> list[ort.OrtValue]:
    r"""The tensors of the folder's ``weights.bin``, each once, checked against the manifest:
    every session of the model is given these same buffers."""
    weights = manifest.get("weights")
    if weights is None:
        return []
    file = folder / weights["file"]
    data = bytearray(_read_file(file))
    if hashlib.sha256(data).hexdigest() != weights["sha256"] or len(data) != weights["bytes"]:
        raise ChecksumError(f"{file} does not match the sha256 in {MANIFEST}")
    buffer = np.frombuffer(data, dtype=np.uint8)
    return [
        ort.OrtValue.ortvalue_from_numpy(
            buffer[t["offset"] : t["offset"] + t["length"]]
            .view(np.dtype(t["dtype"]))
            .reshape(t["shape"])
        )
        for t in weights["tensors"]
    ]


def _session(
    data: bytes, path: Path, threads: int, initializers: dict[str, ort.OrtValue]
) -> ort.InferenceSession:
    options = ort.SessionOptions()
    if initializers:
        options.add_external_initializers(list(initializers), list(initializers.values()))
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
    except Exception as error:  # noqa: BLE001 - onnxruntime raises its own untyped errors
        raise InputError(f"onnxruntime cannot load {path}: {error}".splitlines()[0]) from None


def timings(
    call: Callable[[], object], seconds: float = 0.5, repeats: int = 10_000, warmup: int = 5
) -> np.ndarray:
    r"""Wall-clock seconds of repeated calls of ``call``.

    Calls ``call`` ``warmup`` times untimed, then times single calls until ``repeats`` are
    done or ``seconds`` have passed (at least 3 calls).

    Returns:
        The time of each timed call, in seconds.
    """
    for _ in range(warmup):
        call()
    times: list[float] = []
    deadline = time.perf_counter() + seconds
    while len(times) < repeats and (len(times) < 3 or time.perf_counter() < deadline):
        start = time.perf_counter_ns()
        call()
        times.append((time.perf_counter_ns() - start) * 1e-9)
    return np.asarray(times)


class DensityModel:
    r"""An exported conditional density :math:`p(\epsilon \mid x)`, run by onnxruntime.

    The interface of the torch model: :meth:`log_prob`, :meth:`grid_log_prob`,
    :meth:`set_log_prob` (or :meth:`encode` once, then :meth:`encoded_set_log_prob`),
    :meth:`sample`, and :meth:`params` (Gaussian families) or :meth:`bin_probs`
    (discretized). Inputs are raw, un-normalised conditions
    :math:`(B, *C)` and residuals :math:`(B, K)`; anything convertible to float32 arrays is
    accepted.

    Use :meth:`load`; the constructor takes what it has checked.

    Arguments:
        folder: The export folder.
        manifest: Its manifest.
        sessions: One session per graph.
        out_of_range: The policy for conditions beyond the training range, one of
            :data:`OUT_OF_RANGE_POLICIES`.
    """

    def __init__(
        self,
        folder: Path,
        manifest: dict[str, Any],
        sessions: dict[str, ort.InferenceSession],
        out_of_range: str = "warn",
    ) -> None:
        self.folder, self.manifest, self.sessions = folder, manifest, sessions
        self.out_of_range_policy = out_of_range
        recorded = manifest.get("condition_range")
        self.condition_range = None if recorded is None else ConditionRange.from_json(recorded)
        self._warned = False
        self.family: str = manifest["family"]
        self.model_id: str = manifest["model_id"]
        self.K: int = manifest["K"]
        self.condition_shape: tuple[int, ...] = tuple(manifest["condition_shape"])
        self.lower = np.asarray(manifest["bounds"]["lower"], dtype=np.float32)
        self.upper = np.asarray(manifest["bounds"]["upper"], dtype=np.float32)
        # "bounds" where the density is zero outside the residual bounds, else "real".
        self.support: str = manifest.get("support", "real")
        # The families sampled in numpy from their params graph rather than by a sample graph.
        self.samples_from_params = self.family == "sged-mixture" and "params" in sessions
        self.noise_spec: list[dict[str, Any]] = (
            manifest["graphs"].get("sample", {}).get("noise", [])
        )
        self._outputs = {
            name: [output.name for output in session.get_outputs()]
            for name, session in sessions.items()
        }
        self._inputs = {
            name: [node.name for node in session.get_inputs()]
            for name, session in sessions.items()
        }
        self._bindable = {
            name for name in sessions if _BOUND_GRAPHS.get(name) == tuple(self._inputs[name])
        }
        # Each thread's bound calls, per graph and input shapes: buffers are never shared.
        self._bound = threading.local()

    @classmethod
    def load(
        cls,
        path: str | Path,
        threads: int = 1,
        out_of_range: str = "warn",
        registry: str | None = None,
    ) -> "DensityModel":
        r"""Opens an export folder, or a registry's model by name.

        Arguments:
            path: A folder written by ``zoo export --onnx``, or the name of a registry's model,
                ``NAME[@VERSION]`` (``"gmm.trn-loop"``), fetched into the cache on first use
                (:func:`zoo.registry.pull`).
            threads: onnxruntime's intra-op threads per graph; one suits an estimator that
                runs one model per core.
            out_of_range: What conditions beyond the training range get, one of
                :data:`OUT_OF_RANGE_POLICIES`; the attribute ``out_of_range_policy``
                changes it later.
            registry: The registry a name is looked up in, a folder or an ``http(s)://`` URL
                [``$ZOO_REGISTRY``, else the repository's ``pretrained/``].

        Raises:
            InputError: The folder, its manifest or a file is missing or unreadable, a graph
                is not the one its manifest describes, the policy is not one of them, or a
                name is not in the registry.
            ChecksumError: A graph or the weights do not match the sha256 in the manifest.
        """
        if not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be a positive integer, got {threads!r}")
        if out_of_range not in OUT_OF_RANGE_POLICIES:
            raise InputError(
                f"out_of_range must be one of {', '.join(OUT_OF_RANGE_POLICIES)}, "
                f"got {out_of_range!r}"
            )
        folder = _folder(path, registry)
        manifest = _read_manifest(folder)
        weights = _read_weights(folder, manifest)
        sessions = {}
        for name, graph in manifest["graphs"].items():
            file = folder / graph["file"]
            data = _read_file(file)
            if hashlib.sha256(data).hexdigest() != graph["sha256"]:
                raise ChecksumError(f"{file} does not match the sha256 in {MANIFEST}")
            initializers = {
                tensor: weights[index] for tensor, index in graph.get("initializers", {}).items()
            }
            session = _session(data, file, threads, initializers)
            meta = session.get_modelmeta().custom_metadata_map
            if meta.get("graph") != name or meta.get("model_id") != manifest["model_id"]:
                raise InputError(f"{file} is not the {name} graph of {manifest['model_id']}")
            sessions[name] = session
        model = cls(folder, manifest, sessions, out_of_range)
        # The sessions read the weights from these buffers, which must outlive them.
        model._weights = weights
        return model

    @property
    def graphs(self) -> tuple[str, ...]:
        r"""The names of the graphs this model has."""
        return tuple(self.sessions)

    def __repr__(self) -> str:
        return f"DensityModel({self.model_id!r}, family={self.family!r}, K={self.K})"

    # Validation: cheap enough for batch-1 calls in an estimator's loop.

    @staticmethod
    def _array(
        value: Any, name: str, tail: tuple[int, ...], rows: int | None = None
    ) -> np.ndarray:
        r"""``value`` as a C-contiguous float32 array :math:`(B, *tail)`, :math:`B \geq 1`
        (``rows`` if given), all finite."""
        try:
            array = np.ascontiguousarray(value, dtype=np.float32)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be an array of numbers") from None
        shape = array.shape
        if (
            len(shape) != len(tail) + 1
            or shape[1:] != tail
            or (rows is not None and shape[0] != rows)
        ):
            want = ", ".join(str(s) for s in ("B" if rows is None else rows, *tail))
            raise InputError(f"{name} must have shape ({want}), got {shape}")
        if shape[0] == 0:
            raise InputError(f"{name} is empty")
        if not np.isfinite(array).all():
            bad = int((~np.isfinite(array)).reshape(len(array), -1).any(-1).sum())
            raise InputError(f"{name} holds NaN or infinite values ({bad} of {len(array)} rows)")
        return array

    def _condition(self, x: Any) -> np.ndarray:
        x = self._array(x, "condition", self.condition_shape)
        if self.condition_range is not None and self.out_of_range_policy != "ignore":
            self._check_range(x)
        return x

    def _check_range(self, x: np.ndarray) -> None:
        if self.out_of_range_policy == "warn" and self._warned:
            return
        if self.condition_range.surely_inside(x):
            return
        excess = self.condition_range.excess(x)
        flagged = excess > MARGIN
        if not flagged.any():
            return
        message = (
            f"{int(flagged.sum())} of {len(x)} conditions lie outside the training data of "
            f"{self.model_id}, up to {excess.max():.3g} widths of its range beyond it: its "
            "density there is a guess"
        )
        if self.out_of_range_policy == "raise":
            raise OutOfRangeError(message)
        self._warned = True
        warnings.warn(
            f"{message} (warned once; out_of_range='raise' or 'ignore' to change)",
            OutOfRangeWarning,
            stacklevel=4,
        )

    def out_of_range(self, x: Any) -> np.ndarray:
        r"""How far each condition :math:`(B, *C)` lies outside the training data
        :math:`(B,)`: in widths of the training range beyond it of its farthest summary
        feature, 0 inside (:class:`~zoo.runtime.condition_range.ConditionRange`); a
        condition is flagged beyond :data:`~zoo.runtime.condition_range.MARGIN`.

        Raises:
            InputError: The export records no range of its training conditions.
        """
        if self.condition_range is None:
            raise InputError(
                f"{self.folder} records no range of its training conditions; export the run "
                "again with its dataset in place"
            )
        return self.condition_range.excess(self._array(x, "condition", self.condition_shape))

    def _residual(self, eps: Any, rows: int | None) -> np.ndarray:
        eps = self._array(eps, "residual", (self.K,))
        if rows is not None and len(eps) != rows:
            raise InputError(f"{rows} conditions but {len(eps)} residuals")
        return eps

    def _session(self, graph: str) -> ort.InferenceSession:
        session = self.sessions.get(graph)
        if session is None:
            raise InputError(
                f"the {self.family} family has no {graph}; graphs: {', '.join(self.graphs)}"
            )
        return session

    def _run(self, graph: str, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        session = self._session(graph)
        outputs = session.run(self._outputs[graph], feed)
        if graph in self._bindable:
            self._bind(graph, session, [feed[name] for name in self._inputs[graph]], outputs)
        return outputs

    # The fast path: a call with the shapes of an earlier checked call of this thread.

    def _bind(
        self,
        graph: str,
        session: ort.InferenceSession,
        arrays: list[np.ndarray],
        outputs: list[np.ndarray],
    ) -> None:
        r"""Keeps a bound call for the shapes of checked inputs ``arrays``, if they are small
        and the thread has room for them."""
        if sum(array.size for array in arrays) > BOUND_ELEMENTS:
            return
        calls = self._bound.__dict__.setdefault(graph, {})
        # Keyed as _fast looks them up: the shape of a single input, else the pair.
        shapes = arrays[0].shape if len(arrays) == 1 else tuple(array.shape for array in arrays)
        if shapes not in calls and len(calls) < _BOUND_SHAPES:
            calls[shapes] = BoundCall(
                session, self._inputs[graph], arrays, self._outputs[graph], outputs
            )

    def _fast(self, graph: str, first: Any, second: Any = None) -> list[np.ndarray] | None:
        r"""The outputs of ``graph`` on its one or two inputs through its bound call, or
        ``None`` where the checked path must decide: inputs that are not float32 arrays of
        bound shapes, a value that is not finite, or a condition not surely inside the
        training range (whose check the policy asks for)."""
        calls = self._bound.__dict__.get(graph)
        if (
            calls is None
            or type(first) is not np.ndarray
            or first.dtype != _FLOAT32
            or (
                second is not None and (type(second) is not np.ndarray or second.dtype != _FLOAT32)
            )
        ):
            return None
        call = calls.get(first.shape if second is None else (first.shape, second.shape))
        if call is None or not call.load(first, second):
            return None
        if (
            self.condition_range is not None
            and graph not in _JUDGES
            and self._inputs[graph][0] == "condition"
            and (
                self.out_of_range_policy == "raise"
                or (self.out_of_range_policy == "warn" and not self._warned)
            )
            and not self.condition_range.surely_inside(call.first)
        ):
            return None
        return call.run()

    # The interface.

    def log_prob(self, x: Any, eps: Any) -> np.ndarray:
        r"""Log densities :math:`(B,)` of residuals ``eps`` :math:`(B, K)` given conditions
        ``x`` :math:`(B, *C)`; :math:`-\infty` outside the support."""
        fast = self._fast("log_prob", x, eps)
        if fast is not None:
            return fast[0]
        x = self._condition(x)
        return self._run("log_prob", {"condition": x, "residual": self._residual(eps, len(x))})[0]

    def grid_log_prob(self, x: Any, eps: Any) -> np.ndarray:
        r"""Log densities :math:`(B, G)` of every residual of ``eps`` :math:`(G, K)` under every
        condition of ``x`` :math:`(B, *C)`, each condition encoded once: the particles of a
        filter against one measurement, or every pixel of a similarity surface."""
        fast = self._fast("grid_log_prob", x, eps)
        if fast is not None:
            return fast[0]
        x = self._condition(x)
        eps = self._residual(eps, None)
        return self._run("grid_log_prob", {"condition": x, "residual": eps})[0]

    def set_log_prob(self, x: Any, eps: Any) -> np.ndarray:
        r"""Log densities :math:`(B, G)` of each condition's own residuals: conditions ``x``
        :math:`(B, *C)`, residuals ``eps`` :math:`(B, G, K)`, each condition encoded once: a
        frame's landmark surfaces, each against every position hypothesis of a filter."""
        fast = self._fast("set_log_prob", x, eps)
        if fast is not None:
            return fast[0]
        x = self._condition(x)
        eps = self._residual_sets(eps, len(x))
        return self._run("set_log_prob", {"condition": x, "residual": eps})[0]

    def encode(self, x: Any) -> np.ndarray:
        r"""The features :math:`(B, F)` of conditions :math:`(B, *C)` that
        :meth:`encoded_set_log_prob` takes: encode a frame's surfaces once, score them often."""
        fast = self._fast("encode", x)
        if fast is not None:
            return fast[0]
        return self._run("encode", {"condition": self._condition(x)})[0]

    @property
    def unfamiliarity_threshold(self) -> float:
        r"""The score beyond which :meth:`unfamiliarity` calls a condition unfamiliar: the
        validation rows' 99th percentile, as the manifest's ``unfamiliarity`` records with
        the score's other quantiles on the training and validation rows.

        Raises:
            InputError: The export has no score (:meth:`unfamiliarity` says why).
        """
        return float(self._score_entry()["threshold"])

    def _score_entry(self) -> dict[str, Any]:
        entry = self.manifest.get("unfamiliarity")
        if entry is not None:
            return entry
        if self.family == "fixed-gaussian":
            raise InputError(
                f"{self.model_id} is a fixed Gaussian, whose density does not depend on its "
                "condition: it has no unfamiliarity score"
            )
        if self.manifest["format"] != EXPORT_FORMAT:
            raise InputError(
                f"{self.folder} is an export of format {self.manifest['format']!r}, from "
                f"before the unfamiliarity score; re-export it: zoo export {self.folder} "
                "--onnx --out NEW_FOLDER"
            )
        raise InputError(
            f"{self.folder} was exported without its training data in place, so it has no "
            "unfamiliarity score; export the run again with its dataset"
        )

    def unfamiliarity(self, x: Any) -> np.ndarray:
        r"""How unlike the training conditions each condition :math:`(B, *C)` is :math:`(B,)`:
        the negative log density of its encoder features under a Gaussian mixture fitted to
        the training rows' (:mod:`zoo.export.unfamiliarity`). A condition is unfamiliar
        beyond :attr:`unfamiliarity_threshold`; an ensemble's score is the mean of its
        members'. Conditions beyond the training range are scored, not warned of.

        Raises:
            InputError: The export has no score: a fixed Gaussian, or an export of an earlier
                format, which says how to re-export it.
        """
        self._score_entry()
        fast = self._fast("unfamiliarity", x)
        if fast is not None:
            return fast[0]
        x = self._array(x, "condition", self.condition_shape)
        return self._run("unfamiliarity", {"condition": x})[0]

    def encoded_unfamiliarity(self, features: Any) -> np.ndarray:
        r""":meth:`unfamiliarity` from the features of :meth:`encode` :math:`(B, F)`: a
        frame's surfaces encoded once are scored for their likelihood and judged."""
        self._score_entry()
        graph = "encoded_unfamiliarity"
        fast = self._fast(graph, features)
        if fast is not None:
            return fast[0]
        width = self._session(graph).get_inputs()[0].shape[1]
        return self._run(graph, {"features": self._array(features, "features", (width,))})[0]

    def encoded_set_log_prob(self, features: Any, eps: Any) -> np.ndarray:
        r""":meth:`set_log_prob` from the features of :meth:`encode` :math:`(B, F)` and each
        condition's own residuals :math:`(B, G, K)`; returns :math:`(B, G)`."""
        graph = "encoded_set_log_prob"
        fast = self._fast(graph, features, eps)
        if fast is not None:
            return fast[0]
        # The width of the features its input takes.
        width = self._session(graph).get_inputs()[0].shape[1]
        features = self._array(features, "features", (width,))
        eps = self._residual_sets(eps, len(features))
        return self._run(graph, {"features": features, "residual": eps})[0]

    def _residual_sets(self, eps: Any, rows: int) -> np.ndarray:
        r"""``eps`` as ``rows`` sets of :math:`G \geq 1` residuals, :math:`(rows, G, K)`."""
        try:
            shape = np.shape(eps)
        except ValueError:
            shape = ()
        if len(shape) != 3 or shape[0] != rows or shape[2] != self.K or shape[1] == 0:
            raise InputError(
                f"residual must have shape ({rows}, G, {self.K}), G ≥ 1 residuals for each "
                f"of the {rows} conditions; got {shape}"
            )
        return self._array(eps, "residual", shape[1:], rows=rows)

    def noise(
        self, batch: int, n: int, seed: int | np.random.Generator | None = None
    ) -> tuple[np.ndarray, ...]:
        r"""The family's random inputs for ``n`` samples of ``batch`` conditions, drawn with
        :func:`numpy.random.default_rng` in the order, shapes and distributions of the
        manifest (those of the torch model's ``noise``)."""
        if not self.noise_spec:
            raise InputError(f"the {self.family} export has no sample graph to take noise")
        _check_counts(batch, n)
        rng = np.random.default_rng(seed)
        sizes = {"batch": int(batch), "samples": int(n)}
        noise = []
        for spec in self.noise_spec:
            shape = tuple(sizes.get(s, s) for s in spec["shape"])
            if spec["distribution"] == "uniform":
                noise.append(rng.random(shape, dtype=np.float32))
            else:
                noise.append(rng.standard_normal(shape, dtype=np.float32))
        return tuple(noise)

    def sample_from_noise(self, x: Any, *noise: Any) -> np.ndarray:
        r"""Samples :math:`(B, n, K)` from conditions and given noise (as :meth:`noise` draws
        it); equal to the torch model's ``sample_from_noise`` on the same arrays."""
        if not self.noise_spec:
            raise InputError(f"the {self.family} export has no sample graph to take noise")
        x = self._condition(x)
        if len(noise) != len(self.noise_spec):
            names = ", ".join(spec["name"] for spec in self.noise_spec)
            raise InputError(f"sample takes {len(self.noise_spec)} noise arrays ({names})")
        # The first noise array's second axis is the number of samples; all must agree.
        n = np.shape(noise[0])[1] if np.ndim(noise[0]) >= 2 else 0
        checked = []
        for spec, value in zip(self.noise_spec, noise, strict=True):
            tail = tuple(n if s == "samples" else s for s in spec["shape"][1:])
            checked.append(self._array(value, spec["name"], tail, rows=len(x)))
        return self._sample(x, checked)

    def _sample(self, x: np.ndarray, noise: Sequence[np.ndarray]) -> np.ndarray:
        feed = {"condition": x}
        for spec, value in zip(self.noise_spec, noise, strict=True):
            feed[spec["name"]] = value
        return self._run("sample", feed)[0]

    def sample(self, x: Any, n: int, seed: int | np.random.Generator | None = None) -> np.ndarray:
        r"""``n`` raw residual samples per condition, :math:`(B, n, K)`, from noise drawn with
        ``numpy.random.default_rng(seed)``; pass a :class:`numpy.random.Generator` rather than
        an integer in a loop, since seeding a generator takes longer than a batch-1 sample."""
        x = self._condition(x)
        if self.samples_from_params:
            _check_counts(len(x), n)
            return _sample_sged_mixture(
                self.params(x), int(n), self.lower, self.upper, np.random.default_rng(seed)
            )
        return self._sample(x, self.noise(len(x), n, seed))

    @property
    def can_sample(self) -> bool:
        r"""Whether :meth:`sample` works: by a sample graph or from the params graph."""
        return "sample" in self.sessions or self.samples_from_params

    def params(self, x: Any) -> dict[str, np.ndarray]:
        r"""The mixture families' components in raw units and the ``background`` weight
        :math:`(B,)`. The Gaussian families give ``weight`` :math:`(B, N)`, ``mean``
        :math:`(B, N, K)`, ``covariance``, ``lower`` (:math:`L`) :math:`(B, N, K, K)` and
        ``diagonal`` (:math:`d`, with :math:`\Sigma = L \operatorname{diag}(d) L^\top`)
        :math:`(B, N, K)`; the MV-SGED mixture ``weight``, ``loc``, ``scale``, ``skew``,
        ``kurtosis`` and ``rotation``, the arguments of :class:`zoo.sim.MMSGED`."""
        outputs = self._fast("params", x)
        if outputs is None:
            outputs = self._run("params", {"condition": self._condition(x)})
        names = [output["name"] for output in self.manifest["graphs"]["params"]["outputs"]]
        return dict(zip(names, outputs, strict=True))

    def member_log_prob(self, x: Any, eps: Any) -> np.ndarray:
        r"""An ensemble's members' log densities :math:`(B, M)` of residuals :math:`(B, K)`."""
        fast = self._fast("member_log_prob", x, eps)
        if fast is not None:
            return fast[0]
        x = self._condition(x)
        graph = "member_log_prob"
        return self._run(graph, {"condition": x, "residual": self._residual(eps, len(x))})[0]

    def disagreement(self, x: Any, eps: Any) -> np.ndarray:
        r"""An ensemble's disagreement at residuals :math:`(B,)`: the standard deviation of its
        members' log densities there, in nats (0 where every member agrees; :math:`+\infty`
        where some but not all give zero density)."""
        terms = self.member_log_prob(x, eps).astype(np.float64)
        finite = np.isfinite(terms)
        with np.errstate(invalid="ignore"):
            spread = terms.std(-1)
        return np.where(finite.all(-1), spread, np.where(finite.any(-1), np.inf, 0.0))

    def epistemic(
        self, x: Any, n: int = 64, seed: int | np.random.Generator | None = None
    ) -> np.ndarray:
        r"""An ensemble's epistemic uncertainty at conditions :math:`(B,)`: the mutual
        information in nats between the member and the residual, estimated from ``n``
        residuals drawn from the ensemble per condition (the ``epistemic`` graph). It grows
        where the members, trained alike, disagree: away from the training data."""
        x = self._condition(x)
        if "epistemic" not in self.sessions:
            raise InputError(f"the {self.family} family has no epistemic graph: not an ensemble")
        residual = self._sample(x, self.noise(len(x), n, seed))
        return self._run("epistemic", {"condition": x, "residual": residual})[0]

    def bin_probs(self, x: Any) -> np.ndarray:
        r"""The discretized family's bin probabilities :math:`(B, N, \dots, N)` over the
        bounds, row-major."""
        fast = self._fast("bin_probs", x)
        if fast is not None:
            return fast[0]
        return self._run("bin_probs", {"condition": self._condition(x)})[0]


def _check_counts(batch: Any, n: Any) -> None:
    for value, what in ((batch, "batch"), (n, "n")):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise InputError(f"{what} must be a positive integer, got {value!r}")


def _sample_sged_mixture(
    params: dict[str, np.ndarray],
    n: int,
    lower: np.ndarray,
    upper: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    r"""``n`` exact samples :math:`(B, n, K)` of each row of an MV-SGED mixture's ``params``
    with its uniform background over ``[lower, upper]``."""
    from zoo.sim import MMSGED

    weight = params["weight"].astype(np.float64)
    B, N = weight.shape
    K = params["loc"].shape[-1]
    # The components' own weights; the background is drawn on its own below.
    weight = weight / np.maximum(weight.sum(-1, keepdims=True), np.finfo(np.float64).tiny)
    mixture = MMSGED(
        np.broadcast_to(weight[:, None], (B, n, N)),
        *(params[name][:, None] for name in ("loc", "scale", "skew", "kurtosis", "rotation")),
    )
    sample = mixture.sample(rng)
    background = params["background"].astype(np.float64)
    if background.any():
        uniform = lower + (upper - lower) * rng.random((B, n, K))
        outlier = rng.random((B, n)) < background[:, None]
        sample = np.where(outlier[..., None], uniform, sample)
    return sample.astype(np.float32)
