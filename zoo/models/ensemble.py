r"""Deep ensembles: the mixture of trained members' densities, and their disagreement."""

__all__ = ["Ensemble", "GaussianEnsemble"]

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from zoo.models.base import DataSpec, DensityModel


def _member(spec: DataSpec, member: dict[str, Any]) -> DensityModel:
    from zoo.models import family_class

    return family_class(member["family"])(spec, **member["hyperparameters"])


class Ensemble(DensityModel):
    r"""The mixture :math:`p(\epsilon \mid x) = \sum_m w_m \, p_m(\epsilon \mid x)` of
    :math:`M` trained members of any families on the same data.

    Beyond the density, the members' disagreement is the model's epistemic uncertainty: where
    the training data said little, members trained from different seeds agree little.
    :meth:`member_log_prob` gives each member's log density, from which the spread at a
    residual or the mutual information between the member and the residual follows.

    Members whose families all give Gaussian ``params`` make a :class:`GaussianEnsemble`,
    whose ``params`` is the concatenated mixture with each member's weights times its
    :math:`w_m`: a GMM-consuming estimator takes it unchanged.

    References:
        | Simple and Scalable Predictive Uncertainty Estimation using Deep Ensembles
        | (Lakshminarayanan et al., 2017) https://arxiv.org/abs/1612.01474

        | Uncertainty Decomposition in Bayesian Neural Networks with Latent Variables
        | (Depeweg et al., 2018) https://arxiv.org/abs/1706.08495

    Arguments:
        spec: The dataset's shape, every member's.
        members: Each member's ``family`` and ``hyperparameters``.
        weights: The members' weights :math:`w_m` (normalised here); equal by default.

    Raises:
        ValueError: Fewer than two members, or weights that do not fit them.
    """

    family = "ensemble"
    trainable: ClassVar[bool] = False

    def __new__(cls, *args: Any, **kwargs: Any) -> "Ensemble":
        # Copies (copy.deepcopy) come through here without arguments, already of their class.
        members = kwargs.get("members", args[1] if len(args) > 1 else None)
        if cls is Ensemble and members and all(m["family"] in GAUSSIAN for m in members):
            cls = GaussianEnsemble
        return super().__new__(cls)

    def __init__(
        self,
        spec: DataSpec,
        members: Sequence[dict[str, Any]],
        weights: Sequence[float] | None = None,
    ) -> None:
        super().__init__(spec, encoder=False)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two members, got {len(members)}")
        weights = [1.0] * len(members) if weights is None else list(weights)
        if len(weights) != len(members) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError("the weights must be one non-negative number per member")
        self.member_configs = [dict(m) for m in members]
        self.members = nn.ModuleList(_member(spec, member) for member in members)
        total = sum(weights)
        self.register_buffer("log_weight", torch.log(torch.tensor([w / total for w in weights])))
        self.bounded = all(member.bounded for member in self.members)
        self.features = sum(member.features for member in self.members)

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "members": self.member_configs,
            "weights": [math.exp(w) for w in self.log_weight.tolist()],
        }

    def member_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        r"""Each member's log density :math:`(B, M)` of residuals :math:`(B, K)`."""
        return torch.stack([member.log_prob(x, eps) for member in self.members], -1)

    def log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        return torch.logsumexp(self.member_log_prob(x, eps) + self.log_weight, -1)

    def epistemic(self, x: Tensor, eps: Tensor) -> Tensor:
        r"""The mutual information :math:`I(m; \epsilon \mid x)` in nats :math:`(B,)`, estimated
        from each condition's residuals :math:`(B, G, K)` drawn from the ensemble:

        .. math:: I = \mathbb{E}_{\epsilon \sim p}
            \Big[\sum_m r_m(\epsilon) \log \frac{r_m(\epsilon)}{w_m}\Big],
            \quad r_m = \frac{w_m p_m(\epsilon \mid x)}{p(\epsilon \mid x)},

        the information a residual gives about which member drew it: 0 where the members
        agree, at most :math:`-\sum_m w_m \log w_m` where they share no mass. A residual of
        zero density under every member adds 0."""
        joint = self._encoded_member_log_prob(self.encode(x), eps) + self.log_weight
        total = torch.logsumexp(joint, -1, keepdim=True)
        log_r = joint - total
        terms = torch.exp(log_r) * (log_r - self.log_weight)
        # A member of zero density contributes 0 (0 log 0), and so does a residual of none.
        terms = torch.where(torch.isfinite(log_r), terms, torch.zeros_like(terms))
        # Each residual's sum is a KL divergence, >= 0 but for rounding.
        return terms.sum(-1).clamp(min=0).mean(-1)

    def grid_log_prob(self, x: Tensor, eps: Tensor) -> Tensor:
        terms = torch.stack([member.grid_log_prob(x, eps) for member in self.members], -1)
        return torch.logsumexp(terms + self.log_weight, -1)

    def encode(self, x: Tensor) -> Tensor:
        r"""The members' features side by side, :math:`(B, \sum_m F_m)`."""
        return torch.cat([member.encode(x) for member in self.members], -1)

    def _encoded_member_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        r"""Each member's ``encoded_set_log_prob`` from its share of the features,
        :math:`(B, G, M)`."""
        widths = [member.features for member in self.members]
        return torch.stack(
            [
                member.encoded_set_log_prob(features, eps)
                for member, features in zip(self.members, h.split(widths, -1), strict=True)
            ],
            -1,
        )

    def encoded_set_log_prob(self, h: Tensor, eps: Tensor) -> Tensor:
        return torch.logsumexp(self._encoded_member_log_prob(h, eps) + self.log_weight, -1)

    @property
    def noise_layout(self) -> tuple[tuple[str, str, int], ...]:
        r"""``u`` :math:`(B, n)` choosing the member, then every member's uniforms side by side
        in ``v`` and its normals in ``z``, :math:`(B, n, \cdot)` each."""
        layouts = [member.noise_layout for member in self.members]
        if not all(layouts):
            return ()
        uniform = sum(max(c, 1) for layout in layouts for _, d, c in layout if d == "uniform")
        normal = sum(max(c, 1) for layout in layouts for _, d, c in layout if d == "normal")
        return (("u", "uniform", 0), ("v", "uniform", uniform), ("z", "normal", normal))

    def sample_from_noise(self, x: Tensor, u: Tensor, v: Tensor, z: Tensor) -> Tensor:
        r"""Every member's samples from its share of ``v`` and ``z``, and for each draw the
        member ``u`` picks: compare-and-count on the cumulative weights, a one-hot sum."""
        samples, used = [], {"uniform": 0, "normal": 0}
        for member in self.members:
            noise = []
            for _, distribution, columns in member.noise_layout:
                pool = v if distribution == "uniform" else z
                start = used[distribution]
                used[distribution] += max(columns, 1)
                part = pool[..., start : start + max(columns, 1)]
                noise.append(part if columns else part[..., 0])
            samples.append(member.sample_from_noise(x, *noise))
        cdf = torch.cumsum(torch.exp(self.log_weight), -1)
        index = (u.unsqueeze(-1) > cdf).sum(-1).clamp(max=len(self.members) - 1)
        chosen = (index.unsqueeze(-1) == torch.arange(len(self.members))).to(z.dtype)
        return (torch.stack(samples, -1) * chosen.unsqueeze(-2)).sum(-1)


GAUSSIAN = ("fixed-gaussian", "gaussian", "gmm")
r"""The families whose ``params`` are a mixture of LDL Gaussians and a background."""


class GaussianEnsemble(Ensemble):
    r"""An :class:`Ensemble` of Gaussian families, with their concatenated mixture as
    ``params``."""

    @property
    def components(self) -> int:
        r"""The Gaussian components of all members."""
        return sum(getattr(member, "components", 1) for member in self.members)

    def params(self, x: Tensor) -> dict[str, Tensor]:
        r"""The members' mixtures side by side in raw units: ``weight`` :math:`(B, N)` (each
        member's times its :math:`w_m`), ``mean``, ``covariance``, ``lower``, ``diagonal``,
        and the ``background`` weight :math:`(B,)`, the weighted sum of the members'."""
        parts = [member.params(x) for member in self.members]
        weight = torch.exp(self.log_weight)
        out = {
            name: torch.cat([part[name] for part in parts], 1)
            for name in ("mean", "covariance", "lower", "diagonal")
        }
        out["weight"] = torch.cat([p["weight"] * w for p, w in zip(parts, weight, strict=True)], 1)
        out["background"] = sum(p["background"] * w for p, w in zip(parts, weight, strict=True))
        return out
