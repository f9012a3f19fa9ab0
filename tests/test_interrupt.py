"""Stopped and concurrent commands: signals end a build or a training cleanly, a folder is
claimed by one command at a time."""

import filecmp
import os
import signal
import subprocess
import sys
import time
import weakref

import pytest

from zoo.core.claim import CLAIM, FolderInUse, claim
from zoo.core.interrupt import Interrupted, deferred_signals, stop_on_signals

RECIPE = """
name = "stop"
version = "1.0.0"
source = "trn-surface"
seed = 11
K = 2
shard_rows = 100
bounds = [-20.5, 20.5]
[splits]
train = 3000
val = 300
test = 300
[simulator]
template_size = 32
window_size = 64
"""
SCALAR = """
name = "scalar"
version = "1.0.0"
source = "sged-scalar"
seed = 3
K = 2
shard_rows = 5000
bounds = [-4.0, 4.0]
[splits]
train = 10000
val = 1000
test = 500
[simulator]
modes = 2
"""
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _zoo(*argv):
    return [sys.executable, "-m", "zoo", *map(str, argv)]


def _build_command(tmp, out):
    return _zoo("build-data", tmp / "stop.toml", "--out", out, "--workers", 2, "--cards", tmp)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    r"""The recipe, and its build without a stop."""
    tmp = tmp_path_factory.mktemp("stop")
    (tmp / "stop.toml").write_text(RECIPE)
    subprocess.run(_build_command(tmp, tmp / "reference"), check=True, env=ENV,
                   capture_output=True)  # fmt: skip
    return tmp, tmp / "reference" / "stop" / "1.0.0"


def _start(command):
    # A session of its own: the command and its workers form one process group to signal.
    return subprocess.Popen(command, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, text=True)  # fmt: skip


def _wait_for(condition, seconds=120):
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _group_alive(pgid):
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _same_build(built, reference):
    files = sorted(p.name for p in reference.iterdir() if p.suffix in (".h5", ".json"))
    assert sorted(p.name for p in built.iterdir() if p.suffix in (".h5", ".json")) == files
    match, mismatch, errors = filecmp.cmpfiles(reference, built, files, shallow=False)
    assert not mismatch and not errors


@pytest.mark.slow
@pytest.mark.parametrize(
    ("how", "code"),
    [
        ("SIGINT to the main process", 130),
        ("SIGTERM to the main process", 143),
        ("SIGINT to the process group", 130),
    ],  # fmt: skip
)
def test_a_stopped_build_leaves_whole_shards_and_no_process_and_resumes(
    reference, tmp_path, how, code
):
    tmp, expected = reference
    folder = tmp_path / "stop" / "1.0.0"
    build = _start(_build_command(tmp, tmp_path))
    _wait_for(lambda: len(list(folder.glob("*.h5"))) >= 3)
    signum = signal.SIGINT if "SIGINT" in how else signal.SIGTERM
    if "group" in how:
        os.killpg(build.pid, signum)
    else:
        os.kill(build.pid, signum)
    started = time.monotonic()
    _, err = build.communicate(timeout=30)
    assert time.monotonic() - started < 10
    assert build.returncode == code
    assert err.count("\n") == 1 and err.startswith(f"stopped by {signum.name}: ")
    assert "shards complete, no partial shard kept" in err and "resumes" in err
    _wait_for(lambda: not _group_alive(build.pid), seconds=10)
    assert not list(folder.glob("*partial*")) and not (folder / "manifest.json").exists()
    subprocess.run(_build_command(tmp, tmp_path), check=True, env=ENV, capture_output=True)
    _same_build(folder, expected)


@pytest.mark.slow
def test_no_worker_outlives_a_killed_build(reference, tmp_path):
    tmp, _ = reference
    folder = tmp_path / "stop" / "1.0.0"
    build = _start(_build_command(tmp, tmp_path))
    _wait_for(lambda: len(list(folder.glob("*.h5"))) >= 2)
    os.kill(build.pid, signal.SIGKILL)
    build.wait()
    _wait_for(lambda: not _group_alive(build.pid), seconds=10)


@pytest.mark.slow
def test_a_stopped_reproduce_stops_its_cells(tmp_path):
    command = _zoo("reproduce", "table1", "--quick", "--root", tmp_path, "--workers", 2,
                   "--column", "param-k1", "--family", "gaussian", "--family", "flow")  # fmt: skip
    reproduce = _start(command)
    _wait_for(lambda: any(tmp_path.glob("param-k1/*/train_log.jsonl")))
    os.killpg(reproduce.pid, signal.SIGINT)
    _, err = reproduce.communicate(timeout=30)
    assert reproduce.returncode == 130 and err.count("\n") == 1
    assert err.startswith("stopped by SIGINT: ") and "the same command resumes them" in err
    _wait_for(lambda: not _group_alive(reproduce.pid), seconds=5)


