"""The range of training conditions: streaming, the excess score, and the JSON round trip."""

import numpy as np
import pytest

from zoo.runtime.condition_range import IMAGE_FEATURES, MARGIN, ConditionRange, summary_features


@pytest.mark.parametrize("shape", [(3,), (6, 5)])
def test_the_range_of_batches_is_the_range_of_all_rows(shape):
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 3.0, (500, *shape)).astype(np.float32)
    image = len(shape) == 2
    batched = ConditionRange.from_batches(np.array_split(x, 7), image)
    whole = summary_features(x, image)
    np.testing.assert_allclose(batched.lower, whole.min(0))
    np.testing.assert_allclose(batched.upper, whole.max(0))
    np.testing.assert_allclose(batched.std, whole.std(0), rtol=1e-9)
    assert batched.rows == 500
    assert ConditionRange.from_json(batched.to_json()) == batched
    assert batched.names == (IMAGE_FEATURES if image else ("x0", "x1", "x2"))
    # Every training condition is inside.
    assert (batched.excess(x) == 0).all()
    with pytest.raises(ValueError, match="no conditions"):
        ConditionRange.from_batches([x[:0]], image)


def test_image_features_are_each_images_mean_std_min_and_max():
    x = np.random.default_rng(1).random((4, 7, 3)).astype(np.float32)
    want = np.stack([x.mean((1, 2)), x.std((1, 2)), x.min((1, 2)), x.max((1, 2))], 1)
    np.testing.assert_allclose(summary_features(x, image=True), want, rtol=1e-5, atol=1e-7)


def test_the_excess_is_in_training_deviations_beyond_the_range():
    x = np.random.default_rng(2).uniform(0, 1, (1000, 2))
    x[:, 1] = 5.0  # a feature that never varies: scaled by its size
    limits = ConditionRange.from_batches([x], image=False)
    width = limits.upper[0] - limits.lower[0]
    probes = np.array([[0.5, 5.0], [1.5, 5.0], [-1.0, 5.0], [0.5, 10.0], [1e30, 5.0]])
    excess = limits.excess(probes)
    np.testing.assert_allclose(
        excess[:4], [0, (1.5 - limits.upper[0]) / width, (limits.lower[0] + 1.0) / width, 1.0]
    )
    assert excess[4] > 1e29 and excess[1] > MARGIN


def test_an_image_of_another_scale_is_far_outside():
    rng = np.random.default_rng(3)
    surfaces = np.tanh(rng.normal(0, 1, (3000, 9, 9))).astype(np.float32)
    limits = ConditionRange.from_batches([surfaces[:2000]], image=True)
    # Held-out images of the same kind: at most a few pass the extremes, none by much.
    excess = limits.excess(surfaces[2000:])
    assert (excess > 0).mean() < 0.02 and (excess <= MARGIN).all()
    assert (limits.excess(surfaces[2000:] * 255) > 100).all()
    with np.errstate(invalid="ignore"):  # inf - inf in the variance
        assert np.isinf(limits.excess(np.full((1, 9, 9), np.inf, np.float32))).all()
