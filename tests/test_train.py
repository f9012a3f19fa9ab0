"""Training: every family learns, resume is bit-exact, checkpoints are safe, torchrun agrees."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from zoo.data import build_dataset, load_recipe
from zoo.errors import InputError
from zoo.models import FAMILIES
from zoo.training import train as training
from zoo.training.checkpoint import load_model
from zoo.training.train import TrainConfig, TrainingDiverged, learning_rate, train

QUICKSTART = Path(__file__).parent.parent / "datasets" / "quickstart.toml"
FAST = TrainConfig(max_epochs=6, batch_size=256, learning_rate=3e-3, warmup_epochs=1, patience=6)


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return build_dataset(load_recipe(QUICKSTART), root=root, progress=False).folder


@pytest.fixture(scope="module")
def baseline(quickstart, tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs") / "fixed"
    return train(quickstart, "fixed-gaussian", out=folder, progress=False)


# The discretized decoder takes the longest to beat the baseline (15 s); export_cases trains
# it in the fast tier too.
BEATERS = [
    pytest.param(f, marks=pytest.mark.slow) if f == "discretized" else f
    for f in FAMILIES
    if f != "fixed-gaussian"
]


@pytest.mark.parametrize("family", BEATERS)
def test_every_family_beats_the_fixed_gaussian(quickstart, baseline, tmp_path, family):
    result = train(quickstart, family, out=tmp_path / family, config=FAST, progress=False)
    assert result.best_val_nll < baseline.best_val_nll - 0.05, (family, result, baseline)
    log = [
        json.loads(line) for line in (result.folder / "train_log.jsonl").read_text().splitlines()
    ]
    assert len(log) == result.epochs and min(e["val_nll"] for e in log) == result.best_val_nll
    model = load_model(result.folder)
    assert model.family == family and not model.training


def _interrupt_after(epochs, monkeypatch):
    calls = {"n": 0}
    original = training._append_log

    def append_then_stop(folder, entry):
        original(folder, entry)
        calls["n"] += 1
        if calls["n"] == epochs:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "_append_log", append_then_stop)


def _strip_seconds(path):
    return [
        {k: v for k, v in json.loads(line).items() if k != "seconds"}
        for line in path.read_text().splitlines()
    ]


def test_resume_is_bit_exact(quickstart, tmp_path, monkeypatch):
    config = TrainConfig(max_epochs=4, batch_size=512, warmup_epochs=1)
    straight = train(quickstart, "gmm", out=tmp_path / "straight", config=config, progress=False)
    with monkeypatch.context() as patch:
        _interrupt_after(2, patch)
        with pytest.raises(KeyboardInterrupt):
            train(quickstart, "gmm", out=tmp_path / "resumed", config=config, progress=False)
    resumed = train(
        quickstart, "gmm", out=tmp_path / "resumed", config=config, resume=True, progress=False
    )
    assert resumed.epochs == straight.epochs == 4
    for name in ("model.safetensors", "last.safetensors"):
        assert (tmp_path / "straight" / name).read_bytes() == (
            tmp_path / "resumed" / name
        ).read_bytes()
    assert _strip_seconds(straight.folder / "train_log.jsonl") == _strip_seconds(
        resumed.folder / "train_log.jsonl"
    )
    with pytest.raises(InputError, match="other settings"):
        train(
            quickstart, "gmm", out=tmp_path / "resumed", config=FAST, resume=True, progress=False
        )


def test_existing_run_unknown_family_and_bad_options(quickstart, baseline, tmp_path):
    with pytest.raises(InputError, match="already holds a run"):
        train(quickstart, "fixed-gaussian", out=baseline.folder, progress=False)
    with pytest.raises(InputError, match="unknown family 'mdn'"):
        train(quickstart, "mdn", out=baseline.folder / "x", progress=False)
    with pytest.raises(InputError, match="cannot build family 'gaussian'"):
        train(quickstart, "gaussian", hyperparameters={"components": 3}, progress=False)
    with pytest.raises(InputError, match="cannot build family 'sged-mixture'.*one component"):
        train(quickstart, "sged-mixture", hyperparameters={"components": 0}, progress=False)
    with pytest.raises(InputError, match="coupling must be one of affine, spline"):
        train(quickstart, "flow", hyperparameters={"coupling": "additive"}, progress=False)
    with pytest.raises(InputError, match="not a trained run folder"):
        train(quickstart, "gmm", out=tmp_path / "none", resume=True, progress=False)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(
    quickstart, tmp_path, monkeypatch
):
    cls = __import__("zoo.models.gaussian", fromlist=["Gaussian"]).Gaussian
    original = cls.log_prob
    calls = {"n": 0}

    def poisoned(self, x, eps):
        calls["n"] += 1
        result = original(self, x, eps)
        return result * float("nan") if self.training and calls["n"] > 20 else result

    monkeypatch.setattr(cls, "log_prob", poisoned)
    config = TrainConfig(max_epochs=5, batch_size=512)
    with pytest.raises(TrainingDiverged, match="not finite at epoch 3"):
        train(quickstart, "gaussian", out=tmp_path / "run", config=config, progress=False)
    model = load_model(tmp_path / "run")
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_corrupt_foreign_and_pickled_checkpoints_are_refused(baseline, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(baseline.folder, run)
    weights = run / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(InputError, match="corrupt"):
        load_model(run)
    save_file({"weight": torch.zeros(3)}, str(weights), metadata={"format": "someone-else"})
    with pytest.raises(InputError, match="not an aleatoric-zoo checkpoint"):
        load_model(run)
    torch.save({"weight": torch.zeros(3)}, weights)
    with pytest.raises(InputError, match="pickle"):
        load_model(run)
    weights.write_bytes(good)
    assert load_model(run).family == "fixed-gaussian"
    (run / "config.json").write_text(json.dumps({"family": "gmm"}))
    with pytest.raises(InputError, match="not an aleatoric-zoo run"):
        load_model(run)
    with pytest.raises(InputError, match="not a trained run folder"):
        load_model(tmp_path)


def test_learning_rate_schedule():
    config = TrainConfig(max_epochs=10, warmup_epochs=2, learning_rate=1.0)
    rates = [learning_rate(config, step, 10) for step in range(100)]
    assert rates[0] == pytest.approx(0.05) and rates[19] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(rates[19:], rates[20:], strict=False))
    assert rates[-1] == pytest.approx(0.01, abs=1e-3)


def test_early_stopping_counts_in_the_second_half_only(quickstart, tmp_path, monkeypatch):
    # A validation NLL that never improves after the first epoch: every later epoch is stale.
    monkeypatch.setattr(training, "mean_nll", lambda model, rows: 1.0)
    config = TrainConfig(max_epochs=10, batch_size=1000, warmup_epochs=1, patience=2)
    result = train(quickstart, "gaussian", out=tmp_path / "run", config=config, progress=False)
    assert result.stopped_early and result.epochs == 7


@pytest.mark.slow
@pytest.mark.parametrize(
    "streamed", [[], ["--memory-budget", "0", "--streams", "2"]], ids=["memory", "streamed"]
)
def test_two_gloo_processes_match_one(quickstart, tmp_path, streamed):
    # Streamed, each process reads one of the two training shards, and the single process reads
    # both streams.
    common = [quickstart, "--family", "gmm", "--max-epochs", "2", "--batch-size", "500", *streamed]
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = subprocess.run(
        [sys.executable, "-m", "zoo", "train", *map(str, common), "--out", str(tmp_path / "one")],
        capture_output=True, text=True, env=environment, timeout=300,
    )  # fmt: skip
    assert single.returncode == 0, single.stderr
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
    ]
    double = subprocess.run(
        [*command, "-m", "zoo", "train", *map(str, common), "--out", str(tmp_path / "two")],
        capture_output=True, text=True, env=environment, timeout=300,
    )  # fmt: skip
    assert double.returncode == 0, double.stderr
    one, two = (_strip_seconds(tmp_path / n / "train_log.jsonl") for n in ("one", "two"))
    for a, b in zip(one, two, strict=True):
        assert a["step"] == b["step"]
        assert a["train_nll"] == pytest.approx(b["train_nll"], abs=1e-5)
        assert a["val_nll"] == pytest.approx(b["val_nll"], abs=1e-5)
    first, second = (load_model(tmp_path / n).state_dict() for n in ("one", "two"))
    for key in first:
        torch.testing.assert_close(first[key], second[key], atol=1e-5, rtol=1e-4)


def test_safetensors_header_lengths_are_not_mistaken_for_pickles(tmp_path):
    from zoo.core.run_folder import CHECKPOINT_FORMAT
    from zoo.training.checkpoint import _load_tensors

    # The first byte of a safetensors file is the low byte of its header length: 0x80 ('\x80',
    # pickle's PROTO opcode) and 0x50 0x4B ('PK', a zip) occur for some header sizes.
    path = tmp_path / "weights.safetensors"
    found = set()
    for pad in range(600):
        save_file(
            {"weight": torch.ones(2)},
            str(path),
            metadata={"format": CHECKPOINT_FORMAT, "p": "x" * pad},
        )
        head = path.read_bytes()[:2]
        if head[:1] == b"\x80" or head == b"PK":
            found.add(head[:1])
            assert _load_tensors(path)["weight"].tolist() == [1.0, 1.0]
    assert b"\x80" in found
    torch.save({"weight": torch.ones(2)}, path, _use_new_zipfile_serialization=False)
    with pytest.raises(InputError, match="pickle"):
        _load_tensors(path)


@pytest.mark.parametrize("pooled", [False, True])
def test_split_statistics_by_blocks_equal_numpys(monkeypatch, pooled):
    import zoo.models.base as base

    monkeypatch.setattr(base, "BLOCK_VALUES", 50)
    rng = np.random.default_rng(0)
    rows = rng.normal(3.0, 2.0, (1001, 3, 4)) if pooled else rng.normal(3.0, 2.0, (1001, 7))
    rows = rows.astype(np.float32)
    mean, std = base.mean_std(rows, pooled=pooled)
    axes = None if pooled else 0
    want = rows.astype(np.float64)
    np.testing.assert_allclose(mean, np.atleast_1d(want.mean(axis=axes)), rtol=1e-12)
    np.testing.assert_allclose(std, np.atleast_1d(want.std(axis=axes)), rtol=1e-12)


def test_rows_outside_the_bounds_are_dropped_in_place_and_in_order(monkeypatch):
    import zoo.models.base as base
    from zoo.models import DataSpec
    from zoo.training.train import _keep_inside

    monkeypatch.setattr(base, "BLOCK_VALUES", 12)
    rng = np.random.default_rng(1)
    condition = rng.normal(size=(500, 2, 3)).astype(np.float32)
    residual = rng.uniform(-6, 6, (500, 2)).astype(np.float32)
    spec = DataSpec(K=2, condition_shape=(2, 3), lower=(-4.0, -4.0), upper=(4.0, 4.0))
    inside = np.all(np.abs(residual) <= 4, axis=1)
    want = condition[inside].copy(), residual[inside].copy()
    kept = _keep_inside(condition, residual, spec)
    assert kept == inside.sum() < 500
    np.testing.assert_array_equal(condition[:kept], want[0])
    np.testing.assert_array_equal(residual[:kept], want[1])
