"""Streaming a split from its shards: every row once per epoch, a seeded order that readers and
ranks do not change, bounded memory, and training on it that resumes and stops cleanly."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from zoo.cli import run as run_command
from zoo.data import Dataset, build_dataset, load_recipe
from zoo.data import stream as streaming
from zoo.data.stream import ShuffleBuffer, rebatch, stream_shards
from zoo.training import train as training
from zoo.training.input import Moments, StreamedRows, split_files
from zoo.training.train import TrainConfig, train

QUICKSTART = Path(__file__).parent.parent / "datasets" / "quickstart.toml"
# The discretized family is bounded: streaming drops the rows outside the bounds as it reads.
FAMILY, BINS = "discretized", {"bins": 16}
STREAMED = TrainConfig(max_epochs=4, batch_size=256, warmup_epochs=1, memory_budget=0)


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    r"""quickstart in 16 training shards of 250 rows, with bounds that some rows fall outside."""
    root = tmp_path_factory.mktemp("sharded")
    text = QUICKSTART.read_text().replace('name = "quickstart"', 'name = "sharded"')
    text = text.replace("shard_rows = 2000", "shard_rows = 250")
    recipe = root / "sharded.toml"
    recipe.write_text(text.replace("bounds = [-4.0, 4.0]", "bounds = [-3.0, 3.0]"))
    return build_dataset(load_recipe(recipe), root=root, progress=False).folder


def _rows(folder, split="train", **options):
    data = Dataset(folder)
    defaults = {"bounds": None, "batch_size": 100, "seed": 0, "streams": 1}
    return StreamedRows(split_files(data, split), data.condition_shape, data.K,
                        **{**defaults, **options})  # fmt: skip


def _epoch(rows, epoch=0):
    return [(c.numpy(), r.numpy(), total) for c, r, total in rows.epoch(epoch)]


def _sorted(residual):
    return residual[np.lexsort(residual.T[::-1])]


@pytest.mark.parametrize("capacity, block", [(7, 3), (50, 50), (64, 5), (1000, 17)])
def test_shuffle_buffer_gives_every_row_once(capacity, block):
    buffer = ShuffleBuffer(capacity, np.random.default_rng(0))
    rows = np.arange(600)
    given = []
    for start in range(0, len(rows), block):
        out = buffer.add({"residual": rows[start : start + block, None]})
        assert buffer.filled <= capacity
        if out is not None:
            given.append(out["residual"][:, 0])
    given.append(buffer.drain()["residual"][:, 0])
    order = np.concatenate(given)
    assert sorted(order) == rows.tolist() and not np.array_equal(order, rows)
    assert buffer.drain() is None


def test_rebatch_keeps_order_and_sizes():
    groups = [{"residual": np.arange(a, b)} for a, b in [(0, 3), (3, 10), (10, 11), (11, 25)]]
    batches = [b["residual"] for b in rebatch(groups, 4)]
    assert [len(b) for b in batches] == [4] * 6 + [1]
    assert np.concatenate(batches).tolist() == list(range(25))


def test_moments_match_numpy():
    generator = np.random.default_rng(1)
    condition, residual = generator.normal(2, 3, (500, 4, 5)), generator.normal(-1, 2, (500, 3))
    for image in (True, False):
        moments = Moments(image)
        for start in range(0, 500, 128):
            moments.add(condition[start : start + 128], residual[start : start + 128])
        mean, std, residual_mean, residual_std = moments.statistics(moments.vector())
        flat = condition.reshape(-1) if image else condition.reshape(500, -1)
        axis = None if image else 0
        np.testing.assert_allclose(mean, np.atleast_1d(flat.mean(axis)), rtol=1e-12)
        np.testing.assert_allclose(std, np.atleast_1d(flat.std(axis)), rtol=1e-9)
        np.testing.assert_allclose(residual_mean, residual.mean(0), rtol=1e-12)
        np.testing.assert_allclose(residual_std, residual.std(0), rtol=1e-9)


@pytest.mark.parametrize("streams", [1, 2, 3])
def test_an_epoch_gives_every_kept_row_once(sharded, streams, monkeypatch):
    # A buffer of three blocks' rows, so that the order is the buffer's and not a whole shuffle.
    monkeypatch.setattr(streaming, "BUFFER_BYTES", 3 * 250 * 12)
    monkeypatch.setattr(streaming, "BLOCK_BYTES", 50 * 4)
    data = Dataset(sharded)
    lower, upper = data.bounds
    train = data.split("train").load()
    inside = np.all((train["residual"] >= lower) & (train["residual"] <= upper), axis=1)
    assert 0 < (~inside).sum() < len(inside) / 10
    rows = _rows(sharded, bounds=(lower, upper), streams=streams, batch_size=99)
    rows.count(lambda vector: vector, image=False)
    assert rows.rows == inside.sum()
    steps = _epoch(rows)
    residual = np.concatenate([r for _, r, _ in steps])
    np.testing.assert_array_equal(_sorted(residual), _sorted(train["residual"][inside]))
    assert sum(total for *_, total in steps) == inside.sum()
    assert all(len(r) == total for _, r, total in steps)
    # Full batches while every stream holds rows; with 3 streams of 6, 5 and 5 shards, the
    # first stream ends the epoch alone.
    totals = [total for *_, total in steps]
    assert totals == sorted(totals, reverse=True) and totals[0] == 99
    assert streams == 3 or all(total == 99 for total in totals[:-2])
    # Rows of one batch come from several shards, and differ between epochs.
    shard_of = {tuple(r): i // 250 for i, r in enumerate(train["residual"])}
    assert len({shard_of[tuple(r)] for r in steps[0][1]}) >= 2
    again = np.concatenate([r for _, r, _ in _epoch(rows, 1)])
    assert not np.array_equal(residual, again)


def test_the_order_is_seeded_and_reading_workers_do_not_change_it(sharded):
    first = _epoch(_rows(sharded))
    assert all(
        np.array_equal(a[1], b[1]) for a, b in zip(first, _epoch(_rows(sharded)), strict=True)
    )
    assert not np.array_equal(first[0][1], _epoch(_rows(sharded, seed=1))[0][1])
    workers = _rows(sharded, workers=2)
    try:
        read = _epoch(workers)
    finally:
        workers.close()
    assert len(read) == len(first)
    for (c1, r1, t1), (c2, r2, t2) in zip(first, read, strict=True):
        assert t1 == t2 and np.array_equal(c1, c2) and np.array_equal(r1, r2)


def test_ranks_read_disjoint_shards_and_join_to_one_process(sharded, monkeypatch):
    read = {0: set(), 1: set()}
    original = streaming.BlockReader.__getitem__

    def recording(self, key):
        read[self.rank].add(key[1])
        return original(self, key)

    monkeypatch.setattr(streaming.BlockReader, "__getitem__", recording)
    single = _rows(sharded, streams=2)
    single.reader.rank = "single"
    read["single"] = set()
    joined = _epoch(single)
    ranks = []
    for rank in (0, 1):
        rows = _rows(sharded, streams=2, rank=rank, world=2)
        rows.reader.rank = rank
        ranks.append(_epoch(rows))
    assert read[0].isdisjoint(read[1]) and read[0] | read[1] == set(range(16))
    assert [sorted(read[r]) for r in (0, 1)] == [sorted(s) for s in stream_shards(16, 2, 0, 0)]
    for step, (first, second) in zip(joined, zip(*ranks, strict=True), strict=True):
        np.testing.assert_array_equal(step[1], np.concatenate([first[1], second[1]]))
        assert step[2] == first[2] == second[2]


def _strip_seconds(path):
    return [
        {k: v for k, v in json.loads(line).items() if k != "seconds"}
        for line in path.read_text().splitlines()
    ]


def _stop_after(epochs, monkeypatch, then=None):
    original = training._append_log
    calls = {"n": 0}

    def append(folder, entry):
        original(folder, entry)
        calls["n"] += 1
        if calls["n"] == epochs:
            if then is None:
                raise KeyboardInterrupt
            then()

    monkeypatch.setattr(training, "_append_log", append)


def _train(data, out, config=STREAMED, **options):
    return train(data, FAMILY, out, config, BINS, progress=False, **options)


def test_streamed_training_resumes_at_an_epoch_boundary_bit_for_bit(sharded, tmp_path):
    straight = _train(sharded, tmp_path / "straight")
    config = json.loads((straight.folder / "config.json").read_text())["training"]
    assert config["streams"] == 1 and config["rows_outside_bounds_dropped"] > 0
    with pytest.MonkeyPatch.context() as patch:
        _stop_after(2, patch)
        with pytest.raises(KeyboardInterrupt):
            _train(sharded, tmp_path / "resumed")
    _train(sharded, tmp_path / "resumed", resume=True)
    for name in ("model.safetensors", "last.safetensors"):
        assert (straight.folder / name).read_bytes() == (tmp_path / "resumed" / name).read_bytes()
    assert _strip_seconds(straight.folder / "train_log.jsonl") == _strip_seconds(
        tmp_path / "resumed" / "train_log.jsonl"
    )
    again = _train(sharded, tmp_path / "again")
    assert (again.folder / "model.safetensors").read_bytes() == (
        straight.folder / "model.safetensors"
    ).read_bytes()
    in_memory = TrainConfig(max_epochs=4, batch_size=256, warmup_epochs=1)
    memory = _train(sharded, tmp_path / "memory", in_memory)
    assert json.loads((memory.folder / "config.json").read_text())["training"]["streams"] is None
    # The same rows in another order: the same loss curve in distribution.
    assert abs(memory.best_val_nll - straight.best_val_nll) < 0.05


@pytest.mark.parametrize("damage", ["corrupt", "remove"])
def test_a_shard_damaged_mid_training_stops_it_and_keeps_the_checkpoint(
    sharded, tmp_path, monkeypatch, capsys, damage
):
    data = tmp_path / "data"
    shutil.copytree(sharded, data)
    shard = data / "train-00007-of-00016.h5"

    def spoil():
        if damage == "remove":
            shard.unlink()
        else:
            content = bytearray(shard.read_bytes())
            content[len(content) // 2] ^= 0xFF
            shard.write_bytes(bytes(content))

    _stop_after(1, monkeypatch, spoil)
    code = run_command(["train", str(data), "--family", "gaussian", "--out", str(tmp_path / "run"),
                        "--max-epochs", "3", "--memory-budget", "0"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "train-00007-of-00016.h5" in err
    assert json.loads((tmp_path / "run" / "last.json").read_text())["epoch"] == 1
    assert len((tmp_path / "run" / "train_log.jsonl").read_text().splitlines()) == 1


def test_a_fixed_family_fits_the_same_residuals_streamed(sharded, tmp_path):
    streamed = train(
        sharded, "fixed-gaussian", out=tmp_path / "s", config=STREAMED, progress=False
    )
    memory = train(sharded, "fixed-gaussian", out=tmp_path / "m", progress=False)
    assert streamed.best_val_nll == pytest.approx(memory.best_val_nll, abs=1e-5)


@pytest.mark.slow
def test_eval_reads_the_split_shard_by_shard_as_if_whole(sharded, tmp_path):
    from zoo.metrics import evaluate
    from zoo.metrics.scoring import TRUTH_KEYS
    from zoo.training.checkpoint import load_model
    from zoo.training.evaluate import evaluate_run, numpy_log_prob, split_log_prob

    run = train(sharded, "gmm", out=tmp_path / "run", config=STREAMED, progress=False).folder
    metrics = evaluate_run(run, plots=False, calibration_rows=300)
    data, model = Dataset(sharded), load_model(run)
    assert len(data.manifest["splits"]["test"]["shards"]) == 4
    whole = data.split("test").load(truth=True)
    expected = evaluate(
        numpy_log_prob(model),
        whole["condition"],
        whole["residual"],
        data.bounds,
        truth={key: whole[key] for key in TRUTH_KEYS},
        calibration_rows=300,
    )
    assert metrics["nll"]["rows"] == expected["nll"]["rows"] == 1000
    for key in ("nll", "gap", "true_nll"):
        assert metrics["nll"][key] == pytest.approx(expected["nll"][key], rel=1e-6)
    assert metrics["hellinger"]["mean"] == pytest.approx(expected["hellinger"]["mean"], rel=1e-6)
    log_prob = split_log_prob(model, data, "test")
    np.testing.assert_allclose(
        log_prob, numpy_log_prob(model)(whole["condition"], whole["residual"]), rtol=1e-5
    )


def test_bad_streaming_options_are_refused(sharded, tmp_path):
    from zoo.errors import InputError

    with pytest.raises(InputError, match="memory_budget must be 0 or more"):
        TrainConfig(memory_budget=-1)
    with pytest.raises(InputError, match="streams must be at least 1"):
        TrainConfig(streams=0)
    too_many = TrainConfig(max_epochs=1, memory_budget=0, streams=17)
    with pytest.raises(InputError, match="17 streams .* at most the training split's 16 shards"):
        train(sharded, "gaussian", out=tmp_path / "run", config=too_many, progress=False)
    with pytest.raises(InputError, match="workers must be 0 or more"):
        train(sharded, "gaussian", out=tmp_path / "run", config=STREAMED, workers=-1)
