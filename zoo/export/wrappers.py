r"""One :class:`torch.nn.Module` per exported graph, with explicit positional inputs.

The exporter traces a module's ``forward``; these wrappers give every operation of a family its
own ``forward`` with named tensor arguments (no ``*args``, which the exporter cannot name), and
:func:`graph_specs` says which graphs a family has, with the names, shapes and distributions of
their inputs and outputs. Shapes name their dynamic axes: ``batch`` (conditions), ``grid``
(residuals shared by every condition, or each condition's own) and ``samples`` (draws per
condition).
"""

__all__ = [
    "BinProbs",
    "Encode",
    "EncodedSetLogProb",
    "Epistemic",
    "GraphSpec",
    "GridLogProb",
    "LogProb",
    "MemberLogProb",
    "NoiseSpec",
    "Params",
    "SampleBins",
    "SampleEnsemble",
    "SampleMixture",
    "SampleNormal",
    "SetLogProb",
    "TensorSpec",
    "graph_specs",
]

from dataclasses import dataclass

from torch import Tensor, nn

from zoo.models import DensityModel

Shape = tuple[int | str, ...]

PARAMS = {
    "ldl": ("weight", "mean", "covariance", "lower", "diagonal", "background"),
    "sged": ("weight", "loc", "scale", "skew", "kurtosis", "rotation", "background"),
}
r"""The outputs of ``params``, in order: a mixture of LDL Gaussians or of MV-SGEDs, and a
background weight."""


@dataclass(frozen=True)
class TensorSpec:
    r"""A graph input or output: its name and shape, with dynamic axes named."""

    name: str
    shape: Shape


@dataclass(frozen=True)
class NoiseSpec:
    r"""A random input of ``sample``: ``uniform`` on :math:`[0, 1)` or standard ``normal``."""

    name: str
    distribution: str
    shape: Shape


@dataclass(frozen=True)
class GraphSpec:
    r"""An exported operation: the wrapper to trace and its inputs and outputs."""

    name: str
    module: nn.Module
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    noise: tuple[NoiseSpec, ...] = ()


class _Wrapper(nn.Module):
    def __init__(self, model: DensityModel) -> None:
        super().__init__()
        self.model = model


class LogProb(_Wrapper):
    r"""``log_prob(condition, residual)``: :math:`(B, *C)`, :math:`(B, K)` to :math:`(B,)`."""

    def forward(self, condition: Tensor, residual: Tensor) -> Tensor:
        return self.model.log_prob(condition, residual)


class GridLogProb(_Wrapper):
    r"""``grid_log_prob(condition, residual)``: every residual of :math:`(G, K)` under every
    condition of :math:`(B, *C)`, to :math:`(B, G)`; each condition is encoded once."""

    def forward(self, condition: Tensor, residual: Tensor) -> Tensor:
        return self.model.grid_log_prob(condition, residual)


class SetLogProb(_Wrapper):
    r"""``set_log_prob(condition, residual)``: each condition of :math:`(B, *C)` with its own
    residuals :math:`(B, G, K)`, to :math:`(B, G)`; each condition is encoded once."""

    def forward(self, condition: Tensor, residual: Tensor) -> Tensor:
        return self.model.set_log_prob(condition, residual)


class Encode(_Wrapper):
    r"""``encode(condition)``: :math:`(B, *C)` to the features :math:`(B, F)` that
    ``encoded_set_log_prob`` takes."""

    def forward(self, condition: Tensor) -> Tensor:
        return self.model.encode(condition)


class EncodedSetLogProb(_Wrapper):
    r"""``encoded_set_log_prob(features, residual)``: ``set_log_prob`` from the features of
    ``encode`` :math:`(B, F)`, so that conditions scored several times are encoded once."""

    def forward(self, features: Tensor, residual: Tensor) -> Tensor:
        return self.model.encoded_set_log_prob(features, residual)


class MemberLogProb(_Wrapper):
    r"""``member_log_prob(condition, residual)`` of an ensemble: each member's log density,
    :math:`(B, *C)`, :math:`(B, K)` to :math:`(B, M)`."""

    def forward(self, condition: Tensor, residual: Tensor) -> Tensor:
        return self.model.member_log_prob(condition, residual)


class Epistemic(_Wrapper):
    r"""``epistemic(condition, residual)`` of an ensemble: the mutual information between the
    member and the residual, from each condition's residuals :math:`(B, G, K)` drawn from the
    ensemble, to :math:`(B,)`."""

    def forward(self, condition: Tensor, residual: Tensor) -> Tensor:
        return self.model.epistemic(condition, residual)


class Params(_Wrapper):
    r"""``params(condition)``: the mixture outputs of one entry of :data:`PARAMS` in order."""

    def __init__(self, model: DensityModel, names: tuple[str, ...]) -> None:
        super().__init__(model)
        self.names = names

    def forward(self, condition: Tensor) -> tuple[Tensor, ...]:
        params = self.model.params(condition)
        return tuple(params[name] for name in self.names)


class BinProbs(_Wrapper):
    r"""``bin_probs(condition)``: :math:`(B, *C)` to :math:`(B, N, \dots, N)`."""

    def forward(self, condition: Tensor) -> Tensor:
        return self.model.bin_probs(condition)


class SampleNormal(_Wrapper):
    r"""``sample(condition, z)`` of the Gaussian and the flow: standard normal
    :math:`(B, n, K)` to residuals :math:`(B, n, K)`."""

    def forward(self, condition: Tensor, z: Tensor) -> Tensor:
        return self.model.sample_from_noise(condition, z)


