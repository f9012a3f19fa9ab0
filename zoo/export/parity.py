r"""Torch against onnxruntime on the same inputs: probes drawn from the model's own statistics.

Conditions are drawn from the training distribution's mean and standard deviation, which the
model keeps as buffers; residuals from the residual statistics. The out-of-bounds probes put
every other residual beyond the residual bounds (and others exactly on them) and every other
condition 3 to 6 standard deviations out, so that the :math:`-\infty` pattern of a bounded
family is compared as well as finite values far from the data.

A trained model in float32 is ill-conditioned far from its data: a flow's log density of
-180,000 differs between two float32 evaluations in the first decimal. So the graph is judged
against the model in float64: over the probes, onnxruntime must be as close to it as float32
torch is (see :func:`summarise`), within each decade of magnitude, so that large tail values
do not excuse errors on ordinary ones; and its non-finite values must be torch's. The plain
difference between onnxruntime and float32 torch is reported as well.
"""

__all__ = [
    "PROBES",
    "RELATIVE",
    "SLACK",
    "TIE_MARGIN",
    "TOLERANCE",
    "Comparison",
    "ParityError",
    "compare",
    "probe_inputs",
    "resolve_ties",
    "summarise",
]

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from zoo.export.wrappers import GraphSpec
from zoo.models import DensityModel

TOLERANCE = 1e-4
r"""The error onnxruntime may always have against the float64 model, beyond torch's own."""
SLACK = 8.0
r"""How many times float32 torch's largest error (against float64, within a decade of
magnitude) onnxruntime's may be: two float32 evaluations that round differently err alike, but
where a model is ill-conditioned (far from its data) which one errs more on a value is chance,
and the largest ratio grows with the values compared: five-member ensembles' graphs, with five
times a member's outputs, reached 4.3 (scalar-k6's params, covariances of 10 to 100: 26.3
against torch's 6.2; image-k2's set_log_prob, log densities of -1e4 to -1e5: 416 against 96)."""
RELATIVE = 1e-3
r"""And, on values of magnitude 10 or more, the error allowed relative to the value: far from
the data a trained flow's float32 evaluations, torch's included, differ from float64 by up to
1e-3 relative, and which of two evaluations is worse on one value is chance."""

PROBES = {
    "random-1": (1, False),
    "random-1000": (1000, False),
    "out-of-bounds-1": (1, True),
    "out-of-bounds-1000": (1000, True),
}
r"""Named probes: the batch (rows, or total evaluations of a grid or sampler) and whether the
residuals leave the bounds."""
TIE_MARGIN = 1e-5
r"""How far a sampler's choice uniform is nudged to find the draws that lie on a tie between two
components or bins (:func:`resolve_ties`): well beyond the float32 rounding of cumulative
probabilities, far below a probability a broken graph could miss by."""


class ParityError(RuntimeError):
    r"""An exported graph does not reproduce the torch model."""


def _conditions(
    model: DensityModel, batch: int, out_of_bounds: bool, generator: torch.Generator
) -> Tensor:
    r"""Conditions from the model's condition statistics; with ``out_of_bounds``, every other
    one lies 3 to 6 standard deviations from the mean, beyond most training data."""
    z = torch.randn((batch, *model.spec.condition_shape), generator=generator)
    if out_of_bounds:
        far = z.sign() * (3 + 3 * torch.rand(z.shape, generator=generator))
        z = torch.where((torch.arange(batch) % 2 == 1).view(-1, *(1,) * (z.ndim - 1)), far, z)
    return model.condition_mean + model.condition_std * z


def _residuals(
    model: DensityModel, rows: int, out_of_bounds: bool, generator: torch.Generator
) -> Tensor:
    r"""Residuals from the model's residual statistics; with ``out_of_bounds``, every other row
    leaves the bounds in some dimension and every fourth lies on a bound."""
    z = torch.randn(rows, model.K, generator=generator)
    eps = model.residual_mean + model.residual_std * z
    if not out_of_bounds:
        return eps
    lower = torch.tensor(model.spec.lower, dtype=eps.dtype)
    upper = torch.tensor(model.spec.upper, dtype=eps.dtype)
    width = upper - lower
    beyond = torch.rand(rows, model.K, generator=generator) * width + 1e-3 * width
    side = torch.rand(rows, model.K, generator=generator) < 0.5
    outside = torch.where(side, lower - beyond, upper + beyond)
    dimension = torch.randint(model.K, (rows,), generator=generator)
    leave = (torch.arange(model.K) == dimension[:, None]) & (torch.arange(rows)[:, None] % 2 == 0)
    eps = torch.where(leave, outside, eps)
    on_bound = torch.where(side, lower, upper)
    return torch.where((torch.arange(rows)[:, None] % 4 == 1) & ~leave, on_bound, eps)


