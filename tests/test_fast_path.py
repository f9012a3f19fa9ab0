"""The runtime's fast path: bound calls equal the checked path bit for bit, keep every check of
bad input, and give serial results under threads; the conservative range test."""

import functools
import threading
import warnings

import numpy as np
import pytest
from export_cases import CASES, exports

from zoo.data import Dataset
from zoo.errors import InputError
from zoo.runtime import DensityModel, OutOfRangeError, OutOfRangeWarning
from zoo.runtime.condition_range import MARGIN, ConditionRange

CASES_K = {"k1": 1, "k2": 2, "image": 2}
GRAPH_CALLS = {
    "log_prob": lambda m, x, eps, features: m.log_prob(x, eps),
    "grid_log_prob": lambda m, x, eps, features: m.grid_log_prob(x, eps[:3]),
    "set_log_prob": lambda m, x, eps, features: m.set_log_prob(x, np.stack([eps] * 4, 1)),
    "encode": lambda m, x, eps, features: m.encode(x),
    "encoded_set_log_prob": lambda m, x, eps, features: m.encoded_set_log_prob(
        features, np.stack([eps] * 4, 1)
    ),
    "params": lambda m, x, eps, features: list(m.params(x).values()),
    "bin_probs": lambda m, x, eps, features: m.bin_probs(x),
}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


@functools.cache
def _conditions(folder):
    return Dataset.open(folder).split("test").load()["condition"]


def _inputs(built, case, rng, rows=1):
    r"""Held-out conditions of the case's dataset, inside its training range, and residuals."""
    conditions = _conditions(built[0][CASES[case][0]])
    x = conditions[rng.choice(len(conditions), rows, replace=False)]
    eps = rng.uniform(-1, 1, (rows, CASES_K[CASES[case][0]]))
    return x, eps.astype(np.float32)


def _checked_only(model):
    r"""Makes any call that takes the checked path fail, so that a call that still succeeds
    went through a bound call."""

    def refuse(graph, feed):
        raise AssertionError(f"{graph} took the checked path")

    model._run = refuse


def _as_list(value):
    return value if isinstance(value, list) else [value]


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("rows", [1, 5])
def test_bound_calls_equal_the_checked_path_bit_for_bit(built, case, rows):
    _, exported = built
    folder = exported[case].folder
    fast, checked = DensityModel.load(folder), DensityModel.load(folder)
    rng = np.random.default_rng(rows)
    graphs = [graph for graph in GRAPH_CALLS if graph in fast.graphs]
    assert "log_prob" in graphs and "encoded_set_log_prob" in graphs
    x, eps = _inputs(built, case, rng, rows)
    features = fast.encode(x)
    for graph in graphs:
        GRAPH_CALLS[graph](fast, x, eps, features)  # binds these shapes
    _checked_only(fast)
    for _ in range(3):
        x, eps = _inputs(built, case, rng, rows)
        features = checked.encode(x)
        for graph in graphs:
            got = _as_list(GRAPH_CALLS[graph](fast, x, eps, features))
            # A fresh model for each reference: its first call of a shape is the checked one.
            want = _as_list(GRAPH_CALLS[graph](DensityModel.load(folder), x, eps, features))
            for g, w in zip(got, want, strict=True):
                assert g.dtype == w.dtype and g.tobytes() == w.tobytes(), graph


def test_results_are_copies_the_next_call_does_not_overwrite(built):
    model = DensityModel.load(built[1]["gmm"].folder)
    x, eps = _inputs(built, "gmm", np.random.default_rng(0))
    first = model.log_prob(x, eps)
    second = model.log_prob(x, eps)
    kept = second.copy()
    model.log_prob(x, eps + 0.5)
    assert second.tobytes() == kept.tobytes() == first.tobytes()


@pytest.mark.parametrize("case", ["gmm", "gmm-image", "flow"])
def test_bad_input_on_the_fast_path_gets_the_checked_paths_error(built, case):
    model = DensityModel.load(built[1][case].folder, out_of_range="raise")
    x, eps = _inputs(built, case, np.random.default_rng(1))
    want = model.log_prob(x, eps)
    model.log_prob(x, eps)  # bound now
    for position in (0, x.size - 1):
        bad = x.copy()
        bad.reshape(-1)[position] = np.nan
        with pytest.raises(InputError, match="condition holds NaN or infinite values"):
            model.log_prob(bad, eps)
    for value in (np.inf, -np.inf, np.nan):
        bad = eps.copy()
        bad[0, -1] = value
        with pytest.raises(InputError, match="residual holds NaN or infinite values"):
            model.log_prob(x, bad)
    with pytest.raises(OutOfRangeError, match="outside the training data"):
        model.log_prob(x * 1e6 + 1e6, eps)
    # Other dtypes and containers go through the checked path, to the same values.
    assert model.log_prob(x.astype(np.float64), eps.tolist()).tobytes() == want.tobytes()
    with pytest.raises(InputError, match="residual must have shape"):
        model.log_prob(x, eps[:, :1])