class SampleMixture(_Wrapper):
    r"""``sample(condition, u, z, v)`` of the mixtures: the component uniform :math:`(B, n)`,
    the Gaussian's standard normal and the background's uniform :math:`(B, n, K)`."""

    def forward(self, condition: Tensor, u: Tensor, z: Tensor, v: Tensor) -> Tensor:
        return self.model.sample_from_noise(condition, u, z, v)


class SampleBins(_Wrapper):
    r"""``sample(condition, u, v)`` of the discretized family: the bin uniform :math:`(B, n)`
    and the uniform :math:`(B, n, K)` within the bin."""

    def forward(self, condition: Tensor, u: Tensor, v: Tensor) -> Tensor:
        return self.model.sample_from_noise(condition, u, v)


class SampleEnsemble(_Wrapper):
    r"""``sample(condition, u, v, z)`` of an ensemble: the member uniform :math:`(B, n)`, and
    every member's uniforms and normals side by side :math:`(B, n, \cdot)`."""

    def forward(self, condition: Tensor, u: Tensor, v: Tensor, z: Tensor) -> Tensor:
        return self.model.sample_from_noise(condition, u, v, z)


SAMPLERS = {
    ("z",): SampleNormal,
    ("u", "z", "v"): SampleMixture,
    ("u", "v"): SampleBins,
    ("u", "v", "z"): SampleEnsemble,
}
r"""The sample wrapper of each order of noise inputs."""


def _noise(model: DensityModel) -> tuple[type[_Wrapper] | None, tuple[NoiseSpec, ...]]:
    r"""The sample wrapper of a model and its noise, as its ``noise`` draws it; none for a
    family that does not sample from noise (the MV-SGED mixture, whose Gamma variates' shapes
    depend on the condition)."""
    layout = model.noise_layout
    if not layout:
        return None, ()
    noise = tuple(
        NoiseSpec(name, distribution, ("batch", "samples", *((columns,) if columns else ())))
        for name, distribution, columns in layout
    )
    return SAMPLERS[tuple(name for name, _, _ in layout)], noise


def graph_specs(model: DensityModel) -> list[GraphSpec]:
    r"""The graphs of a model's family, in export order.

    Every family has ``log_prob``, ``grid_log_prob``, ``set_log_prob``, ``encode`` and
    ``encoded_set_log_prob``, and every family but the MV-SGED mixture ``sample``; the mixture
    families add ``params``, the discretized family ``bin_probs`` and an ensemble
    ``member_log_prob`` and ``epistemic``.
    """
    K, shape = model.K, tuple(model.spec.condition_shape)
    condition = TensorSpec("condition", ("batch", *shape))
    sampler, noise = _noise(model)
    specs = [
        GraphSpec(
            "log_prob",
            LogProb(model),
            (condition, TensorSpec("residual", ("batch", K))),
            (TensorSpec("log_prob", ("batch",)),),
        ),
        GraphSpec(
            "grid_log_prob",
            GridLogProb(model),
            (condition, TensorSpec("residual", ("grid", K))),
            (TensorSpec("log_prob", ("batch", "grid")),),
        ),
        GraphSpec(
            "set_log_prob",
            SetLogProb(model),
            (condition, TensorSpec("residual", ("batch", "grid", K))),
            (TensorSpec("log_prob", ("batch", "grid")),),
        ),
        GraphSpec(
            "encode",
            Encode(model),
            (condition,),
            (TensorSpec("features", ("batch", model.features)),),
        ),
        GraphSpec(
            "encoded_set_log_prob",
            EncodedSetLogProb(model),
            (
                TensorSpec("features", ("batch", model.features)),
                TensorSpec("residual", ("batch", "grid", K)),
            ),
            (TensorSpec("log_prob", ("batch", "grid")),),
        ),
    ]
    if sampler is not None:
        specs.append(
            GraphSpec(
                "sample",
                sampler(model),
                (condition, *(TensorSpec(n.name, n.shape) for n in noise)),
                (TensorSpec("sample", ("batch", "samples", K)),),
                noise,
            )
        )
    if hasattr(model, "params"):
        N = getattr(model, "components", 1)
        shapes = {
            "weight": ("batch", N),
            "mean": ("batch", N, K),
            "loc": ("batch", N, K),
            "covariance": ("batch", N, K, K),
            "lower": ("batch", N, K, K),
            "diagonal": ("batch", N, K),
            "scale": ("batch", N, K),
            "skew": ("batch", N, K),
            "kurtosis": ("batch", N),
            "rotation": ("batch", N, K, K),
            "background": ("batch",),
        }
        names = PARAMS["sged" if model.family == "sged-mixture" else "ldl"]
        outputs = tuple(TensorSpec(name, shapes[name]) for name in names)
        specs.append(GraphSpec("params", Params(model, names), (condition,), outputs))
    if hasattr(model, "member_log_prob"):
        specs.append(
            GraphSpec(
                "member_log_prob",
                MemberLogProb(model),
                (condition, TensorSpec("residual", ("batch", K))),
                (TensorSpec("log_prob", ("batch", len(model.members))),),
            )
        )
        specs.append(
            GraphSpec(
                "epistemic",
                Epistemic(model),
                (condition, TensorSpec("residual", ("batch", "grid", K))),
                (TensorSpec("epistemic", ("batch",)),),
            )
        )
    if hasattr(model, "bin_probs"):
        bins = ("batch", *(model.bins,) * K)
        specs.append(
            GraphSpec("bin_probs", BinProbs(model), (condition,), (TensorSpec("bin_probs", bins),))
        )
    for spec in specs:
        spec.module.eval()
    return specs
