r"""Multivariate skewed generalised error distribution (MV-SGED)."""

__all__ = [
    "MVSGED",
]

import math

import numpy as np
from scipy.special import gammaln

# Stored rotations are float32, orthogonal to about 1e-7.
_ORTHOGONALITY_TOLERANCE = 1e-5


class MVSGED:
    r"""Creates a multivariate skewed generalised error distribution (MV-SGED).

    .. math:: f(\epsilon) = \frac{p \, \Gamma(K / 2)}
        {2 \pi^{K / 2} \prod_k s_k \, \Gamma(K / p)} \exp(-\|u\|^p)

    where :math:`u_k = y_k / (s_k (1 + \lambda_k \operatorname{sgn} y_k))` and
    :math:`y = R^T (\epsilon - \mu)`. At :math:`K = 1` this is the SGED
    :math:`\frac{p}{2 s \Gamma(1 / p)} \exp(-(|\epsilon| / (s (1 + \lambda \operatorname{sgn}
    \epsilon)))^p)`; at :math:`p = 2` and :math:`\lambda = 0` it is the Gaussian of covariance
    :math:`R \operatorname{diag}(s^2 / 2) R^T`. The paper's exponent
    :math:`[\sum_k u_k^2]^{p / K}` integrates to one only at :math:`K = 2`; the exponent
    :math:`p / 2` used here is normalised for every :math:`K`.

    Parameters broadcast against each other to the batch shape :math:`(*)`.

    References:
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        loc: The location :math:`\mu`, with shape :math:`(*, K)`.
        scale: The scales :math:`s_k > 0`, with shape :math:`(*, K)`.
        skew: The skews :math:`\lambda_k \in (-1, 1)`, with shape :math:`(*, K)`.
        kurtosis: The kurtosis :math:`p > 0`, shared by all dimensions, with shape :math:`(*)`.
        rotation: The orthogonal matrix :math:`R`, with shape :math:`(*, K, K)`.
    """

    def __init__(
        self,
        loc: np.ndarray,
        scale: np.ndarray,
        skew: np.ndarray,
        kurtosis: np.ndarray,
        rotation: np.ndarray,
    ) -> None:
        params = {
            "loc": np.asarray(loc, dtype=np.float64),
            "scale": np.asarray(scale, dtype=np.float64),
            "skew": np.asarray(skew, dtype=np.float64),
            "kurtosis": np.asarray(kurtosis, dtype=np.float64),
            "rotation": np.asarray(rotation, dtype=np.float64),
        }

        shape = params["loc"].shape
        if len(shape) < 1 or shape[-1] < 1:
            raise ValueError(f"loc must have shape (..., K) with K >= 1, got {shape}")

        K = shape[-1]
        event = {"loc": (K,), "scale": (K,), "skew": (K,), "kurtosis": (), "rotation": (K, K)}
        batches = {}

        for name, x in params.items():
            n = len(event[name])
            if x.ndim < n or x.shape[x.ndim - n :] != event[name]:
                raise ValueError(
                    f"{name} must have shape (...{''.join(f', {e}' for e in event[name])}), "
                    f"got {x.shape}"
                )
            batches[name] = x.shape[: x.ndim - n]
            _require(name, x, np.isfinite(x), "be finite")

        _require("scale", params["scale"], params["scale"] > 0, "be positive")
        _require("skew", params["skew"], np.abs(params["skew"]) < 1, "lie in (-1, 1)")
        _require("kurtosis", params["kurtosis"], params["kurtosis"] > 0, "be positive")

        R = params["rotation"]
        # A contiguous transpose lets matmul take its fast path.
        RT = np.ascontiguousarray(np.swapaxes(R, -1, -2))
        error = np.abs(RT @ R - np.eye(K)).max(initial=0.0)
        if error > _ORTHOGONALITY_TOLERANCE:
            raise ValueError(f"rotation must be orthogonal, got |R^T R - I| up to {error:.3g}")

        try:
            batch = np.broadcast_shapes(*batches.values())
        except ValueError:
            shapes = ", ".join(f"{name} {shape}" for name, shape in batches.items())
            raise ValueError(f"batch shapes do not broadcast: {shapes}") from None

        self.loc = np.broadcast_to(params["loc"], (*batch, K))
        self.scale = np.broadcast_to(params["scale"], (*batch, K))
        self.skew = np.broadcast_to(params["skew"], (*batch, K))
        self.kurtosis = np.broadcast_to(params["kurtosis"], batch)
        self.rotation = np.broadcast_to(R, (*batch, K, K))

        p = self.kurtosis
        self._log_normalizer = (
            np.log(p / 2)
            + gammaln(K / 2)
            - K / 2 * math.log(math.pi)
            - np.sum(np.log(self.scale), axis=-1)
            - gammaln(K / p)
        )

    @property
    def K(self) -> int:
        r"""The event dimension :math:`K`."""

        return self.loc.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        r"""The batch shape :math:`(*)`."""

        return self.kurtosis.shape

    def log_prob(self, eps: np.ndarray) -> np.ndarray:
        r"""Returns the log-density :math:`\log f(\epsilon)`.

        Arguments:
            eps: The residuals :math:`\epsilon`, with shape :math:`(*, K)`, broadcasting against
                the batch shape.

        Returns:
            The log-densities in float64, with the broadcast shape :math:`(*)`.
        """

        eps = np.asarray(eps, dtype=np.float64)
        if eps.ndim < 1 or eps.shape[-1] != self.K:
            raise ValueError(f"eps must have shape (..., {self.K}), got {eps.shape}")

        y = np.einsum("...jk,...j->...k", self.rotation, eps - self.loc)
        u = y / (self.scale * (1 + self.skew * np.sign(y)))

        return self._log_normalizer - np.sum(u**2, axis=-1) ** (self.kurtosis / 2)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        r"""Draws one exact sample per batch element.

        The radius :math:`\|u\| = G^{1 / p}` with :math:`G \sim \Gamma(K / p, 1)` and the direction
        is uniform on the sphere; the sign of each :math:`y_k` is :math:`+1` with probability
        :math:`(1 + \lambda_k) / 2`, which is the mass of that half-axis.

        Arguments:
            rng: The random generator.

        Returns:
            The samples in float64, with shape :math:`(*, K)`.
        """

        return _sample(rng, self.loc, self.scale, self.skew, self.kurtosis, self.rotation)


def _sample(
    rng: np.random.Generator,
    loc: np.ndarray,
    scale: np.ndarray,
    skew: np.ndarray,
    kurtosis: np.ndarray,
    rotation: np.ndarray,
) -> np.ndarray:
    z = rng.standard_normal(loc.shape)
    r = rng.standard_gamma(loc.shape[-1] / kurtosis) ** (1 / kurtosis)
    sign = np.where(rng.random(loc.shape) < (1 + skew) / 2, 1.0, -1.0)

    a = np.abs(z) * (r / np.linalg.norm(z, axis=-1))[..., None]
    y = scale * (1 + skew * sign) * sign * a

    return loc + np.einsum("...jk,...k->...j", rotation, y)


def _require(name: str, x: np.ndarray, ok: np.ndarray, rule: str) -> None:
    if not np.all(ok):
        raise ValueError(f"{name} must {rule}, got {x[~ok].flat[0]:.6g}")
