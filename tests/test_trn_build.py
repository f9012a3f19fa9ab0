"""The trn-surface source through the builder: the tiny recipe's statistics, the shard
contract, determinism, the user-image terrain and every bad input."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from zoo.cli import run
from zoo.core.files import sha256_file
from zoo.data import Dataset, build_dataset, load_recipe
from zoo.errors import InputError
from zoo.trn import CLASSES, TERRAINS

TINY = Path(__file__).parent.parent / "datasets" / "trn-tiny.toml"

RECIPE = """
name = "{name}"
version = "1.0.0"
source = "trn-surface"
seed = 3
shard_rows = {shard_rows}

[splits]
train = {train}
val = 40
test = 40

[simulator]
{simulator}
"""


def _recipe(folder, name="trn-small", shard_rows=40, train=120, simulator=""):
    path = folder / f"{name}.toml"
    text = RECIPE.format(name=name, shard_rows=shard_rows, train=train, simulator=simulator)
    path.write_text(text)
    return path


def _files(folder):
    return {path.name: sha256_file(path) for path in sorted(folder.iterdir()) if path.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("trn")
    result = build_dataset(load_recipe(TINY), root=root, cards_dir=root / "cards", progress=False)
    return Dataset.open(result.folder)


def test_tiny_recipe_follows_the_contract(tiny):
    manifest = tiny.manifest
    assert manifest["source"] == "trn-surface" and tiny.K == 2 and not tiny.has_truth
    assert tiny.condition_shape == (41, 41)
    assert tiny.bounds[0].tolist() == [-20.5, -20.5] and tiny.bounds[1].tolist() == [20.5, 20.5]
    geometry = manifest["geometry"]
    assert geometry["template_size"] == 32 and geometry["window_size"] == 64
    assert geometry["surface_shape"] == [33, 33]
    assert tiny.label_names == {"match_class": list(CLASSES), "terrain": list(TERRAINS)}
    shard = tiny.folder / manifest["splits"]["test"]["shards"][0]["file"]
    with h5py.File(shard) as file:
        assert file["condition"].dtype == np.float32 and "truth" not in file
        assert file["labels/match_class"].dtype == np.int8
        assert list(file["labels/terrain"].attrs["names"]) == list(TERRAINS)
    arrays = tiny.split("test").load(labels=True)
    counts = np.bincount(arrays["match_class"], minlength=3)
    assert manifest["splits"]["test"]["labels"]["match_class"] == dict(
        zip(CLASSES, counts.tolist(), strict=True)
    )
    # Every residual lies in the bounds, and the condition is centred on its peak.
    assert manifest["splits"]["train"]["out_of_bounds_fraction"] == 0
    centre = arrays["condition"][:, 20, 20]
    assert np.all(centre == arrays["condition"].max(axis=(1, 2)))
    card = (tiny.folder / "card.md").read_text()
    assert "| match class | train | val | test |" in card and "| water |" in card


def test_tiny_recipe_has_the_documented_mix(tiny):
    # The ranges stated in zoo/trn/__init__.py and the README, over all 1,800 rows.
    parts = [tiny.split(split).load(labels=True) for split in ("train", "val", "test")]
    residual = np.concatenate([p["residual"] for p in parts])
    label = np.concatenate([p["match_class"] for p in parts])
    terrain = np.concatenate([p["terrain"] for p in parts])
    radius = np.hypot(*residual.T)
    inlier, outlier, multi = np.bincount(label, minlength=3) / len(label)
    assert 0.70 <= inlier <= 0.82 and 0.09 <= outlier <= 0.18 and 0.06 <= multi <= 0.15
    assert 0.78 <= np.mean(radius <= 1) <= 0.90
    assert 0.08 <= np.median(radius[label == 0]) <= 0.15
    assert np.quantile(radius[label == 0], 0.9) <= 0.5
    false = residual[label == 1]
    assert 10 <= np.median(np.hypot(*false.T)) <= 20
    spread = np.sqrt(np.mean(false**2, axis=0))
    assert np.all((8 <= spread) & (spread <= 13))
    kurtosis = np.mean(residual**4, axis=0) / np.mean(residual**2, axis=0) ** 2
    assert np.all((6 <= kurtosis) & (kurtosis <= 20))
    # Water is where matching fails; mountain relief almost never.
    outliers = [np.mean(label[terrain == k] == 1) for k in range(len(TERRAINS))]
    assert outliers[TERRAINS.index("water")] > 0.4 > 0.1 > outliers[TERRAINS.index("mountain")]


def test_output_does_not_depend_on_workers_or_shard_jobs(tmp_path):
    recipe = load_recipe(_recipe(tmp_path))
    one = build_dataset(recipe, root=tmp_path / "one", workers=1, progress=False)
    two = build_dataset(recipe, root=tmp_path / "two", workers=2, progress=False)
    build_dataset(recipe, root=tmp_path / "jobs", shard=(1, 2), progress=False)
    jobs = build_dataset(recipe, root=tmp_path / "jobs", shard=(0, 2), progress=False)
    assert jobs.complete and len(list(one.folder.glob("*.h5"))) == 5
    assert _files(one.folder) == _files(two.folder) == _files(jobs.folder)
    # Splits and shards are different draws.
    data = Dataset.open(one.folder)
    train = data.split("train").load()["residual"]
    assert not np.array_equal(train[:40], train[40:80])


@pytest.mark.parametrize("suffix", [".png", ".tif", ".npy"])
def test_user_image_terrain(tmp_path, suffix):
    rng = np.random.default_rng(5)
    from scipy import ndimage

    grey = ndimage.gaussian_filter(rng.random((160, 200)), 1.5)
    grey = (255 * (grey - grey.min()) / np.ptp(grey)).astype(np.uint8)
    path = tmp_path / f"ortho{suffix}"
    if suffix == ".npy":
        np.save(path, np.dstack([grey] * 3))  # colour, converted to grey
    else:
        Image.fromarray(grey).save(path)
    simulator = f'image = "{path.name}"'
    recipe = load_recipe(_recipe(tmp_path, name="mine", simulator=simulator))
    assert recipe.data_sha256 == sha256_file(path)
    data = Dataset.open(build_dataset(recipe, root=tmp_path / "out", progress=False).folder)
    assert data.label_names["terrain"] == ["image"]
    arrays = data.split("train").load(labels=True)
    assert np.all(arrays["terrain"] == 0) and np.isfinite(arrays["condition"]).all()
    # Textured terrain in focus: most matches are right.
    assert np.mean(arrays["match_class"] == 0) > 0.6


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


@pytest.mark.parametrize(
    ("simulator", "image", "message"),
    [
        ('image = "small.npy"', np.random.default_rng(0).random((60, 300)), "smaller than"),
        ('image = "nan.npy"', np.where(np.eye(120) > 0, np.nan, 0.5), "non-finite"),
        ('image = "flat.npy"', np.full((120, 120), 7.0), "constant"),
        ('image = "absent.png"', None, "cannot read terrain image"),
        ("template_size = 72", None, "template_size (72) must be smaller than window_size"),
        ("window_size = 48\ntemplate_size = 48", None, "must be smaller than window_size"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_loses_nothing(
    tmp_path, capsys, simulator, image, message
):
    out = tmp_path / "out"
    assert run(["build-data", str(_recipe(tmp_path)), "--out", str(out), "--cards", str(out)]) == 0
    before = {p: sha256_file(p) for p in sorted(out.rglob("*")) if p.is_file()}
    if image is not None:
        np.save(tmp_path / simulator.split('"')[1], image)
    bad = _recipe(tmp_path, name="trn-small", simulator=simulator)  # same name and version
    assert run(["build-data", str(bad), "--out", str(out), "--cards", str(out)]) == 2
    assert message in _one_line_error(capsys)
    assert {p: sha256_file(p) for p in sorted(out.rglob("*")) if p.is_file()} == before
    assert json.loads((out / "trn-small" / "1.0.0" / "manifest.json").read_text())["rows"] == 200


def test_a_changed_recipe_of_a_carded_version_is_refused_and_its_card_kept(tmp_path, capsys):
    cards = tmp_path / "cards"
    arguments = ["--out", str(tmp_path / "first"), "--cards", str(cards)]
    assert run(["build-data", str(_recipe(tmp_path)), *arguments]) == 0
    card = cards / "trn-small-1.0.0.md"
    before = card.read_text()
    assert "41² pixels, one per residual bin of 1 px" in before
    # Another crop and offsets under the same version, built elsewhere: the committed card
    # describes the other recipe, so the build is refused before it writes anything.
    changed = _recipe(tmp_path, simulator="crop = 21\nmax_offset = 8.0\nnear_fraction = 0.5")
    elsewhere = tmp_path / "second"
    assert run(["build-data", str(changed), "--out", str(elsewhere), "--cards", str(cards)]) == 2
    assert "is the card of another recipe of trn-small@1.0.0" in _one_line_error(capsys)
    assert card.read_text() == before and not elsewhere.exists()
    # Under a version of its own it builds, and its card says how it differs.
    (tmp_path / "trn-small.toml").write_text(changed.read_text().replace("1.0.0", "2.0.0"))
    assert run(["build-data", str(changed), "--out", str(elsewhere), "--cards", str(cards)]) == 0
    text = (cards / "trn-small-2.0.0.md").read_text()
    assert "21² pixels about the peak, within residual bounds 49 px wide" in text
    assert "±4 px of the window centre per axis in 50% of the rows, ±8 px in the others" in text


def test_datasets_without_labels(tiny_recipe, tmp_path):
    folder = build_dataset(load_recipe(tiny_recipe()), root=tmp_path, progress=False).folder
    data = Dataset.open(folder)
    assert data.label_names == {} and data.manifest["geometry"] is None
    assert data.manifest["splits"]["test"]["labels"] is None
    with pytest.raises(InputError, match="holds no labels"):
        data.split("test").load(labels=True)
