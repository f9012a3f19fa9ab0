"""Shared fixtures: tiny recipes written to a temporary folder."""

from pathlib import Path

import pytest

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
