r"""Batched :math:`K`-dimensional Gaussians in LDL form, as exportable tensor functions.

The covariance is :math:`\Sigma = L D L^\top` with :math:`L` unit lower-triangular, whose
:math:`K(K-1)/2` strictly-lower entries are stored row by row (``lower_raw``), and
:math:`D = \operatorname{diag}(\exp(\log d))`. Every function broadcasts over leading axes and
unrolls its loops over the static :math:`K`, so it exports to ONNX without :mod:`torch.linalg`.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | Multivariate Uncertainty in Deep Learning (Russell & Reale, 2021)
    | https://arxiv.org/abs/1910.14215
"""

__all__ = [
    "LOG_D_BOUNDS",
    "ldl_covariance",
    "ldl_log_prob",
    "ldl_quadratic",
    "quadratic_features",
    "ldl_sample",
    "ldl_scale",
    "log_diagonal",
    "unit_lower",
]

import math
from functools import cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

LOG_D_BOUNDS = (-14.0, 8.0)
r"""The range of :math:`\log d` in standard units: deviations from about 1e-3 to 55."""


@cache
def _scatter(K: int) -> np.ndarray:
    r"""The 0/1 matrix :math:`(K(K-1)/2, K^2)` that puts the strictly-lower entries, row by row,
    at their places in a flattened :math:`K \times K` matrix."""
    rows, columns = np.tril_indices(K, -1)
    scatter = np.zeros((len(rows), K * K))
    scatter[np.arange(len(rows)), rows * K + columns] = 1.0
    return scatter


def _constant(array: np.ndarray, like: Tensor) -> Tensor:
    # Built from numpy at every call so that tracing for export sees a constant, not the
    # index assignment that made it.
    return torch.as_tensor(array, dtype=like.dtype, device=like.device)


def unit_lower(raw: Tensor, K: int) -> Tensor:
    r"""The unit lower-triangular :math:`L` :math:`(..., K, K)` of its strictly-lower entries
    ``raw`` :math:`(..., K(K-1)/2)`, stored row by row."""
    eye = _constant(np.eye(K), raw)
    return (raw @ _constant(_scatter(K), raw)).unflatten(-1, (K, K)) + eye


def log_diagonal(raw: Tensor) -> Tensor:
    r"""Softly bounds raw network outputs to :data:`LOG_D_BOUNDS`.

    Close to the identity well inside the range and never flat, so gradients keep flowing,
    while a runaway output can no longer make the density infinite.
    """
    lower, upper = LOG_D_BOUNDS
    return upper - F.softplus(upper - lower - F.softplus(raw - lower))


def ldl_log_prob(z: Tensor, mean: Tensor, lower_raw: Tensor, log_d: Tensor) -> Tensor:
    r"""Log density :math:`\log \mathcal{N}(z; \mu, L D L^\top)`.

    Solves :math:`L w = z - \mu` by forward substitution, so that the quadratic form is
    :math:`\sum_k w_k^2 / d_k` and the log-determinant :math:`\sum_k \log d_k`.

    Arguments:
        z: Points :math:`(..., K)`, broadcast against the parameters.
        mean: Means :math:`(..., K)`.
        lower_raw: Strictly-lower entries of :math:`L`, :math:`(..., K(K-1)/2)`.
        log_d: Log-diagonal of :math:`D`, :math:`(..., K)`.

    Returns:
        The log densities, of the broadcast leading shape.
    """
    K = z.shape[-1]
    # One common shape, so that the rows of w can be stacked whatever broadcasts where.
    residual, log_d = torch.broadcast_tensors(z - mean, log_d)
    w: list[Tensor] = []
    for i in range(K):
        row = residual[..., i]
        if i > 0:
            start = i * (i - 1) // 2
            row = row - (lower_raw[..., start : start + i] * torch.stack(w, -1)).sum(-1)
        w.append(row)
    quadratic = (torch.stack(w, -1).square() * torch.exp(-log_d)).sum(-1)
    return -0.5 * (quadratic + log_d.sum(-1) + K * math.log(2 * math.pi))


@cache
def _pairs(K: int) -> tuple[tuple[int, int], ...]:
    return tuple((i, j) for i in range(K) for j in range(i, K))