@pytest.fixture(scope="module")
def scalar(tmp_path_factory):
    r"""A scalar dataset and a gmm trained on it without a stop."""
    tmp = tmp_path_factory.mktemp("train")
    (tmp / "scalar.toml").write_text(SCALAR)
    subprocess.run(_zoo("build-data", tmp / "scalar.toml", "--out", tmp, "--cards", tmp),
                   check=True, env=ENV, capture_output=True)  # fmt: skip
    data = tmp / "scalar" / "1.0.0"
    subprocess.run(_train(data, tmp / "whole"), check=True, env=ENV, capture_output=True)
    return data, tmp / "whole"


def _train(data, out, *options):
    return _zoo("train", data, "--family", "gmm", "--components", 3, "--max-epochs", 8,
                "--batch-size", 256, "--out", out, *options)  # fmt: skip


def _epochs(run):
    log = run / "train_log.jsonl"
    return len(log.read_text().splitlines()) if log.exists() else 0


@pytest.mark.slow
def test_a_training_stopped_by_sigterm_resumes_to_the_same_weights(scalar, tmp_path):
    data, whole = scalar
    run = tmp_path / "run"
    training = _start(_train(data, run))
    _wait_for(lambda: _epochs(run) >= 2)
    training.send_signal(signal.SIGTERM)
    _, err = training.communicate(timeout=30)
    assert training.returncode == 143 and err.count("\n") == 1
    assert err.startswith("stopped by SIGTERM: ") and "with --resume continues" in err
    kept = _epochs(run)
    assert 2 <= kept < 8 and f"checkpoint of epoch {kept}" in err
    subprocess.run(_train(data, run, "--resume"), check=True, env=ENV, capture_output=True)
    for name in ("model.safetensors", "last.safetensors"):
        assert (run / name).read_bytes() == (whole / name).read_bytes()


@pytest.mark.slow
def test_two_trainings_on_one_folder_run_one(scalar, tmp_path):
    data, _ = scalar
    run = tmp_path / "run"
    first, second = (_start(_train(data, run, "--seed", seed)) for seed in (0, 1))
    results = [(p.wait(timeout=120), p.stderr.read()) for p in (first, second)]
    assert sorted(code for code, _ in results) == [0, 2]
    refused = next(err for code, err in results if code == 2)
    assert refused.count("\n") == 1 and "is in use by zoo train (pid" in refused
    assert _epochs(run) == 8 and not (run / CLAIM).exists()


def test_claims_nest_in_a_process_and_exclude_others(tmp_path):
    holder = [sys.executable, "-c",
              "import sys, time; from pathlib import Path; from zoo.core.claim import claim\n"
              f"with claim(Path({str(tmp_path)!r}), 'a test'):\n"
              "    print('held', flush=True); time.sleep(60)"]  # fmt: skip
    process = subprocess.Popen(holder, stdout=subprocess.PIPE, text=True, env=ENV)
    assert process.stdout.readline() == "held\n"
    message = rf"{tmp_path} is in use by a test \(pid {process.pid}\)"
    with pytest.raises(FolderInUse, match=message):
        with claim(tmp_path, "zoo test"):
            pass
    # Killed, the holder leaves a claim file that no longer holds anything.
    process.kill()
    process.wait()
    with claim(tmp_path, "zoo test"):
        with claim(tmp_path, "zoo test, nested"):
            assert (tmp_path / CLAIM).read_text() == f"zoo test (pid {os.getpid()})\n"
        assert (tmp_path / CLAIM).exists()
    assert not (tmp_path / CLAIM).exists()


def test_a_signal_inside_a_deferred_block_is_raised_after_it():
    finished = False
    with pytest.raises(Interrupted) as stop:
        with stop_on_signals():
            with deferred_signals():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                finished = True
    assert finished and stop.value.exit_code == 143 and stop.value.signal_name == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_a_stop_dropped_in_a_weakref_callback_is_raised_again_outside_it(capfd):
    class Thing:
        pass

    def callback(_):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10_000):  # the handler runs here, where Python drops what it raises
            pass

    with pytest.raises(Interrupted):
        with stop_on_signals():
            thing = Thing()
            reference = weakref.ref(thing, callback)
            del thing
            time.sleep(1)
    assert reference() is None and "Exception ignored" not in capfd.readouterr().err
