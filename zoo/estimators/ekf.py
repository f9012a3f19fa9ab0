r"""The Kalman filter TRN systems run: one Gaussian belief, each match a Gaussian measurement
robustified against false matches by the background's posterior weight.

A landmark's density (:class:`~zoo.estimators.landmark_mixtures.LandmarkMixtures`) is collapsed
to one Gaussian :math:`\mathcal{N}(h; y, R)`, the moments of its Gaussian components (exact for
the gaussian and fixed-gaussian families), beside its uniform background, whose density
:math:`c` is :math:`w_{bg} / V` times the belief's mass in its box. With the innovation
:math:`\nu = y - m`, :math:`S = P + R` and gain :math:`K = P S^{-1}`, the probability that
the match is an inlier is

.. math:: \beta = \frac{(1 - w_{bg}) \, \mathcal{N}(\nu; 0, S)}
    {(1 - w_{bg}) \, \mathcal{N}(\nu; 0, S) + c}

and the update is the probabilistic data association filter's for one measurement,
:math:`m \leftarrow m + \beta K \nu`, :math:`P \leftarrow P - \beta K S K^\top + \beta (1 -
\beta) K \nu \nu^\top K^\top`: the moment-matched posterior of the inlier and outlier
hypotheses, which a false match far from the prediction leaves almost untouched (the soft form
of innovation gating). The measurement is linear in the position, so the extended Kalman
filter is the Kalman filter here. Without a background, :math:`\beta = 1`: the Kalman update.

References:
    | Tracking in a cluttered environment with probabilistic data association
    | (Bar-Shalom and Tse, 1975) https://doi.org/10.1016/0005-1098(75)90021-7
"""

__all__ = ["RobustKalmanFilter"]

import numpy as np

from zoo.estimators.frame_error import frame_error_posterior
from zoo.estimators.gaussian_sum import moments
from zoo.estimators.landmark_mixtures import LandmarkMixtures


class RobustKalmanFilter:
    r"""A Kalman filter over the 2-D camera position with the background-weighted update.

    Arguments:
        mean: The belief's mean :math:`(2,)`.
        covariance: Its covariance :math:`(2, 2)`.
    """

    def __init__(self, mean: np.ndarray, covariance: np.ndarray) -> None:
        self.mean = np.asarray(mean, np.float64).copy()
        self.covariance = np.asarray(covariance, np.float64).copy()

    def predict(self, delta: np.ndarray, covariance: np.ndarray) -> None:
        r"""Moves the belief by the odometry ``delta`` and adds the process noise."""
        self.mean = self.mean + delta
        self.covariance = self.covariance + covariance

    def update(
        self, mixtures: LandmarkMixtures, frame_covariance: np.ndarray | None = None
    ) -> np.ndarray:
        r"""Updates the belief with each landmark of a frame in turn.

        Arguments:
            mixtures: The frame's landmark densities.
            frame_covariance: The covariance :math:`Q` :math:`(2, 2)` of the error the
                frame's landmarks share (:mod:`zoo.estimators.frame_error`); None for
                independent landmarks.

        Returns:
            Each landmark's inlier probability :math:`\beta` :math:`(L,)`.
        """
        if frame_covariance is None:
            return self._landmarks(mixtures)
        prior_mean, prior_covariance = self.mean, self.covariance
        self.covariance = self.covariance + frame_covariance
        betas = self._landmarks(mixtures)
        means, covariances = frame_error_posterior(
            prior_mean, prior_covariance, frame_covariance, self.mean[None], self.covariance[None]
        )
        self.mean, self.covariance = means[0], covariances[0]
        return betas

    def _landmarks(self, mixtures: LandmarkMixtures) -> np.ndarray:
        betas = np.ones(len(mixtures))
        for landmark in range(len(mixtures)):
            weight = mixtures.weight[landmark]
            inlier = weight.sum()
            if inlier <= 0:
                betas[landmark] = 0.0
                continue
            y, R = moments(weight / inlier, mixtures.mean[landmark], mixtures.covariance[landmark])
            S = self.covariance + R
            innovation = y - self.mean
            S_inverse = np.linalg.inv(S)
            gain = self.covariance @ S_inverse
            density = np.exp(-0.5 * innovation @ S_inverse @ innovation) / (
                2 * np.pi * np.sqrt(np.linalg.det(S))
            )
            clutter = mixtures.background_density(
                landmark, self.mean[None], self.covariance[None]
            )[0]
            beta = inlier * density / (inlier * density + clutter) if density > 0 else 0.0
            shift = gain @ innovation
            self.mean = self.mean + beta * shift
            spread = beta * (1 - beta) * np.outer(shift, shift)
            self.covariance = self.covariance - beta * gain @ S @ gain.T + spread
            betas[landmark] = beta
        return betas
