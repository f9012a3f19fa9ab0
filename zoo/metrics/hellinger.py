r"""The Hellinger distance between discrete distributions."""

__all__ = [
    "hellinger",
]

import numpy as np


def hellinger(p: np.ndarray, q: np.ndarray, axis: int = -1) -> np.ndarray:
    r"""Returns the Hellinger distance between discrete distributions.

    .. math:: H(P, Q) = \sqrt{1 - \sum_i \sqrt{p_i q_i}}
        = \frac{1}{\sqrt{2}} \| \sqrt{P} - \sqrt{Q} \|_2

    The paper's display sums :math:`\sqrt{(\sqrt{p_i} - \sqrt{q_i})^2}`, which is not bounded by
    one; this is the standard distance, in :math:`[0, 1]`: 0 for identical distributions, 1 for
    disjoint supports.

    References:
        | Minimum Hellinger distance estimates for parametric models (Beran, 1977)
        | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)

    Arguments:
        p: The probabilities :math:`p_i \geq 0`, summing to one along :py:`axis`.
        q: The probabilities :math:`q_i \geq 0`, summing to one along :py:`axis`.
        axis: The axis of the outcomes :math:`i`.

    Returns:
        The distances, with the broadcast shape of :py:`p` and :py:`q` less :py:`axis`.
    """

    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if np.any(p < 0) or np.any(q < 0):
        raise ValueError("probabilities must be non-negative")

    affinity = np.sum(np.sqrt(p * q), axis=axis)

    # Rounding can lift the affinity of identical distributions a hair above one.
    return np.sqrt(np.clip(1 - affinity, 0, 1))
