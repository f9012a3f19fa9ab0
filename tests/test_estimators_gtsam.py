"""GTSAM factors from an export's params: their costs, Jacobians and fixes, and bad input."""

import numpy as np
import pytest
from export_cases import exports
from frames import TRUTH, landmark_frame
from scipy.stats import multivariate_normal

from zoo.errors import InputError
from zoo.estimators import FixSearch, LandmarkLikelihood, frame_fix

gtsam = pytest.importorskip("gtsam", reason="the gtsam extra is not installed")

from zoo.estimators.gtsam import frame_factors, graph_fix, landmark_fix  # noqa: E402


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _values(position):
    values = gtsam.Values()
    values.insert(0, np.asarray(position, np.float64))
    return values


def _negative_log(model, condition, own_fix, positions, best_only):
    r"""-log p(a - h) at camera positions h from the params, in float64: of the mixture, or of
    its most likely component (the max-mixture's)."""
    params = {name: value[0] for name, value in model.params(condition[None]).items()}
    residual = own_fix - positions
    terms = [
        np.log(weight) + multivariate_normal(mean, covariance).logpdf(residual)
        for weight, mean, covariance in zip(
            params["weight"], params["mean"], params["covariance"], strict=True
        )
    ]
    if params["background"] > 0:
        volume = np.prod(model.upper.astype(np.float64) - model.lower.astype(np.float64))
        terms.append(np.full(len(positions), np.log(params["background"] / volume)))
    terms = np.stack(terms)
    return -(terms.max(0) if best_only else np.logaddexp.reduce(terms, 0))


@pytest.mark.parametrize("case", ["gaussian", "fixed-gaussian", "gmm"])
def test_a_factor_costs_the_negative_log_density_up_to_a_constant(built, case):
    model, conditions, positions, matches, particles = landmark_frame(built, case)
    factors = frame_factors(model, conditions, positions, matches)
    assert len(factors) == len(conditions)
    for index, factor in enumerate(factors):
        own_fix = positions[index] - matches[index]
        # Camera positions whose residuals lie inside the bounds [-4, 4].
        hypotheses = own_fix - np.random.default_rng(index).uniform(-3.5, 3.5, (25, 2))
        costs = np.array([factor.error(_values(h)) for h in hypotheses])
        assert (costs >= -1e-9).all()
        # A mixture's factor costs its most likely component; one Gaussian's, with or without
        # a background, the density itself, and log_prob agrees.
        mixture = case == "gmm"
        want = _negative_log(model, conditions[index], own_fix, hypotheses, best_only=mixture)
        np.testing.assert_allclose(costs - want, (costs - want)[0], atol=1e-6)
        if not mixture:
            eps = np.float32(own_fix - hypotheses)
            log_prob = model.log_prob(np.repeat(conditions[index : index + 1], len(eps), 0), eps)
            np.testing.assert_allclose(costs + log_prob, (costs + log_prob)[0], atol=2e-4)
            continue
        # The max-mixture is within log(N + 1) of the mixture.
        exact = _negative_log(model, conditions[index], own_fix, hypotheses, best_only=False)
        components = len(model.params(conditions[index : index + 1])["weight"][0]) + 1
        assert (exact <= want + 1e-9).all() and (want - exact <= np.log(components)).all()


def test_max_mixture_jacobians_are_the_derivatives_of_the_errors(built):
    model, conditions, positions, matches, particles = landmark_frame(built, "gmm")
    step = 1e-6
    for factor, h in zip(frame_factors(model, conditions, positions, matches), particles,
                         strict=False):  # fmt: skip
        jacobian, _ = factor.linearize(_values(h)).jacobian()
        numeric = np.stack(
            [
                (factor.unwhitenedError(_values(h + step * axis))
                 - factor.unwhitenedError(_values(h - step * axis))) / (2 * step)
                for axis in np.eye(2)
            ],
            axis=1,
        )  # fmt: skip
        np.testing.assert_allclose(jacobian, numeric, atol=1e-5)
        assert jacobian.shape == (3, 2)


