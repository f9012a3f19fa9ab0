r"""The unfamiliarity score: a density of the encoder's features, fitted after training.

A conditional density is trustworthy only near the conditions it was trained on, and its
log density cannot say where that is: a surface unlike any in training still gets a sharp,
confident mixture. Its encoder's features can. After training, the features of the training
conditions are standardised and a Gaussian mixture is fitted to them (scikit-learn's EM; one
Gaussian, :data:`COMPONENTS`, as measured); the score of a condition is the negative log
density of its features under that mixture,

.. math:: u(x) = -\log \sum_{c=1}^C w_c \, \mathcal{N}(W^\top (f(x) - \mu); m_c, \Sigma_c),

high where the features are unlike the training ones. With :math:`C = 1` it is the feature
Mahalanobis distance of Lee et al. (2018), up to a constant; with :math:`C > 1`, the
feature-density of DDU (Mukhoti et al., 2023) without class labels, which a regression has
none of. An ensemble's score is the mean of its members' scores, each fitted on its own
features. Features wider than :data:`MAX_DIMENSIONS` (the discretized family's log bin
probabilities) are first projected onto their leading principal components.

The score is a graph of its own, ``encoded_unfamiliarity`` (features to score), and merged
with ``encode`` as ``unfamiliarity`` (condition to score), both built here with
:mod:`onnx.helper`: the fit needs only the exported ``encode`` graph and the training rows,
so an export of an earlier format gains the score without its run (:mod:`zoo.export.upgrade`).
The manifest keeps the score's quantiles on training and validation rows, and calls a
condition unfamiliar beyond the validation :data:`THRESHOLD_QUANTILE`.

References:
    | A Simple Unified Framework for Detecting Out-of-Distribution Samples and Adversarial
      Attacks (Lee et al., 2018)
    | Deep Deterministic Uncertainty: A New Simple Baseline (Mukhoti et al., 2023)
"""

__all__ = [
    "COMPONENTS",
    "CONDITION_GRAPH",
    "ENCODED_GRAPH",
    "FIT_ROWS",
    "MAX_DIMENSIONS",
    "THRESHOLD_QUANTILE",
    "FeatureDensity",
    "condition_graph",
    "encoded",
    "export_score",
    "fit_feature_densities",
    "manifest_entry",
    "quantiles",
    "score",
    "score_graph",
    "split_features",
    "strided_rows",
]

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from zoo.core.files import sha256_file

if TYPE_CHECKING:
    import onnxruntime as ort

COMPONENTS = 1
r"""Gaussians of the feature mixture: one, the Mahalanobis distance, which
``benchmarks/unfamiliarity.py`` measured as good as or better than 4, 8 and 16 on held-out
terrain and photographs, at a quarter of the cost or less."""
FIT_ROWS = 20_000
r"""The most training rows the mixture is fitted on, evenly strided through the split."""
MAX_DIMENSIONS = 128
r"""Features wider than this are projected onto this many principal components."""
QUANTILES = (0.5, 0.9, 0.95, 0.99, 0.999)
r"""The score's quantiles the manifest records on the training and validation rows."""
THRESHOLD_QUANTILE = 0.99
r"""A condition is unfamiliar beyond this quantile of the validation rows' scores."""
_REG_COVAR = 1e-4
r"""Added to the covariances' diagonals, in standardised units: keeps a feature that never
varied in training (a dead unit) from a singular covariance."""
_STD_FLOOR = 1e-6
ENCODED_GRAPH = "encoded_unfamiliarity"
r"""The graph of features to score."""
CONDITION_GRAPH = "unfamiliarity"
r"""The graph of conditions to score: ``encode`` merged with :data:`ENCODED_GRAPH`; also the
name of both graphs' output."""
_TEST_ROWS = 8


