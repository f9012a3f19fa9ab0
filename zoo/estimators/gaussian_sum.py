r"""The Gaussian-sum filter: a Gaussian mixture belief updated by Gaussian-mixture measurements.

The belief over the 2-D position is :math:`\sum_i w_i \mathcal{N}(h; m_i, P_i)`. A landmark's
density (:class:`~zoo.estimators.landmark_mixtures.LandmarkMixtures`) is a mixture of Gaussians
:math:`\mathcal{N}(h; y_n, R_n)` of weights :math:`v_n` and a background of constant density
:math:`c = w_{bg} / V` on a box, so the posterior is again a mixture: each pair :math:`(i, n)`
is a Kalman update of weight :math:`w_i v_n \mathcal{N}(y_n; m_i, P_i + R_n)`, and each prior
component survives the background with weight :math:`w_i \, c \, \Pr_i(\text{box})`, its mean
and covariance kept (the truncation to the box is neglected, as is exact when the component
lies inside it; its mass there is taken per axis). The landmarks of a frame are taken one after
another, which is the same product as taking them at once.

Each update multiplies the number of components by :math:`N + 1`, so after each landmark the
mixture is reduced to at most :math:`M`: the lightest components whose weights sum to at most
:data:`PRUNE` are dropped (the total variation distance to the belief before is at most the
mass dropped); then, if more than :math:`M` are left, the :math:`M` heaviest become the seeds
of :math:`M` groups, every other component joins the seed whose pairwise merge with it costs
least by Runnalls' criterion

.. math:: B_{ij} = \tfrac12 \left[ (w_i + w_j) \log |P_{ij}| - w_i \log |P_i|
    - w_j \log |P_j| \right],

and each group is replaced by the Gaussian of its moments (a one-pass clustering in the manner
of Schieferdecker and Huber, 2009: :math:`n M` criteria, where Runnalls' greedy pairwise
merging evaluates :math:`O(n^2)` per merge). By the
joint convexity of the Kullback-Leibler divergence, the divergence of the reduced mixture from
the pruned one is at most :math:`\tfrac12 [\sum_G W_G \log |P_G| - \sum_i w_i \log |P_i|]`,
the sum of each group's moment-matching cost, which :meth:`GaussianSumFilter.update` returns.

Each component carries the share of it that descends from the lost-track hypothesis
(:meth:`GaussianSumFilter.add`), so the filter reports the posterior probability that it had
lost track, as the particle filter does.

References:
    | Nonlinear Bayesian estimation using Gaussian sum approximations
    | (Alspach and Sorenson, 1972) https://doi.org/10.1109/TAC.1972.1100034

    | Kullback-Leibler approach to Gaussian mixture reduction (Runnalls, 2007)
    | https://doi.org/10.1109/TAES.2007.4383588

    | Mixture reduction algorithms for target tracking in clutter (Salmond, 1990)
    | https://doi.org/10.1117/12.21607

    | Gaussian mixture reduction via clustering (Schieferdecker and Huber, 2009)
    | https://ieeexplore.ieee.org/document/5203708
"""

__all__ = ["PRUNE", "GaussianSumFilter", "moments"]

import numpy as np

from zoo.errors import InputError
from zoo.estimators.frame_error import frame_error_posterior
from zoo.estimators.landmark_mixtures import LandmarkMixtures

PRUNE = 1e-4
r"""After each landmark the lightest components whose normalised weights sum to at most this
are dropped: each landmark's pruning moves the belief by at most this in total variation."""


_LOG_2PI = np.log(2 * np.pi)


