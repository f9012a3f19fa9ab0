r"""Rotations in SO(K) as exponentials of skew-symmetric generators."""

__all__ = [
    "generator_size",
    "rotation_from_generator",
]

import math

import numpy as np

# A Taylor polynomial of degree 15 (four blocks of four, Paterson-Stockmeyer) of a matrix scaled
# to a norm of at most 1/2 has a truncation error below 1e-18; chunks of 1024 6x6 matrices keep
# the temporaries in cache.
_THETA = 0.5
_COEFFICIENTS = np.array([1.0 / math.factorial(i) for i in range(16)]).reshape(4, 4)
_CHUNK = 1024


def generator_size(K: int) -> int:
    r"""Returns the number :math:`K(K - 1) / 2` of free entries of a :math:`K \times K`
    skew-symmetric matrix.

    Arguments:
        K: The dimension :math:`K \geq 1`.
    """

    if K < 1:
        raise ValueError(f"K must be at least 1, got {K}")

    return K * (K - 1) // 2


def rotation_from_generator(g: np.ndarray, K: int | None = None) -> np.ndarray:
    r"""Maps generator entries to the rotation :math:`R = \exp(A) \in SO(K)`.

    The generator holds the strict upper triangle of the skew-symmetric matrix :math:`A`, row by
    row: :math:`(A_{01}, A_{02}, \dots, A_{12}, \dots)`. Closed forms are used for
    :math:`K \leq 3` (Rodrigues' formula at :math:`K = 3`) and a batched Taylor
    scaling-and-squaring above.

    Arguments:
        g: The generator entries, with shape :math:`(*, K(K - 1) / 2)`.
        K: The dimension. If :py:`None`, it is inferred from the last axis of :py:`g`.

    Returns:
        The rotations, with shape :math:`(*, K, K)`, in float64.
    """

    g = np.asarray(g, dtype=np.float64)
    n = g.shape[-1]

    if K is None:
        K = round((1 + math.sqrt(1 + 8 * n)) / 2)
    if generator_size(K) != n:
        raise ValueError(f"a generator of K = {K} has {generator_size(K)} entries, got {n}")

    batch = g.shape[:-1]

    if K == 1:
        return np.ones((*batch, 1, 1))

    if K == 2:
        c, s = np.cos(g[..., 0]), np.sin(g[..., 0])
        return np.stack([c, s, -s, c], axis=-1).reshape(*batch, 2, 2)

    # A = g S with a constant 0/±1 matrix: a BLAS product instead of a fancy-index scatter
    i, j = np.triu_indices(K, 1)
    S = np.zeros((n, K * K))
    S[np.arange(n), i * K + j] = 1.0
    S[np.arange(n), j * K + i] = -1.0

    if K == 3:
        A = (g @ S).reshape(*batch, 3, 3)
        theta = np.sqrt(np.sum(g**2, axis=-1))[..., None, None]
        # sinc keeps both coefficients exact as theta -> 0
        a = np.sinc(theta / np.pi)
        b = 0.5 * np.sinc(theta / (2 * np.pi)) ** 2
        return np.eye(3) + a * A + b * (A @ A)

    g = g.reshape(-1, n)
    R = np.empty((len(g), K, K))
    for start in range(0, len(g), _CHUNK):
        R[start : start + _CHUNK] = _expm(g[start : start + _CHUNK], S)

    return R.reshape(*batch, K, K)


def _expm(g: np.ndarray, S: np.ndarray) -> np.ndarray:
    r"""Batched exponential of the skew-symmetric matrices :math:`A = g S` by Taylor
    scaling-and-squaring.

    scipy.linalg.expm handles a stack one matrix at a time, which is 10 times slower for the
    hundreds of thousands of small matrices a data set needs.
    """

    K = math.isqrt(S.shape[-1])

    # The Frobenius norm sqrt(2 |g|^2) bounds the Taylor remainder. Each matrix gets its own
    # squaring count, so a result never depends on the other rows of the batch.
    norm = np.sqrt(2 * np.sum(g**2, axis=-1))
    s = np.ceil(np.log2(np.maximum(norm, _THETA) / _THETA)).astype(int)
    # The powers I, A, A^2, A^3 share one buffer, so the four Paterson-Stockmeyer blocks are a
    # single matrix product with the Taylor coefficients.
    P = np.empty((4, len(g), K, K))
    P[0] = np.eye(K)
    P[1] = ((g / np.exp2(s)[:, None]) @ S).reshape(-1, K, K)
    np.matmul(P[1], P[1], out=P[2])
    np.matmul(P[2], P[1], out=P[3])
    A4 = P[2] @ P[2]
    B = (_COEFFICIENTS @ P.reshape(4, -1)).reshape(P.shape)

    R = B[3]
    for k in (2, 1, 0):
        R = A4 @ R
        R += B[k]

    for k in range(s.max(initial=0)):
        np.copyto(R, R @ R, where=(s > k)[:, None, None])

    return R
