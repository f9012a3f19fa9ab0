"""zoo data show: a readable PNG for every source, and its bad input."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from zoo.cli import run
from zoo.data import build_dataset, load_recipe
from zoo.data.show import show_dataset

TRN = """
name = "trn-show"
version = "1.0.0"
source = "trn-surface"
seed = 1
shard_rows = 50

[splits]
train = 20
val = 20
test = 50
"""

IMPORT = """
name = "log"
version = "1.0.0"
source = "import"
seed = 1

[import]
path = "log.npz"
"""


def _colour_pixels(path, rgb, tolerance=60):
    image = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return int((np.abs(image - np.array(rgb)).sum(axis=2) < tolerance).sum())


@pytest.mark.parametrize(
    ("source", "K", "simulator"),
    [("sged-scalar", 2, "modes = 2"), ("sged-param", 1, ""), ("sged-image", 2, "image_size = 8")],
)
def test_every_simulator_source(tiny_recipe, tmp_path, source, K, simulator):
    recipe = load_recipe(tiny_recipe(source=source, K=K, simulator=simulator))
    folder = build_dataset(recipe, root=tmp_path, progress=False).folder
    path = show_dataset(folder, out=tmp_path / "grid.png", rows=6)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.width > 400 and image.height > 300
    if source == "sged-image":
        assert _colour_pixels(path, (0, 255, 0)) > 0  # the residual's marker


def test_trn_surfaces_show_peak_and_truth(tmp_path):
    (tmp_path / "trn.toml").write_text(TRN)
    folder = build_dataset(
        load_recipe(tmp_path / "trn.toml"), root=tmp_path, progress=False
    ).folder
    path = show_dataset(folder, out=tmp_path, rows=9)
    assert path == tmp_path / "trn-show-1.0.0-test.png"
    assert _colour_pixels(path, (0, 255, 255)) > 50  # peaks
    assert _colour_pixels(path, (0, 255, 0)) > 50  # true locations
    assert not any(p.name.endswith(".png") for p in folder.iterdir())


def test_imported_log_and_the_command_line(tmp_path, capsys, monkeypatch):
    rng = np.random.default_rng(0)
    np.savez(
        tmp_path / "log.npz",
        condition=rng.normal(size=(100, 3)),
        residual=rng.normal(size=(100, 2)),
    )
    (tmp_path / "log.toml").write_text(IMPORT)
    build_dataset(load_recipe(tmp_path / "log.toml"), root=tmp_path / "data", progress=False)
    monkeypatch.chdir(tmp_path)
    root = ["--root", str(tmp_path / "data")]
    assert run(["data", "show", "log@1.0.0", "--rows", "5", *root]) == 0
    assert "log-1.0.0-test.png" in capsys.readouterr().out
    assert (tmp_path / "log-1.0.0-test.png").stat().st_size > 1000
    assert run(["data", "show", "log@1.0.0", "--rows", "0", *root]) == 2
    assert "--rows must lie in [1, 100]" in capsys.readouterr().err
    assert run(["data", "show", "log@1.0.0", "--split", "holdout", *root]) == 2
    assert "unknown split" in capsys.readouterr().err
    assert run(["data", "show", "nothing@1.0.0", *root]) == 2
    assert not Path(tmp_path / "nothing-1.0.0-test.png").exists()
