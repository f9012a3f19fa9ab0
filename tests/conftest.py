"""Shared fixtures: tiny recipes written to a temporary folder; the fast tier's time limit."""

import os
from pathlib import Path

import pytest

if "PYTEST_XDIST_WORKER" in os.environ:
    # One worker a core: torch's own threads beside another worker's oversubscribe the cores
    # and spin-wait, which made a two-second training take over a minute.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

TINY = """
name = "tiny"
version = "1.0.0"
source = "{source}"
seed = 11
K = {K}
shard_rows = {shard_rows}
bounds = [-4.0, 4.0]

[splits]
train = {train}
val = 150
test = 100

[simulator]
{simulator}
"""


@pytest.fixture
def tiny_recipe(tmp_path: Path):
    """Writes a tiny simulator recipe and returns its path; keyword arguments fill the text."""

    def write(
        source="sged-scalar", K=2, shard_rows=200, train=500, simulator="modes = 2", name="tiny"
    ):
        path = tmp_path / f"{name}.toml"
        text = TINY.format(
            source=source, K=K, shard_rows=shard_rows, train=train, simulator=simulator
        )
        path.write_text(text.replace('name = "tiny"', f'name = "{name}"'))
        return path

    return write


FAST_TEST_SECONDS = 10.0
r"""The most a test of the fast tier (``make test``) may take to run; slower ones are marked
``slow`` and run by ``make test-all`` and CI. Fixture set-up is not counted: a module's shared
build is paid once, by whichever of its tests comes first."""

_slow_unmarked: list[tuple[str, float]] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call" and "slow" not in report.keywords:
        if report.duration > FAST_TEST_SECONDS:
            _slow_unmarked.append((report.nodeid, report.duration))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _slow_unmarked and not hasattr(session.config, "workerinput"):
        for nodeid, seconds in _slow_unmarked:
            print(
                f"\n{nodeid} took {seconds:.1f} s, over the fast tier's {FAST_TEST_SECONDS:.0f} s:"
                " mark it @pytest.mark.slow or make it faster"
            )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
