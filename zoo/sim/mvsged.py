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

    @property
    def mean(self) -> np.ndarray:
        r"""The mean :math:`\mu + R \, \mathbb{E}[y]` :math:`(*, K)`."""

        return self.loc + np.einsum("...jk,...k->...j", self.rotation, self._mean_y())

    @property
    def covariance(self) -> np.ndarray:
        r"""The covariance :math:`R \operatorname{Cov}[y] R^\top` :math:`(*, K, K)`.

        From the representation of :meth:`sample`, :math:`y_k = s_k (1 + \lambda_k S_k) S_k
        r |d_k|` with independent signs :math:`S_k`, the radius :math:`r` and a uniform
        direction :math:`d`: :math:`\mathbb{E}[y_k^2] = s_k^2 (1 + 3 \lambda_k^2)
        \mathbb{E}[r^2] / K` and, for :math:`j \ne k`, :math:`\mathbb{E}[y_j y_k] = 4
        \lambda_j \lambda_k s_j s_k \mathbb{E}[r^2] \, \mathbb{E}|d_j d_k|` with
        :math:`\mathbb{E}|d_j d_k| = 2 / (\pi K)`. The Gaussian (:math:`p = 2`,
        :math:`\lambda = 0`) gives :math:`R \operatorname{diag}(s^2 / 2) R^\top`.
        """

        K = self.K
        _, r2 = self._radius_moments()
        signed = 2 * self.skew * self.scale
        off = signed[..., :, None] * signed[..., None, :] * (2 / (math.pi * K))
        diagonal = self.scale**2 * (1 + 3 * self.skew**2) / K
        second = (off * (1 - np.eye(K)) + diagonal[..., None] * np.eye(K)) * r2[..., None, None]
        mean_y = self._mean_y()
        cov_y = second - mean_y[..., :, None] * mean_y[..., None, :]
        return self.rotation @ cov_y @ np.swapaxes(self.rotation, -1, -2)

    def _mean_y(self) -> np.ndarray:
        r""":math:`\mathbb{E}[y_k] = 2 \lambda_k s_k \mathbb{E}[r] \, \mathbb{E}|d_k|`, with
        :math:`\mathbb{E}|d_k| = \mathbb{E}|z_k| / \mathbb{E}\|z\|` for a standard normal
        :math:`z`."""

        r1, _ = self._radius_moments()
        K = self.K
        d1 = math.exp(gammaln(K / 2) - gammaln((K + 1) / 2)) / math.sqrt(math.pi)
        return 2 * self.skew * self.scale * (r1 * d1)[..., None]

    def _radius_moments(self) -> tuple[np.ndarray, np.ndarray]:
        r""":math:`\mathbb{E}[r]` and :math:`\mathbb{E}[r^2]` of the radius
        :math:`r = G^{1 / p}`, :math:`G \sim \Gamma(K / p, 1)`."""

        p, K = self.kurtosis, self.K
        base = gammaln(K / p)
        return np.exp(gammaln((K + 1) / p) - base), np.exp(gammaln((K + 2) / p) - base)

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