def test_gaussian_factors_fix_at_the_precision_weighted_mean(built):
    model, conditions, positions, matches, _ = landmark_frame(built, "gaussian", landmarks=12)
    params = model.params(conditions)
    precision = np.linalg.inv(params["covariance"][:, 0].astype(np.float64))
    prior = positions - matches - params["mean"][:, 0]
    want = np.linalg.solve(precision.sum(0), np.einsum("lij,lj->i", precision, prior))
    fix = graph_fix(frame_factors(model, conditions, positions, matches), TRUTH + [3.0, -2.0])
    np.testing.assert_allclose(fix.position, want, atol=1e-6)
    assert fix.iterations >= 1


@pytest.mark.parametrize("case", ["fixed-gaussian", "gmm"])
def test_the_fix_minimises_the_factors_cost(built, case):
    # Outliers a few pixels off; for one Gaussian and a background the factors' cost is the
    # grid fix's negative log likelihood. The grid scores it in float32, whose rounding of its
    # 20 landmarks' log densities (about 1e-6 nats) is all it changes by within 1e-4 px of the
    # peak: the two fixes agree to a few times that, and to that rounding in log likelihood.
    model, conditions, positions, matches, _ = landmark_frame(built, case, landmarks=20, seed=2)
    matches = matches.copy()
    matches[:3] += [[2.5, -1.0], [-2.0, 2.0], [1.5, 2.5]]
    fix = landmark_fix(model, conditions, positions, matches)
    if case == "fixed-gaussian":
        frame = LandmarkLikelihood(model).frame(conditions, positions, matches)
        grid = frame_fix(frame, TRUTH, FixSearch(radius=4.0, step=0.5, refinements=8))
        np.testing.assert_allclose(fix.position, grid.position, atol=5e-4)
        assert frame(fix.position[None])[0] >= grid.log_likelihood - 1e-5
        return
    # The max-mixture's mode is not the mixture's. Its cost is a sum of piecewise quadratics,
    # with local minima where components take over: Levenberg-Marquardt ends in one of them.
    graph = gtsam.NonlinearFactorGraph()
    for factor in frame_factors(model, conditions, positions, matches):
        graph.add(factor)
    assert fix.error == pytest.approx(graph.error(_values(fix.position)))
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    around = fix.position + 1e-3 * np.stack([np.cos(angles), np.sin(angles)], -1)
    assert min(graph.error(_values(h)) for h in around) >= fix.error - 1e-9
    assert (
        graph_fix(frame_factors(model, conditions, positions, matches), fix.position).iterations
        == 0
    )


def test_bad_input_is_refused_in_one_line(built):
    _, exported = built
    model, conditions, positions, matches, _ = landmark_frame(built, "flow")
    with pytest.raises(InputError, match="the flow family has no params graph of Gaussians"):
        frame_factors(model, conditions, positions, matches)
    model, conditions, positions, matches, _ = landmark_frame(built, "sged-mixture")
    with pytest.raises(InputError, match="sged-mixture family has no params graph of Gauss"):
        frame_factors(model, conditions, positions, matches)
    model, conditions, positions, matches, _ = landmark_frame(built, "gmm")
    with pytest.raises(InputError, match=r"must have shape \(6, 2\) for the 6 conditions"):
        frame_factors(model, conditions, positions[:5], matches[:5])
    with pytest.raises(InputError, match=r"condition must have shape \(B, 1\)"):
        frame_factors(model, conditions[:, None], positions, matches)
    from zoo.runtime import DensityModel

    with pytest.raises(InputError, match="K = 1 residuals; GTSAM factors need 2"):
        frame_factors(DensityModel.load(exported["flow-k1"].folder), conditions, positions,
                      matches)  # fmt: skip
