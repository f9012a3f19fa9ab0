"""The Gaussian-sum filter and the robust Kalman filter: exact where they should be, bounded
where they reduce, and one line for each bad input."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

import zoo.estimators.gaussian_sum as gaussian_sum
from zoo.errors import InputError
from zoo.estimators.ekf import RobustKalmanFilter
from zoo.estimators.frame_error import frame_error_posterior
from zoo.estimators.gaussian_sum import GaussianSumFilter, moments
from zoo.estimators.landmark_mixtures import LandmarkMixtures, check_params, landmark_mixtures

BOUND = 16.0


def _covariances(rng, n, scale=1.0):
    a = rng.normal(0, scale, (n, 2, 2))
    return a @ np.swapaxes(a, 1, 2) + 0.05 * np.eye(2)


def _mixtures(rng, landmarks, components, background=0.0, spread=1.0):
    r"""Landmark mixtures in the position about the origin, the residual bounds ±16."""
    weight = rng.dirichlet(np.ones(components), landmarks) * (1 - background)
    anchor = rng.normal(0, 0.3, (landmarks, 2))
    return LandmarkMixtures(
        weight=weight,
        mean=anchor[:, None] + rng.normal(0, spread, (landmarks, components, 2)),
        covariance=_covariances(rng, landmarks * components, 0.5).reshape(
            landmarks, components, 2, 2
        ),
        background=np.full(landmarks, background),
        volume=(2 * BOUND) ** 2,
        box_lower=anchor - BOUND,
        box_upper=anchor + BOUND,
    )


def _kalman(mean, covariance, y, R):
    S = covariance + R
    gain = covariance @ np.linalg.inv(S)
    return mean + gain @ (y - mean), covariance - gain @ covariance


def _grid(half=4.0, n=401):
    axis = np.linspace(-half, half, n)
    points = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    return points, (axis[1] - axis[0]) ** 2


def _density(weights, means, covariances, points):
    return sum(
        w * multivariate_normal(m, c).pdf(points)
        for w, m, c in zip(weights, means, covariances, strict=True)
    )


@pytest.mark.parametrize("cap", [1, 8])
def test_single_gaussian_measurements_are_the_kalman_filter(cap):
    rng = np.random.default_rng(0)
    mixtures = _mixtures(rng, landmarks=5, components=1)
    gsf = GaussianSumFilter.from_gaussian(np.array([0.5, -0.2]), np.eye(2) * 2.0, components=cap)
    ekf = RobustKalmanFilter(np.array([0.5, -0.2]), np.eye(2) * 2.0)
    mean, covariance = np.array([0.5, -0.2]), np.eye(2) * 2.0
    for _ in range(3):
        for filter in (gsf, ekf):
            filter.predict(np.array([0.1, 0.2]), np.eye(2) * 0.3)
        mean, covariance = mean + [0.1, 0.2], covariance + np.eye(2) * 0.3
        gsf.update(mixtures)
        betas = ekf.update(mixtures)
        for landmark in range(5):
            y, R = mixtures.mean[landmark, 0], mixtures.covariance[landmark, 0]
            mean, covariance = _kalman(mean, covariance, y, R)
        for filter in (gsf, ekf):
            np.testing.assert_allclose(filter.mean, mean, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(filter.covariance, covariance, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(betas, 1.0)


def test_unreduced_mixtures_are_the_exact_product(monkeypatch):
    monkeypatch.setattr(gaussian_sum, "PRUNE", 0.0)
    rng = np.random.default_rng(1)
    mixtures = _mixtures(rng, landmarks=3, components=3, background=0.2, spread=0.6)
    prior_mean, prior_covariance = np.array([0.2, -0.1]), np.eye(2) * 0.8
    gsf = GaussianSumFilter.from_gaussian(prior_mean, prior_covariance, components=10**4)
    log_likelihood, cost = gsf.update(mixtures)
    assert len(gsf.weights) == 4**3 and cost == 0.0
    points, cell = _grid()
    exact = multivariate_normal(prior_mean, prior_covariance).pdf(points)
    for landmark in range(3):
        inside = np.all(
            (points >= mixtures.box_lower[landmark]) & (points <= mixtures.box_upper[landmark]),
            axis=1,
        )
        exact = exact * (
            _density(
                mixtures.weight[landmark],
                mixtures.mean[landmark],
                mixtures.covariance[landmark],
                points,
            )
            + inside * mixtures.background[landmark] / mixtures.volume
        )
    evidence = exact.sum() * cell
    assert np.log(evidence) == pytest.approx(log_likelihood, abs=1e-6)
    posterior = _density(gsf.weights, gsf.means, gsf.covariances, points)
    np.testing.assert_allclose(posterior, exact / evidence, atol=1e-8 * posterior.max())
    mean = (points * exact[:, None]).sum(0) * cell / evidence
    np.testing.assert_allclose(gsf.mean, mean, atol=1e-7)


def test_the_reduction_keeps_the_moments_and_its_error_is_bounded():
    rng = np.random.default_rng(2)
    n = 24
    weights = rng.dirichlet(np.ones(n))
    means, covariances = rng.normal(0, 0.8, (n, 2)), _covariances(rng, n, 0.4)
    gsf = GaussianSumFilter(weights.copy(), means.copy(), covariances.copy(), components=3)
    bound = gsf.reduce()
    assert len(gsf.weights) == 3 and gsf.weights.sum() == pytest.approx(1.0)
    # Nothing of weight 1e-4 or less: the reduction merged, it dropped nothing.
    before = moments(weights, means, covariances)
    np.testing.assert_allclose(gsf.mean, before[0], atol=1e-12)
    np.testing.assert_allclose(gsf.covariance, before[1], atol=1e-12)
    points, cell = _grid(half=7.0, n=561)
    p = _density(weights, means, covariances, points)
    q = _density(gsf.weights, gsf.means, gsf.covariances, points)
    kl = float(np.sum(p * np.log(p / q)) * cell)
    assert 0 < kl <= bound


def test_pruning_moves_the_belief_by_at_most_its_threshold_in_total_variation():
    rng = np.random.default_rng(3)
    weights = np.array([0.6, 0.39994, 3e-5, 3e-5])
    means, covariances = rng.normal(0, 1, (4, 2)), _covariances(rng, 4)
    gsf = GaussianSumFilter(weights.copy(), means.copy(), covariances.copy(), components=8)
    assert gsf.reduce() == 0.0 and len(gsf.weights) == 2
    points, cell = _grid(half=8.0, n=401)
    p = _density(weights, means, covariances, points)
    q = _density(gsf.weights, gsf.means, gsf.covariances, points)
    assert 0.5 * np.abs(p - q).sum() * cell <= gaussian_sum.PRUNE


def test_with_one_component_the_gaussian_sum_is_the_robust_kalman_filter():
    rng = np.random.default_rng(4)
    mixtures = _mixtures(rng, landmarks=6, components=1, background=0.3, spread=1.5)
    gsf = GaussianSumFilter.from_gaussian(np.zeros(2), np.eye(2), components=1)
    ekf = RobustKalmanFilter(np.zeros(2), np.eye(2))
    gsf.update(mixtures)
    betas = ekf.update(mixtures)
    # Inliers, outliers and matches in between, none so sure that the filter prunes it.
    assert ((betas > 0.02) & (betas < 0.98)).sum() >= 2
    np.testing.assert_allclose(gsf.mean, ekf.mean, atol=1e-12)
    np.testing.assert_allclose(gsf.covariance, ekf.covariance, atol=1e-12)


def test_a_false_match_far_from_the_belief_barely_moves_the_kalman_filter():
    mixtures = LandmarkMixtures(
        weight=np.array([[0.9]]),
        mean=np.array([[[9.0, -9.0]]]),
        covariance=np.eye(2)[None, None] * 0.1,
        background=np.array([0.1]),
        volume=(2 * BOUND) ** 2,
        box_lower=np.full((1, 2), -BOUND),
        box_upper=np.full((1, 2), BOUND),
    )
    ekf = RobustKalmanFilter(np.zeros(2), np.eye(2))
    (beta,) = ekf.update(mixtures)
    assert beta < 1e-6 and np.abs(ekf.mean).max() < 1e-5


def test_the_lost_track_hypothesis_takes_the_mass_when_the_matches_disagree_with_the_belief():
    mixtures = LandmarkMixtures(
        weight=np.full((4, 1), 0.99),
        mean=np.tile([6.0, 6.0], (4, 1, 1)),
        covariance=np.tile(np.eye(2) * 0.05, (4, 1, 1, 1)),
        background=np.full(4, 0.01),
        volume=(2 * BOUND) ** 2,
        box_lower=np.full((4, 2), -BOUND),
        box_upper=np.full((4, 2), BOUND),
    )
    gsf = GaussianSumFilter.from_gaussian(np.zeros(2), np.eye(2) * 0.1, components=4)
    gsf.add(1e-3, np.zeros(2), np.eye(2) * 32**2 / 12)
    gsf.update(mixtures)
    assert gsf.lost_mass > 0.99
    np.testing.assert_allclose(gsf.mean, [6.0, 6.0], atol=0.05)


class _Params:
    r"""A stand-in for an export's ``params``: what a corrupted or a flow export gives."""

    def __init__(self, covariance, graphs=("params",)):
        self.covariance, self.graphs = covariance, graphs
        self.model_id, self.family, self.folder = "stub.trn", "flow", "export/stub.trn"
        self.lower, self.upper = np.full(2, -BOUND), np.full(2, BOUND)

    def params(self, conditions):
        return {
            "weight": np.ones((len(conditions), 1), np.float32),
            "mean": np.zeros((len(conditions), 1, 2), np.float32),
            "covariance": np.broadcast_to(self.covariance, (len(conditions), 1, 2, 2)),
            "background": np.zeros(len(conditions), np.float32),
        }