@dataclass(frozen=True)
class FeatureDensity:
    r"""One Gaussian mixture over a slice of the features, in projected units.

    Arguments:
        start: The slice's first feature.
        stop: One past its last.
        shift: The training features' mean :math:`\mu` :math:`(F,)`.
        projection: :math:`W` :math:`(F, D)`: standardisation, and the principal components
            where the slice is wider than :data:`MAX_DIMENSIONS`.
        log_weight: :math:`\log w_c` :math:`(C,)`.
        means: :math:`m_c` :math:`(C, D)`.
        precision_cholesky: :math:`P_c` with :math:`\Sigma_c^{-1} = P_c P_c^\top`
            :math:`(C, D, D)`.
    """

    start: int
    stop: int
    shift: np.ndarray
    projection: np.ndarray
    log_weight: np.ndarray
    means: np.ndarray
    precision_cholesky: np.ndarray

    @property
    def log_normaliser(self) -> np.ndarray:
        r""":math:`\log w_c + \log |P_c| - \tfrac{D}{2} \log 2\pi` :math:`(C,)`."""
        dimensions = self.means.shape[1]
        log_det = np.log(np.diagonal(self.precision_cholesky, axis1=1, axis2=2)).sum(-1)
        return self.log_weight + log_det - 0.5 * dimensions * math.log(2 * math.pi)

    def score(self, features: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        r"""The negative log density :math:`(B,)` of features :math:`(B, F_{all})`, computed
        in ``dtype`` as the graph does (float32 is the reference parity judges it by)."""

        def cast(array: np.ndarray) -> np.ndarray:
            return np.asarray(array, dtype)

        z = (cast(features)[:, self.start : self.stop] - cast(self.shift)) @ cast(self.projection)
        offset = (z[:, None, :] - cast(self.means)).transpose(1, 0, 2)
        y = offset @ cast(self.precision_cholesky)
        logits = cast(self.log_normaliser)[:, None] - cast(0.5) * (y * y).sum(-1)
        top = logits.max(0)
        return -(top + np.log(np.exp(logits - top).sum(0)))


def split_features(widths: Sequence[int]) -> list[tuple[int, int]]:
    r"""The slices of the members' features side by side, widths ``widths``."""
    edges = np.cumsum([0, *widths])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _fit_one(
    features: np.ndarray, start: int, stop: int, components: int, seed: int
) -> FeatureDensity:
    from sklearn.decomposition import PCA
    from sklearn.mixture import GaussianMixture

    part = features[:, start:stop]
    shift = part.mean(0)
    scale = np.maximum(part.std(0), _STD_FLOOR)
    projection = np.diag(1.0 / scale)
    if part.shape[1] > MAX_DIMENSIONS:
        pca = PCA(MAX_DIMENSIONS, random_state=seed).fit((part - shift) / scale)
        projection = projection @ pca.components_.T
    mixture = GaussianMixture(
        components,
        covariance_type="full",
        reg_covar=_REG_COVAR,
        max_iter=200,
        n_init=1,
        random_state=seed,
    ).fit((part - shift) @ projection)
    return FeatureDensity(
        start,
        stop,
        shift,
        projection,
        np.log(mixture.weights_),
        mixture.means_,
        mixture.precisions_cholesky_,
    )


def fit_feature_densities(
    features: np.ndarray,
    widths: Sequence[int],
    components: int = COMPONENTS,
    seed: int = 0,
) -> list[FeatureDensity]:
    r"""Fits one mixture per member to the training features :math:`(N, \sum F_m)`.

    Arguments:
        features: Encoded training conditions, float64.
        widths: The members' feature widths (one for a single model).
        components: Gaussians per mixture; fewer where there are too few rows.
        seed: Seed of k-means initialisation.
    """
    components = max(1, min(components, len(features) // 20))
    return [
        _fit_one(features, start, stop, components, seed) for start, stop in split_features(widths)
    ]


def score(
    densities: Sequence[FeatureDensity], features: np.ndarray, dtype: type = np.float64
) -> np.ndarray:
    r"""The score :math:`(B,)`: the mean of the members' negative log densities."""
    return np.mean([density.score(features, dtype) for density in densities], axis=0, dtype=dtype)


def quantiles(scores: np.ndarray) -> dict[str, float]:
    r"""The :data:`QUANTILES` of ``scores``, keyed ``q50``, ``q90``, ..., ``q99.9``."""
    values = np.quantile(scores, QUANTILES)
    return {f"q{100 * q:g}": float(v) for q, v in zip(QUANTILES, values, strict=True)}


def strided_rows(
    batches: Iterator[np.ndarray], rows: int, limit: int = FIT_ROWS
) -> Iterator[np.ndarray]:
    r"""Every :math:`\lceil rows / limit \rceil`-th row of a split of ``rows`` rows, shard by
    shard: at most ``limit`` rows spread over the whole split, in constant memory."""
    stride = max(1, math.ceil(rows / limit))
    seen = 0
    for batch in batches:
        first = (-seen) % stride
        seen += len(batch)
        if first < len(batch):
            yield batch[first::stride]


def encoded(
    encode: Callable[[np.ndarray], np.ndarray], conditions: Iterator[np.ndarray], chunk: int = 512
) -> np.ndarray:
    r"""The features :math:`(N, F)`, float64, of the conditions' batches, ``chunk`` at a
    time."""
    parts = [
        encode(np.ascontiguousarray(batch[i : i + chunk], dtype=np.float32)).astype(np.float64)
        for batch in conditions
        for i in range(0, len(batch), chunk)
    ]
    return np.concatenate(parts)


def _constant(name: str, value: np.ndarray | Sequence[int]) -> TensorProto:
    array = np.asarray(value)
    array = array.astype(np.int64 if array.dtype.kind in "iu" else np.float32)
    return numpy_helper.from_array(array, name=name)


def score_graph(
    densities: Sequence[FeatureDensity], width: int, opset: int, ir_version: int
) -> onnx.ModelProto:
    r"""The ``encoded_unfamiliarity`` graph: features ``features`` :math:`(B, F)` to
    ``unfamiliarity`` :math:`(B,)`, float32, with a numerically stable log-sum-exp."""
    nodes, initializers, scores = [], [], []
    for m, density in enumerate(densities):
        p = f"unfamiliarity_{m}_"
        initializers += [
            _constant(p + "shift", density.shift),
            _constant(p + "projection", density.projection),
            _constant(p + "means", density.means),
            _constant(p + "precision", density.precision_cholesky),
            _constant(p + "normaliser", density.log_normaliser[:, None]),
        ]
        source = "features"
        if (density.start, density.stop) != (0, width):
            initializers += [
                _constant(p + "start", [density.start]),
                _constant(p + "stop", [density.stop]),
                _constant(p + "axis", [1]),
            ]
            nodes.append(
                helper.make_node(
                    "Slice", ["features", p + "start", p + "stop", p + "axis"], [p + "slice"]
                )
            )
            source = p + "slice"
        initializers += [_constant(p + "one", [1]), _constant(p + "half", np.float32(0.5))]
        nodes += [
            helper.make_node("Sub", [source, p + "shift"], [p + "centred"]),
            helper.make_node("MatMul", [p + "centred", p + "projection"], [p + "z"]),
            helper.make_node("Unsqueeze", [p + "z", p + "one"], [p + "z1"]),
            helper.make_node("Sub", [p + "z1", p + "means"], [p + "offset"]),
            helper.make_node("Transpose", [p + "offset"], [p + "offset_t"], perm=[1, 0, 2]),
            helper.make_node("MatMul", [p + "offset_t", p + "precision"], [p + "y"]),
            helper.make_node("Mul", [p + "y", p + "y"], [p + "y2"]),
            helper.make_node("ReduceSum", [p + "y2", p + "last"], [p + "q"], keepdims=0),
            helper.make_node("Mul", [p + "q", p + "half"], [p + "half_q"]),
            helper.make_node("Sub", [p + "normaliser", p + "half_q"], [p + "logits"]),
            helper.make_node("ReduceMax", [p + "logits", p + "zero"], [p + "top"], keepdims=1),
            helper.make_node("Sub", [p + "logits", p + "top"], [p + "shifted"]),
            helper.make_node("Exp", [p + "shifted"], [p + "exp"]),
            helper.make_node("ReduceSum", [p + "exp", p + "zero"], [p + "sum"], keepdims=1),
            helper.make_node("Log", [p + "sum"], [p + "log_sum"]),
            helper.make_node("Add", [p + "top", p + "log_sum"], [p + "log_density"]),
            helper.make_node("Neg", [p + "log_density"], [p + "score"]),
        ]
        initializers += [_constant(p + "last", [2]), _constant(p + "zero", [0])]
        scores.append(p + "score")
    # Each member's score is (1, B); their mean over the first axis is the model's (B,).
    initializers.append(_constant("unfamiliarity_axis", [0]))
    nodes.append(helper.make_node("Concat", scores, ["unfamiliarity_scores"], axis=0))
    nodes.append(
        helper.make_node(
            "ReduceMean",
            ["unfamiliarity_scores", "unfamiliarity_axis"],
            ["unfamiliarity"],
            keepdims=0,
        )
    )
    graph = helper.make_graph(
        nodes,
        "encoded_unfamiliarity",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", width])],
        [helper.make_tensor_value_info("unfamiliarity", TensorProto.FLOAT, ["batch"])],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = ir_version
    return model


def condition_graph(encode: onnx.ModelProto, head: onnx.ModelProto) -> onnx.ModelProto:
    r"""The ``unfamiliarity`` graph: ``encode``'s condition to the score of ``head``."""
    merged = onnx.compose.merge_models(encode, head, io_map=[("features", "features")])
    del merged.metadata_props[:]
    return merged


def manifest_entry(
    densities: Sequence[FeatureDensity],
    train_scores: np.ndarray,
    val_scores: np.ndarray,
) -> dict[str, Any]:
    r"""The manifest's ``unfamiliarity``: the mixtures' sizes, and the score's quantiles on
    the training and validation rows with the threshold beyond which a condition is
    unfamiliar."""
    val = quantiles(val_scores)
    return {
        "method": "gaussian-mixture of standardised encoder features (negative log density)",
        "members": [
            {
                "features": [d.start, d.stop],
                "dimensions": int(d.means.shape[1]),
                "components": int(d.means.shape[0]),
            }
            for d in densities
        ],
        "rows": {"train": int(len(train_scores)), "val": int(len(val_scores))},
        "quantiles": {"train": quantiles(train_scores), "val": val},
        "threshold_quantile": f"val q{100 * THRESHOLD_QUANTILE:g}",
        "threshold": val[f"q{100 * THRESHOLD_QUANTILE:g}"],
    }



def _session(model: onnx.ModelProto) -> "ort.InferenceSession":
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )


def _far(rows: np.ndarray, seed: int) -> np.ndarray:
    r"""Every other row of ``rows`` moved 3 to 6 of its columns' standard deviations away."""
    rng = np.random.default_rng(seed)
    spread = rows.std(0, keepdims=True) + 1e-3
    far = rows + np.sign(rng.standard_normal(rows.shape)) * (3 + 3 * rng.random(rows.shape)) * (
        spread
    )
    out = rows.copy()
    out[1::2] = far[1::2]
    return out.astype(np.float32)


def _parity(
    session: "ort.InferenceSession",
    name: str,
    probes: dict[str, np.ndarray],
    reference: Callable[[np.ndarray, type], np.ndarray],
) -> dict[str, Any]:
    from zoo.export.parity import compare, summarise

    results = {}
    for probe, inputs in probes.items():
        actual = session.run(None, {name: inputs})
        results[probe] = compare(
            [reference(inputs, np.float32)],
            actual,
            [reference(inputs, np.float64)],
            [CONDITION_GRAPH],
        )
    parity = summarise(results)
    parity["criterion"]["reference"] = "float64 numpy"
    return parity


def export_score(
    folder: Path,
    entry: dict[str, Any],
    widths: Sequence[int],
    dataset: Path,
    components: int = COMPONENTS,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    r"""Fits the score to the training rows of ``dataset`` and writes its two graphs with
    their test data into ``folder``, beside its ``encode.onnx``.

    Arguments:
        folder: The export folder being built.
        entry: The manifest's model entry, for the graphs' metadata.
        widths: The members' feature widths (one for a single model).
        dataset: The dataset folder the model was trained on.
        components: Gaussians per member's mixture.

    Returns:
        The two graphs' manifest entries, and the manifest's ``unfamiliarity``.

    Raises:
        ParityError: onnxruntime does not reproduce the numpy score.
    """
    from zoo.data import Dataset
    from zoo.export.manifest import graph_entry, graph_metadata
    from zoo.export.parity import ParityError
    from zoo.export.test_data import TEST_DATA, write_test_data
    from zoo.export.wrappers import GraphSpec, TensorSpec

    encode = onnx.load(str(folder / "encode.onnx"))
    encoder = _session(encode)

    def encode_rows(x: np.ndarray) -> np.ndarray:
        return encoder.run(None, {"condition": x})[0]

    data = Dataset.open(dataset, verify=False)

    def strided(split_name: str) -> np.ndarray:
        split = data.split(split_name)
        try:
            rows = strided_rows((b["condition"] for b in split.batches()), len(split))
            return np.concatenate(list(rows)).astype(np.float32)
        finally:
            split.close()

    # The training conditions are let go once encoded; the validation ones probe the graph.
    val_conditions = strided("val")
    features = {
        "train": encoded(encode_rows, iter([strided("train")])),
        "val": encoded(encode_rows, iter([val_conditions])),
    }
    densities = fit_feature_densities(features["train"], widths, components)
    width = int(features["train"].shape[1])
    head = score_graph(densities, width, entry["opset"], encode.ir_version)
    full = condition_graph(encode, head)

    def reference(f: np.ndarray, dtype: type) -> np.ndarray:
        return score(densities, f, dtype)

    def reference_of_conditions(x: np.ndarray, dtype: type) -> np.ndarray:
        return score(densities, encode_rows(x), dtype)

    val_features = features["val"].astype(np.float32)
    graphs = {}
    for name, model, input_name, rows, judge in (
        (ENCODED_GRAPH, head, "features", val_features, reference),
        (CONDITION_GRAPH, full, "condition", val_conditions, reference_of_conditions),
    ):
        onnx.helper.set_model_props(model, graph_metadata(entry, name))
        model.doc_string = f"aleatoric-zoo {name} graph"
        onnx.checker.check_model(model, full_check=True)
        session = _session(model)
        probes = {
            "val-1": rows[:1],
            "val-1000": rows[:1000],
            "far-1000": _far(rows[:1000], seed=1),
        }
        parity = _parity(session, input_name, probes, judge)
        if not parity["ok"]:
            raise ParityError(f"{name}.onnx does not reproduce the score ({parity['problem']})")
        path = folder / f"{name}.onnx"
        onnx.save_model(model, str(path))
        test_inputs = _far(rows[:_TEST_ROWS], seed=7)
        write_test_data(
            folder / name,
            [(input_name, test_inputs)],
            [(CONDITION_GRAPH, session.run(None, {input_name: test_inputs})[0])],
        )
        shape = ("batch", width) if input_name == "features" else ("batch", *rows.shape[1:])
        spec = GraphSpec(
            name,
            None,
            (TensorSpec(input_name, shape),),
            (TensorSpec(CONDITION_GRAPH, ("batch",)),),
        )
        graphs[name] = graph_entry(
            spec, sha256_file(path), path.stat().st_size, f"{name}/{TEST_DATA}", parity
        )
    train_scores = score(densities, features["train"])
    val_scores = score(densities, features["val"])
    return graphs, manifest_entry(densities, train_scores, val_scores)
