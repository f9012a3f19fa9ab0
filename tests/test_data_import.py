"""Importing a user's own residual log: formats, seeded split and every bad log's error."""

import h5py
import numpy as np
import pytest

from zoo.data import Dataset, build_dataset, load_recipe
from zoo.errors import InputError

RECIPE = """
name = "mylog"
version = "0.1.0"
source = "import"
seed = 5
shard_rows = 300
{extra}

[import]
path = "{path}"
val_fraction = 0.2
test_fraction = 0.1
{columns}
"""


@pytest.fixture
def log():
    rng = np.random.default_rng(0)
    condition = rng.normal(size=(1000, 3)).astype(np.float32)
    residual = (condition[:, :2] * 0.5 + rng.standard_t(3, size=(1000, 2))).astype(np.float32)
    return condition, residual


def _write(tmp_path, name, condition, residual):
    path = tmp_path / name
    if name.endswith(".npz"):
        np.savez(path, condition=condition, residual=residual)
    elif name.endswith(".h5"):
        with h5py.File(path, "w") as file:
            file["condition"], file["residual"] = condition, residual
    else:
        header = "speed,altitude,texture,err_x,err_y"
        np.savetxt(
            path, np.hstack([condition, residual]), delimiter=",", header=header, comments=""
        )
    return path


def _recipe(tmp_path, name, extra=""):
    columns = ""
    if name.endswith(".csv"):
        columns = (
            'condition_columns = ["speed", "altitude", "texture"]\n'
            'residual_columns = ["err_x", "err_y"]'
        )
    path = tmp_path / "mylog.toml"
    path.write_text(RECIPE.format(path=name, extra=extra, columns=columns))
    return load_recipe(path)


@pytest.mark.parametrize("name", ["log.npz", "log.h5", "log.csv"])
def test_every_format_becomes_a_split_dataset(tmp_path, log, name):
    condition, residual = log
    _write(tmp_path, name, condition, residual)
    built = build_dataset(_recipe(tmp_path, name), root=tmp_path / "out", progress=False)
    data = Dataset.open(built.folder)
    assert not data.has_truth and data.K == 2 and data.condition_shape == (3,)
    assert data.manifest["splits"]["train"]["true_nll"] is None
    splits = {split: data.split(split).load() for split in ("train", "val", "test")}
    assert [len(s["residual"]) for s in splits.values()] == [700, 200, 100]
    stacked = np.concatenate([s["residual"] for s in splits.values()])
    # Every row lands in exactly one split, unchanged, with its own condition.
    np.testing.assert_array_equal(np.sort(stacked, axis=0), np.sort(residual, axis=0))
    rows = {tuple(r): tuple(c) for c, r in zip(condition, residual, strict=True)}
    for s in splits.values():
        for c, r in zip(s["condition"], s["residual"], strict=True):
            assert rows[tuple(r)] == tuple(c)
    lower, upper = data.bounds
    assert np.all(lower < residual.min(0)) and np.all(upper > residual.max(0))


def test_split_is_seeded_and_recipe_hash_covers_the_log(tmp_path, log):
    condition, residual = log
    _write(tmp_path, "log.npz", condition, residual)
    recipe = _recipe(tmp_path, "log.npz")
    first = build_dataset(recipe, root=tmp_path / "a", progress=False)
    second = build_dataset(recipe, root=tmp_path / "b", progress=False)
    for split in ("train", "test"):
        a = Dataset.open(first.folder).split(split).load()["residual"]
        b = Dataset.open(second.folder).split(split).load()["residual"]
        np.testing.assert_array_equal(a, b)
    _write(tmp_path, "log.npz", condition, residual + 1)
    with pytest.raises(InputError, match="different recipe"):
        build_dataset(_recipe(tmp_path, "log.npz"), root=tmp_path / "a", progress=False)


def test_bounds_from_the_recipe_broadcast_to_K(tmp_path, log):
    _write(tmp_path, "log.npz", *log)
    recipe = _recipe(tmp_path, "log.npz", extra="bounds = [-3.0, 3.0]")
    built = build_dataset(recipe, root=tmp_path, progress=False)
    lower, upper = Dataset.open(built.folder).bounds
    assert lower.tolist() == [-3.0, -3.0] and upper.tolist() == [3.0, 3.0]
    manifest = Dataset.open(built.folder).manifest
    assert manifest["splits"]["train"]["out_of_bounds_fraction"] > 0


def _nan_residual(c, r):
    return c, np.where(np.arange(len(r))[:, None] == 7, np.nan, r)


def _inf_condition(c, r):
    return np.where(np.arange(len(c))[:, None] == 3, np.inf, c), r


BAD_LOGS = [
    (name, damage, message)
    for name in ("log.npz", "log.csv")
    for damage, message in [
        (_nan_residual, "non-finite residual values .first at row 7"),
        (_inf_condition, "non-finite condition values .first at row 3"),
        (lambda c, r: (c[:2], r[:2]), "too few to split"),
    ]
] + [("log.npz", lambda c, r: (c[:-1], r), "999 conditions but 1000 residuals")]


@pytest.mark.parametrize(("name", "damage", "message"), BAD_LOGS)
def test_bad_logs_are_refused_before_anything_is_written(tmp_path, log, name, damage, message):
    _write(tmp_path, name, *damage(*log))
    with pytest.raises(InputError, match=message):
        build_dataset(_recipe(tmp_path, name), root=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_missing_array_column_and_file(tmp_path, log):
    condition, residual = log
    np.savez(tmp_path / "log.npz", condition=condition)
    with pytest.raises(InputError, match="no array 'residual'"):
        build_dataset(_recipe(tmp_path, "log.npz"), root=tmp_path, progress=False)
    (tmp_path / "log.csv").write_text("speed,altitude,texture,err_x\n1,2,3,4\n")
    with pytest.raises(InputError, match="no column 'err_y'"):
        build_dataset(_recipe(tmp_path, "log.csv"), root=tmp_path, progress=False)
    (tmp_path / "log.csv").write_text("speed,altitude,texture,err_x,err_y\n1,2,3,4,five\n")
    with pytest.raises(InputError, match="cannot read residual log"):
        build_dataset(_recipe(tmp_path, "log.csv"), root=tmp_path, progress=False)
    with pytest.raises(InputError, match="cannot read residual log"):
        _recipe(tmp_path, "absent.npz")
    np.savez(tmp_path / "log.npz", condition=condition, residual=residual)
    with pytest.raises(InputError, match="K = 3"):
        build_dataset(_recipe(tmp_path, "log.npz", extra="K = 3"), root=tmp_path, progress=False)
