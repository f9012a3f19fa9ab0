r"""The error a frame's landmarks share: the Gaussian filters' correction for it.

The landmarks of a frame are matched under one rotation and scale error of the camera, which
distorts every window alike, so their residuals are not independent given the position: over
the benchmark flight's frames their errors average down more slowly than the independent
product of their densities says, and the Gaussian filters that take that product exactly are
overconfident. The filters
model the shared part as a bias :math:`b \sim \mathcal{N}(0, Q)` common to the frame's
landmarks: they measure :math:`u = h + b`, whose prior is the belief widened by :math:`Q`, and
return to :math:`h` through the joint Gaussian of :math:`(h, u)`. With the belief's moments
:math:`(\bar m, \bar P)` and :math:`G = \bar P (\bar P + Q)^{-1}`, each component
:math:`(m_u, P_u)` of the posterior over :math:`u` becomes

.. math:: m_h = \bar m + G (m_u - \bar m), \qquad
    P_h = \bar P - G \bar P + G P_u G^\top,

exact for a Gaussian belief. When the belief is much wider than :math:`Q`, as after each
frame's prediction, :math:`G \approx I` and the posterior is the landmarks' own widened by
:math:`Q`: the frame can pin :math:`h + b`, never :math:`h` beyond :math:`b`. With
:math:`Q = 0` it is the plain update.

References:
    | Estimation with Applications to Tracking and Navigation, Section 8.4: consider
    | parameters (Bar-Shalom, Li and Kirubarajan, 2001)
    | https://doi.org/10.1002/0471221279
"""

__all__ = ["frame_error_posterior"]

import numpy as np


def frame_error_posterior(
    prior_mean: np.ndarray,
    prior_covariance: np.ndarray,
    frame_covariance: np.ndarray,
    means: np.ndarray,
    covariances: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    r"""The posterior components over the position :math:`h` from those over :math:`u = h +
    b`.

    Arguments:
        prior_mean: The belief's mean before the frame :math:`(2,)`.
        prior_covariance: Its covariance :math:`(2, 2)`.
        frame_covariance: The shared error's covariance :math:`Q` :math:`(2, 2)`.
        means: The posterior components' means over :math:`u` :math:`(n, 2)`.
        covariances: Their covariances :math:`(n, 2, 2)`.

    Returns:
        The components' means and covariances over :math:`h`.
    """
    gain = prior_covariance @ np.linalg.inv(prior_covariance + frame_covariance)
    means = prior_mean + (means - prior_mean) @ gain.T
    covariances = prior_covariance - gain @ prior_covariance + gain @ covariances @ gain.T
    return means, 0.5 * (covariances + np.swapaxes(covariances, -1, -2))
