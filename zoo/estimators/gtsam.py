r"""GTSAM factors of a frame's landmark matches from an export's ``params`` graph, and a
per-frame fix by Levenberg–Marquardt on them.

Under camera position :math:`h` (a ``Point2``) landmark :math:`l` has the residual
:math:`\epsilon_l(h) = a_l - h`, where :math:`a_l = m_l - z_l` is the landmark's own fix
(:mod:`~zoo.estimators.likelihood`), and the learned density gives it weights :math:`w_n`,
means :math:`\mu_n` and covariances :math:`\Sigma_n` (a background weight :math:`b` for a
uniform over the residual bounds, of volume :math:`V`). What the density is decides the factor:

- one Gaussian: a ``PriorFactorPoint2`` at :math:`a_l - \mu` with noise :math:`\Sigma`;
- one Gaussian and a background (the fixed Gaussian + background of current TRN practice):
  the same prior with a robust noise model whose loss of the whitened distance :math:`r` is

  .. math:: \rho(r) = -\log(\alpha e^{-r^2/2} + \beta) + \log(\alpha + \beta),
      \quad \alpha = \frac{1 - b}{2\pi \sqrt{|\Sigma|}}, \quad \beta = \frac{b}{V},

  the negative log density up to the constant that makes it zero at the mode;
- a mixture: a max-mixture factor (Olson & Agarwal, 2012), the whitened error of the most
  likely component :math:`n^*` with :math:`\sqrt{2 (c_{n^*} - \min_n c_n)}` appended, where
  :math:`c_n = -\log w_n + \tfrac12 \log |2 \pi \Sigma_n|` (:math:`c = -\log(b / V)` for the
  background, whose whitened error is empty). Half its squared norm is
  :math:`-\log \max_n w_n f_n(\epsilon)` up to a constant, and its Jacobian is analytic.

The uniform is taken as unbounded: GTSAM's robust loss sees only the whitened distance, not
whether the residual is inside the bounds. Exact hybrid solving (``HybridNonlinearFactor``)
grows as :math:`2^L` with one discrete mode per landmark; a max-mixture costs one factor each.

References:
    | Inference on networks of mixtures for robust robot mapping (Olson & Agarwal, RSS 2012)
    | https://doi.org/10.15607/RSS.2012.VIII.040

    | Factor Graphs for Robot Perception (Dellaert & Kaess, 2017)
    | https://doi.org/10.1561/2300000043
"""

__all__ = [
    "GraphFix",
    "check_model",
    "frame_factors",
    "graph_fix",
    "landmark_fix",
    "max_mixture_factors",
    "robust_noise",
]

import math
from dataclasses import dataclass

import numpy as np

from zoo.errors import InputError, MissingExtra
from zoo.runtime import DensityModel

try:
    import gtsam
except ImportError:
    raise MissingExtra(__name__, "GTSAM", "gtsam") from None

K = 2
r"""The camera position and the residuals are two-dimensional."""

LOG_2PI = math.log(2.0 * math.pi)


def _whitening(lower: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    r"""The whitening matrices :math:`\operatorname{diag}(d)^{-1/2} L^{-1}` :math:`(..., K, K)`
    of :math:`\Sigma = L \operatorname{diag}(d) L^\top`: the whitened error's squared norm is
    the Mahalanobis distance."""
    return np.linalg.inv(lower) / np.sqrt(diagonal)[..., :, None]


def robust_noise(
    covariance: np.ndarray, weight: float, background: float, volume: float
) -> "gtsam.noiseModel.Robust":
    r"""The robust noise model of :math:`(1 - b) \, \mathcal{N}(0, \Sigma) + b \, U`, whose
    loss is :math:`-\log` of that density up to the constant that makes it zero at the mode.

    Arguments:
        covariance: :math:`\Sigma` :math:`(K, K)`.
        weight: The Gaussian's weight :math:`1 - b`.
        background: The uniform's weight :math:`b > 0`.
        volume: The volume :math:`V` of the residual bounds.
    """
    log_alpha = math.log(weight) - LOG_2PI - 0.5 * math.log(np.linalg.det(covariance))
    log_beta = math.log(background) - math.log(volume)
    at_mode = float(np.logaddexp(log_alpha, log_beta))
    log_odds = log_beta - log_alpha

    def loss(distance: float) -> float:
        return at_mode - float(np.logaddexp(log_alpha - 0.5 * distance * distance, log_beta))

    def reweight(distance: float) -> float:
        # loss'(r) / r: the Gaussian's responsibility at r, written so that exp cannot overflow.
        exponent = log_odds + 0.5 * distance * distance
        return 1.0 / (1.0 + math.exp(exponent)) if exponent < 700.0 else 0.0

    estimator = gtsam.noiseModel.mEstimator.Custom(
        reweight, loss, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Block, "gauss+uniform"
    )
    return gtsam.noiseModel.Robust.Create(
        estimator, gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, np.float64))
    )