def probe_inputs(
    model: DensityModel,
    spec: GraphSpec,
    batch: int,
    out_of_bounds: bool,
    seed: int = 0,
    far: bool | None = None,
) -> tuple[Tensor, ...]:
    r"""Inputs of a graph for ``batch`` evaluations; with ``out_of_bounds``, residuals beyond
    the bounds and, unless ``far`` is False, conditions far from the data.

    ``log_prob``, ``params``, ``bin_probs`` and ``encode`` take ``batch`` rows;
    ``grid_log_prob`` takes a grid of ``batch / 10`` residuals under 10 conditions (one
    residual and one condition for a batch under 100), and ``set_log_prob`` as many, each
    condition its own (``encoded_set_log_prob`` the features of those conditions); ``sample``
    draws 4 samples for each of ``batch / 4`` conditions (one for a batch under 8).
    """
    generator = torch.Generator().manual_seed(seed + out_of_bounds)
    far = out_of_bounds if far is None else far
    if spec.name == "grid_log_prob":
        conditions = 10 if batch >= 100 else 1
        return (
            _conditions(model, conditions, far, generator),
            _residuals(model, batch // conditions, out_of_bounds, generator),
        )
    if spec.name in ("set_log_prob", "encoded_set_log_prob", "epistemic"):
        conditions = 10 if batch >= 100 else 1
        residuals = _residuals(model, batch, out_of_bounds, generator)
        condition = _conditions(model, conditions, far, generator)
        if spec.name == "encoded_set_log_prob":
            # The features of conditions, as the encode graph gives them.
            with torch.no_grad():
                condition = model.encode(condition)
        return condition, residuals.reshape(conditions, batch // conditions, model.K)
    if spec.name == "sample":
        rows, n = (batch // 4, 4) if batch >= 8 else (batch, 1)
        return (
            _conditions(model, rows, far, generator),
            *model.noise(rows, n, generator),
        )
    condition = _conditions(model, batch, far, generator)
    if spec.name in ("log_prob", "member_log_prob"):
        return condition, _residuals(model, batch, out_of_bounds, generator)
    return (condition,)


def _decades(values: np.ndarray) -> np.ndarray:
    r"""The decade of magnitude of each value: 0 below 10, 1 below 100, and so on."""
    return np.floor(np.log10(np.maximum(np.abs(values), 1.0))).astype(int)


@dataclass
class Comparison:
    r"""One probe: its figures, what is wrong, and per output its finite float64 values with
    the errors of onnxruntime and of float32 torch against them."""

    figures: dict[str, Any]
    problems: list[str] = field(default_factory=list)
    errors: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)


def compare(
    expected: Sequence[np.ndarray],
    actual: Sequence[np.ndarray],
    reference: Sequence[np.ndarray],
    names: Sequence[str],
    torch_reference: Sequence[np.ndarray] | None = None,
) -> Comparison:
    r"""Compares onnxruntime's outputs with float32 torch's, and both with float64 torch's.

    Arguments:
        expected: The float32 torch outputs.
        actual: The onnxruntime outputs.
        reference: The float64 torch outputs on the same inputs.
        names: The outputs' names, for messages.
        torch_reference: The float64 outputs to judge float32 torch by, where they differ
            from onnxruntime's (:func:`resolve_ties`); ``reference`` by default.

    Returns:
        The figures ``max_abs_diff`` between onnxruntime and float32 torch on finite values
        and ``max_abs_diff_below_10`` on those of magnitude below 10; ``onnxruntime_error``
        and ``torch_error``, the largest differences of each from float64; ``nonfinite``, how
        many outputs torch gives as non-finite. Shape and non-finite mismatches are problems;
        the errors are judged by :func:`summarise`, over all probes of a graph.
    """
    keys = ("max_abs_diff", "max_abs_diff_below_10", "onnxruntime_error", "torch_error")
    figures: dict[str, Any] = dict.fromkeys(keys, 0.0)
    figures["nonfinite"] = 0
    comparison = Comparison(figures)
    torch_reference = reference if torch_reference is None else torch_reference
    for name, want, got, true, torch_true in zip(
        names, expected, actual, reference, torch_reference, strict=True
    ):
        want, got, true, torch_true = (
            np.asarray(a, dtype=np.float64) for a in (want, got, true, torch_true)
        )
        if want.shape != got.shape:
            comparison.problems.append(f"{name}: shape {got.shape}, want {want.shape}")
            continue
        finite = np.isfinite(want)
        figures["nonfinite"] += int((~finite).sum())
        if not np.array_equal(want[~finite], got[~finite], equal_nan=True):
            comparison.problems.append(f"{name}: the non-finite values differ from torch's")
        if not np.isfinite(got[finite]).all():
            comparison.problems.append(f"{name}: non-finite where torch is finite")
            continue
        diff = np.abs(got[finite] - want[finite])
        small = np.abs(want[finite]) < 10
        both = finite & np.isfinite(true) & np.isfinite(torch_true)
        ours, theirs = np.abs(got[both] - true[both]), np.abs(want[both] - torch_true[both])
        for key, values in zip(keys, (diff, diff[small], ours, theirs), strict=True):
            figures[key] = max(figures[key], float(values.max(initial=0.0)))
        comparison.errors.append((name, true[both], ours, theirs))
    return comparison


def resolve_ties(sample: np.ndarray, references: Sequence[np.ndarray]) -> tuple[np.ndarray, int]:
    r"""Per draw, the float64 sample of ``references`` :math:`(B, n, K)` nearest to
    ``sample``, and how many draws took another than the first.

    The references are the float64 sampler on the probe's noise and on its choice uniform
    nudged by :data:`TIE_MARGIN` either way. A choice uniform within float32 rounding of a
    cumulative probability picks either neighbouring component or bin, depending on how a
    runtime rounds the probabilities; away from such a tie the nudged references are the
    first one, so nothing else is excused.
    """
    distance = np.stack([np.abs(sample - r).max(-1) for r in references])
    nearest = distance.argmin(0)
    resolved = np.take_along_axis(np.stack(references), nearest[None, ..., None], 0)[0]
    return resolved, int((nearest != 0).sum())


def summarise(comparisons: Mapping[str, Comparison]) -> dict[str, Any]:
    r"""One graph's parity over its probes: the largest figures, the judgement and each probe.

    Per output and decade of magnitude, pooled over the probes, onnxruntime's error against
    float64 on a value :math:`v` may be :data:`TOLERANCE` plus :data:`SLACK` times float32
    torch's largest error in that decade, plus :data:`RELATIVE` times :math:`|v|` if
    :math:`|v| \geq 10`.
    """
    problems = [f"{probe}: {p}" for probe, c in comparisons.items() for p in c.problems]
    pooled: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for comparison in comparisons.values():
        for name, values, ours, theirs in comparison.errors:
            pooled.setdefault(name, []).append((values, ours, theirs))
    for name, parts in pooled.items():
        values, ours, theirs = (np.concatenate(part) for part in zip(*parts, strict=True))
        decades, magnitude = _decades(values), np.abs(values)
        for decade in np.unique(decades):
            band = decades == decade
            allowed = TOLERANCE + SLACK * theirs[band].max()
            allowed = allowed + RELATIVE * magnitude[band] * (magnitude[band] >= 10)
            if (ours[band] > allowed).any():
                low = 0 if decade == 0 else 10**decade
                problems.append(
                    f"{name}: error {ours[band].max():.3g} against float64 on values of "
                    f"magnitude {low:g} to {10 ** (decade + 1):g}, where float32 torch's is "
                    f"{theirs[band].max():.3g}"
                )
    keys = ("max_abs_diff", "max_abs_diff_below_10", "onnxruntime_error", "torch_error")
    result: dict[str, Any] = {
        "criterion": {
            "reference": "float64 torch",
            "tolerance": TOLERANCE,
            "slack": SLACK,
            "relative": RELATIVE,
        },
        **{key: max(c.figures[key] for c in comparisons.values()) for key in keys},
        "nonfinite": sum(c.figures["nonfinite"] for c in comparisons.values()),
        "ok": not problems,
        "probes": {probe: c.figures for probe, c in comparisons.items()},
    }
    if problems:
        result["problem"] = problems[0]
    return result