def quadratic_features(z: Tensor) -> Tensor:
    r"""The monomials :math:`\phi(z) = (z_i z_j)_{i \leq j}, (z_k)_k, 1` :math:`(..., F)`,
    :math:`F = K(K+1)/2 + K + 1`, in which every quadratic form of :func:`ldl_quadratic` is
    linear."""
    products = [z[..., i] * z[..., j] for i, j in _pairs(z.shape[-1])]
    return torch.stack([*products, *z.unbind(-1), torch.ones_like(z[..., 0])], -1)


def ldl_quadratic(mean: Tensor, lower_raw: Tensor, log_d: Tensor) -> Tensor:
    r"""The coefficients :math:`c` :math:`(..., F)` with
    :math:`(z - \mu)^\top \Sigma^{-1} (z - \mu) = c \cdot \phi(z)` (:func:`quadratic_features`).

    With the precision :math:`P = L^{-\top} D^{-1} L^{-1}`, the form is
    :math:`z^\top P z - 2 \mu^\top P z + \mu^\top P \mu`: a Gaussian's log density at many
    points is then one matrix product with their monomials, which onnxruntime runs far
    faster than the forward substitution of :func:`ldl_log_prob` at every point. The columns
    of :math:`L^{-1}` come from the same forward substitution, on the unit vectors.

    Arguments:
        mean: Means :math:`(..., K)`.
        lower_raw: Strictly-lower entries of :math:`L`, :math:`(..., K(K-1)/2)`.
        log_d: Log-diagonal of :math:`D`, :math:`(..., K)`.
    """
    K = mean.shape[-1]
    # Row k of L^{-1}, by forward substitution on the identity: m_k = e_k - sum_j L_kj m_j.
    eye = _constant(np.eye(K), mean)
    rows: list[Tensor] = []
    for k in range(K):
        row = eye[k].expand(*lower_raw.shape[:-1], K)
        if k > 0:
            start = k * (k - 1) // 2
            entries = lower_raw[..., start : start + k].unsqueeze(-1)
            row = row - (entries * torch.stack(rows, -2)).sum(-2)
        rows.append(row)
    inverse = torch.stack(rows, -2)
    # P_ij = sum_k M_ki M_kj / d_k, with M = L^{-1} (row k of it on axis -3).
    weighted = inverse.unsqueeze(-1) * torch.exp(-log_d)[..., None, None]
    precision = (weighted * inverse.unsqueeze(-2)).sum(-3)
    linear = -2 * (precision * mean.unsqueeze(-1)).sum(-2)
    constant = (linear * mean).sum(-1) * -0.5
    squares = [precision[..., i, j] * (1 if i == j else 2) for i, j in _pairs(K)]
    return torch.stack([*squares, *linear.unbind(-1), constant], -1)


def ldl_sample(mean: Tensor, lower_raw: Tensor, log_d: Tensor, z: Tensor) -> Tensor:
    r"""Samples :math:`\mu + L (\sqrt{d} \odot z)` from standard normal noise ``z``
    :math:`(..., K)`, broadcast against the parameters (shaped as in :func:`ldl_log_prob`)."""
    K = z.shape[-1]
    scaled = torch.exp(0.5 * log_d) * z
    # A broadcast product and sum: tiny batched matmuls are slow in onnxruntime.
    return mean + (unit_lower(lower_raw, K) * scaled.unsqueeze(-2)).sum(-1)


def ldl_covariance(lower_raw: Tensor, log_d: Tensor) -> Tensor:
    r"""The covariance :math:`L D L^\top` :math:`(..., K, K)`."""
    L = unit_lower(lower_raw, log_d.shape[-1])
    return (L.unsqueeze(-2) * torch.exp(log_d)[..., None, None, :] * L.unsqueeze(-3)).sum(-1)


def ldl_scale(lower_raw: Tensor, log_d: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    r"""The LDL factors of :math:`\operatorname{diag}(s) \Sigma \operatorname{diag}(s)`, the
    covariance of :math:`s \odot z`: :math:`L_{ij} s_i / s_j` and :math:`d_k s_k^2`.

    Arguments:
        lower_raw: Strictly-lower entries of :math:`L`, :math:`(..., K(K-1)/2)`.
        log_d: Log-diagonal of :math:`D`, :math:`(..., K)`.
        scale: Positive scales :math:`s`, :math:`(..., K)`.

    Returns:
        The scaled ``lower_raw`` and ``log_d``.
    """
    K = scale.shape[-1]
    ratio = (scale.unsqueeze(-1) / scale.unsqueeze(-2)).flatten(-2)
    return (
        lower_raw * (ratio @ _constant(_scatter(K), ratio).mT),
        log_d + 2 * torch.log(scale),
    )