def test_bad_input_is_refused_in_one_line():
    with pytest.raises(InputError, match="needs a component cap of at least 1, got 0"):
        GaussianSumFilter.from_gaussian(np.zeros(2), np.eye(2), components=0)
    with pytest.raises(InputError, match="has no params graph: the Gaussian-sum filter and the"):
        check_params(_Params(np.eye(2), graphs=("log_prob",)))
    surfaces, points = np.zeros((3, 5, 5), np.float32), np.zeros((3, 2))
    for covariance in (np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[1.0, 0.5], [0.0, 1.0]])):
        with pytest.raises(InputError, match="not symmetric positive definite: a corrupted"):
            landmark_mixtures(_Params(covariance), surfaces, points, points)
    with pytest.raises(InputError, match="not symmetric positive definite"):
        landmark_mixtures(_Params(np.full((2, 2), np.nan)), surfaces, points, points)


@pytest.mark.parametrize(
    "make_filter",
    [
        lambda m, P: GaussianSumFilter.from_gaussian(m, P, 8),
        lambda m, P: RobustKalmanFilter(m, P),
    ],
    ids=["gsf", "ekf"],
)
def test_the_shared_error_update_is_the_kalman_filter_of_position_and_bias(make_filter):
    # The position h and the frame's shared bias b as one 4-D state, measured by y = h + b + v:
    # its Kalman update's marginal of h is what the filters get by measuring u = h + b.
    rng = np.random.default_rng(5)
    m, P, Q = rng.normal(0, 1, 2), *_covariances(rng, 2)
    y, R = rng.normal(0, 1, (3, 2)), _covariances(rng, 3, 0.3)
    joint_mean, joint = np.concatenate([m, np.zeros(2)]), np.zeros((4, 4))
    joint[:2, :2], joint[2:, 2:] = P, Q
    H = np.hstack([np.eye(2), np.eye(2)])
    for yk, Rk in zip(y, R, strict=True):
        S = H @ joint @ H.T + Rk
        gain = joint @ H.T @ np.linalg.inv(S)
        joint_mean = joint_mean + gain @ (yk - H @ joint_mean)
        joint = joint - gain @ S @ gain.T
    frame = LandmarkMixtures(
        weight=np.ones((3, 1)),
        mean=y[:, None],
        covariance=R[:, None],
        background=np.zeros(3),
        volume=(2 * BOUND) ** 2,
        box_lower=y - BOUND,
        box_upper=y + BOUND,
    )
    belief = make_filter(m, P)
    belief.update(frame, Q)
    np.testing.assert_allclose(belief.mean, joint_mean[:2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(belief.covariance, joint[:2, :2], rtol=1e-9, atol=1e-12)


def test_without_a_shared_error_its_posterior_is_the_update_itself():
    rng = np.random.default_rng(6)
    m, P = rng.normal(0, 1, 2), _covariances(rng, 1)[0]
    u_mean, u_covariance = rng.normal(0, 1, 2), _covariances(rng, 1, 0.3)
    means, covariances = frame_error_posterior(m, P, np.zeros((2, 2)), u_mean[None], u_covariance)
    np.testing.assert_allclose(means[0], u_mean, rtol=1e-12)
    np.testing.assert_allclose(covariances[0], u_covariance[0], rtol=1e-12)