def max_mixture_factors(
    key: int,
    own_fixes: np.ndarray,
    weight: np.ndarray,
    mean: np.ndarray,
    lower: np.ndarray,
    diagonal: np.ndarray,
    background: np.ndarray,
    volume: float,
) -> list["gtsam.CustomFactor"]:
    r"""The max-mixture factors of :math:`L` landmarks on the camera position ``key``, each
    landmark's components prepared together.

    Arguments:
        key: The ``Point2`` variable :math:`h`.
        own_fixes: The landmarks' own fixes :math:`a_l = m_l - z_l` :math:`(L, K)`.
        weight: The components' weights :math:`(L, N)`; one of zero weight is never chosen.
        mean: Their means :math:`(L, N, K)`.
        lower: Their unit lower-triangular factors :math:`L` :math:`(L, N, K, K)`.
        diagonal: Their diagonals :math:`d` :math:`(L, N, K)`.
        background: The uniform's weight :math:`b` :math:`(L,)`, 0 for none.
        volume: The volume :math:`V` of the residual bounds.
    """
    weight, background = np.asarray(weight, np.float64), np.asarray(background, np.float64)
    diagonal = np.asarray(diagonal, np.float64)
    whitening = _whitening(np.asarray(lower, np.float64), diagonal)
    with np.errstate(divide="ignore"):
        constant = -np.log(weight) + 0.5 * (K * LOG_2PI + np.log(diagonal).sum(-1))
        uniform = np.log(volume) - np.log(background)
    floor = np.minimum(constant.min(-1), uniform)
    extra = np.sqrt(2.0 * (constant - floor[:, None]))
    uniform_error = np.zeros((len(weight), K + 1))
    uniform_error[:, K] = np.sqrt(2.0 * (uniform - floor))
    # The whitened errors are W_n (a - h - mu_n) = offset_n - W_n h.
    centred = np.asarray(own_fixes, np.float64)[:, None] - np.asarray(mean, np.float64)
    offset = np.einsum("lnij,lnj->lni", whitening, centred)
    jacobians = np.concatenate([-whitening, np.zeros((*weight.shape, 1, K))], axis=2)
    return [
        _max_mixture(key, *terms)
        for terms in zip(
            whitening, offset, constant, extra, jacobians, uniform, uniform_error, strict=True
        )
    ]


def _max_mixture(
    key: int,
    whitening: np.ndarray,
    offset: np.ndarray,
    constant: np.ndarray,
    extra: np.ndarray,
    jacobians: np.ndarray,
    uniform: float,
    uniform_error: np.ndarray,
) -> "gtsam.CustomFactor":
    r"""One landmark's max-mixture factor from its prepared components."""
    uniform_jacobian = np.zeros((K + 1, K))

    def error(this: "gtsam.CustomFactor", values: "gtsam.Values", H: list | None) -> np.ndarray:
        whitened = offset - whitening @ values.atPoint2(this.keys()[0])
        costs = 0.5 * (whitened * whitened).sum(-1) + constant
        best = int(costs.argmin())
        if costs[best] > uniform:
            if H is not None:
                H[0] = uniform_jacobian
            return uniform_error
        if H is not None:
            H[0] = jacobians[best]
        out = np.empty(K + 1)
        out[:K], out[K] = whitened[best], extra[best]
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(K + 1), [key], error)