def moments(
    weights: np.ndarray, means: np.ndarray, covariances: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    r"""The mean and covariance of a Gaussian mixture of weights :math:`(n,)` (summing to
    one), means :math:`(n, D)` and covariances :math:`(n, D, D)`."""
    mean = weights @ means
    spread = means - mean
    covariance = np.einsum("i,ijk->jk", weights, covariances) + np.einsum(
        "i,ij,ik->jk", weights, spread, spread
    )
    return mean, covariance


def _pair_cost(
    weights: np.ndarray,
    means: np.ndarray,
    pa: np.ndarray,
    pb: np.ndarray,
    pd: np.ndarray,
    log_det: np.ndarray,
    rows: np.ndarray,
    columns: np.ndarray,
) -> np.ndarray:
    r"""Runnalls' cost :math:`B_{ij}` :math:`(|rows|, |columns|)` of merging each component
    ``rows[a]`` with each ``columns[b]`` by their moments, from the covariances' entries
    ``pa, pb, pd`` and log determinants."""
    wi, wj = weights[rows, None], weights[columns]
    total = wi + wj
    fi, fj = wi / total, wj / total
    fij = fi * fj
    dx = means[rows, 0, None] - means[columns, 0]
    dy = means[rows, 1, None] - means[columns, 1]
    ca = fi * pa[rows, None] + fj * pa[columns] + fij * dx * dx
    cb = fi * pb[rows, None] + fj * pb[columns] + fij * dx * dy
    cd = fi * pd[rows, None] + fj * pd[columns] + fij * dy * dy
    return 0.5 * (
        total * np.log(ca * cd - cb * cb) - wi * log_det[rows, None] - wj * log_det[columns]
    )


class GaussianSumFilter:
    r"""A Gaussian-sum filter over the 2-D camera position, reduced to at most ``components``
    Gaussians after each landmark.

    Arguments:
        weights: The belief's weights :math:`(n,)`, positive, summing to one.
        means: Its means :math:`(n, 2)`.
        covariances: Its covariances :math:`(n, 2, 2)`.
        components: The cap :math:`M \ge 1` on the components after each landmark.

    Raises:
        InputError: A cap below 1.
    """

    def __init__(
        self, weights: np.ndarray, means: np.ndarray, covariances: np.ndarray, components: int
    ) -> None:
        if components < 1:
            raise InputError(
                f"the Gaussian-sum filter needs a component cap of at least 1, got {components}"
            )
        self.components = components
        self.weights = np.asarray(weights, np.float64)
        self.means = np.asarray(means, np.float64)
        self.covariances = np.asarray(covariances, np.float64)
        self.lost = np.zeros(len(self.weights))

    @classmethod
    def from_gaussian(
        cls, mean: np.ndarray, covariance: np.ndarray, components: int
    ) -> "GaussianSumFilter":
        r"""A filter whose belief is one Gaussian."""
        return cls(np.ones(1), np.asarray(mean)[None], np.asarray(covariance)[None], components)

    @property
    def mean(self) -> np.ndarray:
        r"""The belief's mean :math:`(2,)`."""
        return moments(self.weights, self.means, self.covariances)[0]

    @property
    def covariance(self) -> np.ndarray:
        r"""The belief's covariance :math:`(2, 2)`, the spread of its components included."""
        return moments(self.weights, self.means, self.covariances)[1]

    @property
    def lost_mass(self) -> float:
        r"""The belief's probability of descending from the lost-track hypothesis."""
        return float(self.weights @ self.lost)

    def predict(self, delta: np.ndarray, covariance: np.ndarray) -> None:
        r"""Moves every component by the odometry ``delta`` :math:`(2,)` and adds the process
        noise ``covariance`` :math:`(2, 2)`."""
        self.means = self.means + delta
        self.covariances = self.covariances + covariance

    def add(self, weight: float, mean: np.ndarray, covariance: np.ndarray) -> None:
        r"""Mixes a hypothesis of prior probability ``weight`` into the belief: the
        lost-track hypothesis, a Gaussian as wide as the search square, before a frame's
        update."""
        self.weights = np.append(self.weights * (1 - weight), weight)
        self.means = np.concatenate([self.means, np.asarray(mean, np.float64)[None]])
        self.covariances = np.concatenate(
            [self.covariances, np.asarray(covariance, np.float64)[None]]
        )
        self.lost = np.append(self.lost, 1.0)

    def update(
        self, mixtures: LandmarkMixtures, frame_covariance: np.ndarray | None = None
    ) -> tuple[float, float]:
        r"""Updates the belief with each landmark of a frame in turn, reducing after each.

        Arguments:
            mixtures: The frame's landmark densities.
            frame_covariance: The covariance :math:`Q` :math:`(2, 2)` of the error the
                frame's landmarks share (:mod:`zoo.estimators.frame_error`); None for
                independent landmarks.

        Returns:
            The frame's log marginal likelihood and the sum of the reductions' bounds on
            their Kullback-Leibler error (:meth:`reduce`).
        """
        if frame_covariance is not None:
            prior_mean, prior_covariance = self.mean, self.covariance
            self.covariances = self.covariances + frame_covariance
        log_likelihood, cost = 0.0, 0.0
        for landmark in range(len(mixtures)):
            log_likelihood += self._landmark(mixtures, landmark)
            cost += self.reduce()
        if frame_covariance is not None:
            self.means, self.covariances = frame_error_posterior(
                prior_mean, prior_covariance, frame_covariance, self.means, self.covariances
            )
        return log_likelihood, cost

    def _landmark(self, mixtures: LandmarkMixtures, landmark: int) -> float:
        # Every pair (prior i, measurement n) at once, the 2 x 2 algebra written out on the
        # matrices' entries: the arrays are small, so numpy's per-call cost is the update's.
        m, P = self.means, self.covariances
        mx, my = m[:, 0, None], m[:, 1, None]
        pa, pb, pd = P[:, 0, 0, None], P[:, 0, 1, None], P[:, 1, 1, None]
        y, R = mixtures.mean[landmark], mixtures.covariance[landmark]
        sa, sb, sd = pa + R[:, 0, 0], pb + R[:, 0, 1], pd + R[:, 1, 1]
        det = sa * sd - sb * sb
        ia, ib, id_ = sd / det, -sb / det, sa / det
        dx, dy = y[:, 0] - mx, y[:, 1] - my
        k00, k01 = pa * ia + pb * ib, pa * ib + pb * id_
        k10, k11 = pb * ia + pd * ib, pb * ib + pd * id_
        c00 = pa - k00 * pa - k01 * pb
        c01 = pb - k00 * pb - k01 * pd
        c11 = pd - k10 * pb - k11 * pd
        with np.errstate(divide="ignore"):
            log_measurement = np.log(mixtures.weight[landmark])
            log_prior = np.log(self.weights)
        quadratic = ia * dx * dx + 2 * ib * dx * dy + id_ * dy * dy
        log_weight = (
            log_prior[:, None] + log_measurement - _LOG_2PI - 0.5 * (np.log(det) + quadratic)
        )
        means = np.stack([mx + k00 * dx + k01 * dy, my + k10 * dx + k11 * dy], -1)
        covariances = np.stack([c00, c01, c01, c11], -1)
        log_weights = [log_weight.ravel()]
        parts_means, parts_covariances = [means.reshape(-1, 2)], [covariances.reshape(-1, 2, 2)]
        lost = [np.repeat(self.lost, len(y))]
        if mixtures.background[landmark] > 0:
            with np.errstate(divide="ignore"):
                log_background = np.log(mixtures.background_density(landmark, m, P))
            log_weights.append(log_prior + log_background)
            parts_means.append(m)
            parts_covariances.append(P)
            lost.append(self.lost)
        log_weight = np.concatenate(log_weights)
        peak = log_weight.max()
        if not np.isfinite(peak):
            # The landmark gives zero density to every component: it says nothing.
            return 0.0
        weights = np.exp(log_weight - peak)
        total = weights.sum()
        self.weights = weights / total
        self.means = np.concatenate(parts_means)
        self.covariances = np.concatenate(parts_covariances)
        self.lost = np.concatenate(lost)
        return float(peak + np.log(total))

    def reduce(self) -> float:
        r"""Drops the lightest components whose weights sum to at most :data:`PRUNE`, then
        merges each component beyond the :attr:`components` heaviest into the heaviest one
        whose merge with it costs least (Runnalls' :math:`B`), each group by its moments.

        Returns:
            The sum over the merged groups of :math:`B = \tfrac12 [W \log |P_G| - \sum_{i
            \in G} w_i \log |P_i|]`, which bounds the Kullback-Leibler divergence of the
            reduced mixture from the pruned one.
        """
        order = np.argsort(self.weights)
        dropped = np.cumsum(self.weights[order]) <= PRUNE
        if dropped.any():
            self._select(order[dropped.sum() :])
        n, M = len(self.weights), self.components
        if n <= M:
            return 0.0
        # The heaviest M, the seeds, come last in the ascending order of the survivors.
        order = np.argsort(self.weights)
        seeds, rest = order[n - M :], order[: n - M]
        weights, means, P = self.weights, self.means, self.covariances
        pa, pb, pd = P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]
        log_det = np.log(pa * pd - pb * pb)
        group = np.empty(n, dtype=np.int64)
        group[seeds] = np.arange(M)
        group[rest] = np.argmin(_pair_cost(weights, means, pa, pb, pd, log_det, rest, seeds), 1)
        total = np.bincount(group, weights, M)
        share = weights / total[group]
        mx = np.bincount(group, share * means[:, 0], M)
        my = np.bincount(group, share * means[:, 1], M)
        dx, dy = means[:, 0] - mx[group], means[:, 1] - my[group]
        ca = np.bincount(group, share * (pa + dx * dx), M)
        cb = np.bincount(group, share * (pb + dx * dy), M)
        cd = np.bincount(group, share * (pd + dy * dy), M)
        lost = np.bincount(group, share * self.lost, M)
        bound = 0.5 * (total @ np.log(ca * cd - cb * cb) - weights @ log_det)
        self.weights, self.lost = total, lost
        self.means = np.stack([mx, my], -1)
        self.covariances = np.stack([ca, cb, cb, cd], -1).reshape(M, 2, 2)
        return float(bound)

    def _select(self, keep: np.ndarray) -> None:
        weights = self.weights[keep]
        self.weights = weights / weights.sum()
        self.means, self.covariances, self.lost = (
            self.means[keep],
            self.covariances[keep],
            self.lost[keep],
        )