def test_the_warn_policy_warns_once_on_the_fast_path(built):
    model = DensityModel.load(built[1]["gmm"].folder)
    x, eps = _inputs(built, "gmm", np.random.default_rng(2))
    model.log_prob(x, eps)
    model.log_prob(x, eps)
    far = np.full_like(x, 1e6)
    with pytest.warns(OutOfRangeWarning, match="1 of 1 conditions lie outside"):
        model.log_prob(far, eps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.log_prob(far, eps)


@pytest.mark.parametrize("case", ["gmm", "gmm-image", "sged-mixture"])
def test_threads_sharing_a_model_get_the_serial_results(built, case):
    model = DensityModel.load(built[1][case].folder)
    rng = np.random.default_rng(3)
    # Inputs of two shapes, so that the threads' bound calls and the checked path interleave.
    inputs = [_inputs(built, case, rng, rows) for rows in (1, 2) * 20]
    serial = [model.log_prob(x, eps).tobytes() for x, eps in inputs]
    fresh = DensityModel.load(built[1][case].folder)
    results, errors = {}, []

    def work(worker):
        try:
            for repeat in range(10):
                for index in rng_order(worker, repeat):
                    x, eps = inputs[index]
                    results.setdefault((worker, index), set()).add(
                        fresh.log_prob(x, eps).tobytes()
                    )
        except Exception as error:  # noqa: BLE001 - the test reports whatever a thread raised
            errors.append(error)

    def rng_order(worker, repeat):
        return np.random.default_rng(100 * worker + repeat).permutation(len(inputs))

    threads = [threading.Thread(target=work, args=(worker,)) for worker in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    assert len(results) == 4 * len(inputs)
    for (_, index), seen in results.items():
        assert seen == {serial[index]}


def _vector_range():
    rng = np.random.default_rng(4)
    rows = rng.normal(size=(500, 3)) * [1.0, 10.0, 1e-3] + [0.0, 100.0, 5.0]
    return ConditionRange.from_batches([rows[:250], rows[250:]], image=False), rows


def test_surely_inside_never_passes_a_flagged_vector_condition():
    condition_range, rows = _vector_range()
    lower, upper = np.array(condition_range.lower), np.array(condition_range.upper)
    width = upper - lower
    rng = np.random.default_rng(5)
    # Conditions about the flagging bounds, where rounding decides.
    near = lower - MARGIN * width + width * rng.uniform(-1e-6, 1e-6, (4000, 3))
    near[::2] = upper + MARGIN * width + width * rng.uniform(-1e-6, 1e-6, (2000, 3))
    candidates = np.concatenate([near, rows]).astype(np.float32)
    for x in candidates:
        x = x[None]
        if condition_range.surely_inside(x):
            assert condition_range.excess(x)[0] <= MARGIN
    assert condition_range.surely_inside(rows.astype(np.float32))
    for bad in (np.nan, np.inf, -np.inf):
        x = rows[:1].astype(np.float32)
        x[0, 1] = bad
        assert not condition_range.surely_inside(x)


def test_surely_inside_never_passes_a_flagged_image():
    rng = np.random.default_rng(6)
    images = rng.normal(0.2, 0.3, (200, 9, 9)) * rng.uniform(0.5, 1.5, (200, 1, 1))
    condition_range = ConditionRange.from_batches([images], image=True)
    scaled = [images[:100] * s for s in np.linspace(0.2, 3.0, 57)]
    shifted = [images[:100] + s for s in np.linspace(-1.0, 1.0, 41)]
    candidates = np.concatenate([images, *scaled, *shifted]).astype(np.float32)
    passed = 0
    for x in candidates:
        x = x[None]
        if condition_range.surely_inside(x):
            passed += 1
            assert condition_range.excess(x)[0] <= MARGIN
    # It is not so conservative that it passes nothing: the training images pass.
    assert passed >= len(images)
    # Batches: passed exactly when every image would pass alone.
    for start in range(0, len(candidates), 97):
        batch = candidates[start : start + 5]
        alone = all(condition_range.surely_inside(x[None]) for x in batch)
        assert condition_range.surely_inside(batch) == alone
    for bad in (np.nan, np.inf, 1e30):
        x = images[:1].astype(np.float32)
        x[0, 4, 4] = bad
        assert not condition_range.surely_inside(x)