def frame_factors(
    model: DensityModel,
    conditions: np.ndarray,
    landmarks: np.ndarray,
    matches: np.ndarray,
    key: int = 0,
) -> list["gtsam.NonlinearFactor"]:
    r"""A factor per landmark match on the camera position ``key``, from one ``params`` call.

    Arguments:
        model: An exported :math:`K = 2` density with a ``params`` graph of Gaussians
            (gaussian, gmm, fixed-gaussian).
        conditions: The matches' surfaces :math:`(L, *C)`.
        landmarks: Map positions :math:`m_l` :math:`(L, 2)`.
        matches: Matched image locations :math:`z_l` :math:`(L, 2)`.
        key: The ``Point2`` variable of the camera position.

    Raises:
        InputError: The model is not a density of two-dimensional residuals, has no
            ``params`` graph of Gaussians, or the arrays do not fit.
    """
    check_model(model)
    landmarks = np.asarray(landmarks, np.float64)
    matches = np.asarray(matches, np.float64)
    if landmarks.shape != (len(conditions), K) or matches.shape != landmarks.shape:
        raise InputError(
            f"landmarks and matches must have shape ({len(conditions)}, 2) for the "
            f"{len(conditions)} conditions, got {landmarks.shape} and {matches.shape}"
        )
    params = model.params(conditions)
    volume = float(np.prod(model.upper.astype(np.float64) - model.lower.astype(np.float64)))
    own_fixes = landmarks - matches
    if params["weight"].shape[1] > 1:
        return max_mixture_factors(
            key, own_fixes, params["weight"], params["mean"], params["lower"],
            params["diagonal"], params["background"], volume,
        )  # fmt: skip
    factors = []
    for own_fix, weight, background, mean, covariance in zip(
        own_fixes, params["weight"][:, 0], params["background"], params["mean"][:, 0],
        params["covariance"][:, 0], strict=True,
    ):  # fmt: skip
        covariance = covariance.astype(np.float64)
        if background > 0:
            noise = robust_noise(covariance, float(weight), float(background), volume)
        else:
            noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
        factors.append(gtsam.PriorFactorPoint2(key, own_fix - mean, noise))
    return factors


def check_model(model: DensityModel) -> None:
    r"""Checks that GTSAM factors can be made from the model.

    Raises:
        InputError: Its residuals are not two-dimensional, or it has no ``params`` graph of
            Gaussians.
    """
    if model.K != K:
        raise InputError(f"{model.model_id} models K = {model.K} residuals; GTSAM factors need 2")
    outputs = model.manifest["graphs"].get("params", {}).get("outputs", [])
    if "covariance" not in {output["name"] for output in outputs}:
        raise InputError(
            f"the {model.family} family has no params graph of Gaussians for GTSAM factors; "
            "use a gaussian, gmm or fixed-gaussian export"
        )


@dataclass(frozen=True)
class GraphFix:
    r"""A per-frame fix by Levenberg–Marquardt: the position, the graph's final error (half
    the squared whitened norm, relative to each factor's best) and the iterations it took."""

    position: np.ndarray
    error: float
    iterations: int


def graph_fix(
    factors: list["gtsam.NonlinearFactor"], initial: np.ndarray, key: int = 0
) -> GraphFix:
    r"""The camera position that Levenberg–Marquardt reaches on a frame's factors.

    A local optimiser: from ``initial`` it finds the mode of the basin it starts in. The
    median of the landmarks' own fixes :math:`m_l - z_l` starts it in the inliers' basin
    while more than half the matches are inliers.

    Arguments:
        factors: The frame's factors (:func:`frame_factors`).
        initial: The starting position :math:`(2,)`.
        key: Their ``Point2`` variable.
    """
    graph = gtsam.NonlinearFactorGraph()
    for factor in factors:
        graph.add(factor)
    values = gtsam.Values()
    values.insert(key, np.asarray(initial, np.float64))
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
    result = optimizer.optimize()
    return GraphFix(np.array(result.atPoint2(key)), graph.error(result), optimizer.iterations())


def landmark_fix(
    model: DensityModel, conditions: np.ndarray, landmarks: np.ndarray, matches: np.ndarray
) -> GraphFix:
    r"""A frame's fix by Levenberg–Marquardt on its :func:`frame_factors`, started at the
    coordinate-wise median of the landmarks' own fixes :math:`m_l - z_l`: the inliers agree on
    their own fix to a fraction of a pixel, so while they are more than half the matches the
    median lies among them, in the basin of the mode they make.

    Arguments:
        model: An exported density with a ``params`` graph of Gaussians.
        conditions: The matches' surfaces :math:`(L, *C)`, :math:`L \geq 1`.
        landmarks: Map positions :math:`(L, 2)`.
        matches: Matched image locations :math:`(L, 2)`.
    """
    factors = frame_factors(model, conditions, landmarks, matches)
    start = np.median(np.asarray(landmarks, np.float64) - np.asarray(matches, np.float64), 0)
    return graph_fix(factors, start)
