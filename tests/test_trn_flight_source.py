"""The trn-flight source: recipes and their hash, rows drawn from a flight's own landmarks,
determinism through the builder, a user's orthophoto, the memory check of a procedural map,
and every bad input's one line."""

import json
import shutil
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from zoo.cli import run
from zoo.core import machine
from zoo.core.files import sha256_file
from zoo.data import Dataset, build_dataset, load_recipe
from zoo.data.sources import FlightRows
from zoo.errors import InputError
from zoo.trn import CLASSES, TERRAINS
from zoo.trn.flight import Flight
from zoo.trn.flight_recipe import load_flight_recipe
from zoo.trn.flight_surfaces import FlightSurfaces, Offsets
from zoo.trn.terrain_map import TerrainMap

MODEL = Path(__file__).parent.parent / "pretrained" / "fixed-gaussian.trn-loop" / "2.1.0"

FLIGHT = """
name = "small"
seed = 5
frames = 4

[map]
{map}

[camera]
footprint = 384
{camera}

[landmarks]
spacing = 32
keep = 0.5
{landmarks}
"""
PROCEDURAL = "size = 512\ntile = 128"

RECIPE = """
name = "flight-small"
version = "1.0.0"
source = "trn-flight"
seed = 3
shard_rows = 100
{top}

[splits]
train = 200
val = 100
test = 100

[flight]
recipe = "{flight}"

[offsets]
{offsets}
"""


def _write(
    folder, offsets="", top="", map=PROCEDURAL, camera="", landmarks="", flight="flight.toml"
):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "flight.toml").write_text(FLIGHT.format(map=map, camera=camera, landmarks=landmarks))
    path = folder / "data.toml"
    path.write_text(RECIPE.format(top=top, flight=flight, offsets=offsets))
    return path


def _ortho(path, size=512):
    grey = ndimage.gaussian_filter(np.random.default_rng(2).random((size, size)), 1.5)
    np.save(path, (grey - grey.min()) / np.ptp(grey))
    return path


def _files(folder):
    return {path.name: sha256_file(path) for path in sorted(folder.iterdir()) if path.is_file()}


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("flight")
    recipe = load_recipe(_write(root / "recipe", offsets="near_fraction = 0.5"))
    result = build_dataset(recipe, root=root / "one", cards_dir=root / "cards", progress=False)
    return recipe, Dataset.open(result.folder)


def test_recipe_defaults_and_what_its_hash_covers(tmp_path):
    recipe = load_recipe(_write(tmp_path / "a"))
    assert recipe.K == 2 and recipe.bounds == ((-32.5, -32.5), (32.5, 32.5))
    flight = tmp_path / "a" / "flight.toml"
    assert recipe.options == {
        "flight": {"recipe": "flight.toml", "sha256": sha256_file(flight)},
        "offsets": {"max": 16.0, "near_fraction": 0.0, "near": 4.0},
    }
    assert recipe.data_sha256 is None
    # The same files elsewhere: the same hash, whatever the folder.
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert load_recipe(tmp_path / "b" / "data.toml").hash == recipe.hash
    # Any change of the flight recipe's bytes is a new recipe.
    flight.write_text(flight.read_text() + "# a comment\n")
    assert load_recipe(tmp_path / "a" / "data.toml").hash != recipe.hash
    # Smaller offsets narrow the bounds; the near offset is at most the largest.
    small = load_recipe(_write(tmp_path / "c", offsets="max = 2"))
    assert small.bounds[1] == (18.5, 18.5)
    assert small.options["offsets"] == {"max": 2.0, "near_fraction": 0.0, "near": 2.0}
    given = load_recipe(_write(tmp_path / "d", top="bounds = [-20.5, 20.5]"))
    assert given.bounds[1] == (20.5, 20.5) and given.hash != recipe.hash


def test_an_orthophoto_map_and_its_checksum(tmp_path, capsys):
    image = _ortho(tmp_path / "ortho.npy")
    path = _write(tmp_path, map='image = "ortho.npy"')
    recipe = load_recipe(path)
    assert recipe.data_sha256 == sha256_file(image)
    data = Dataset.open(build_dataset(recipe, root=tmp_path / "out", progress=False).folder)
    assert data.label_names == {"match_class": list(CLASSES), "terrain": ["image"]}
    assert data.manifest["geometry"]["map"] == "image"
    assert data.manifest["geometry"]["map_size"] == [512, 512]
    assert str(tmp_path) not in json.dumps(data.manifest)
    arrays = data.split("train").load(labels=True)
    assert np.all(arrays["terrain"] == 0) and np.mean(arrays["match_class"] == 0) > 0.6
    # Another map image under the same name is another recipe: refused by the built folder.
    _ortho(tmp_path / "ortho.npy", size=520)
    assert load_recipe(path).hash != recipe.hash
    cards = ["--cards", str(tmp_path / "cards")]
    assert run(["build-data", str(path), "--out", str(tmp_path / "out"), *cards]) == 2
    assert "built from a different recipe" in _one_line_error(capsys)


def test_the_built_dataset_follows_the_contract(built, tmp_path):
    recipe, data = built
    manifest = data.manifest
    assert manifest["source"] == "trn-flight" and data.K == 2 and not data.has_truth
    assert data.condition_shape == (41, 41)
    assert data.label_names == {"match_class": list(CLASSES), "terrain": list(TERRAINS)}
    geometry = manifest["geometry"]
    assert geometry["flight"] == "small" and geometry["map"] == "procedural"
    assert geometry["map_size"] == [512, 512] and geometry["landmarks"] > 0
    assert (geometry["max_offset"], geometry["near_fraction"], geometry["near_offset"]) == (
        16.0,
        0.5,
        4.0,
    )
    assert "/" not in json.dumps(geometry) and str(recipe.folder) not in json.dumps(manifest)
    for split in ("train", "val", "test"):
        assert manifest["splits"][split]["out_of_bounds_fraction"] == 0
        arrays = data.split(split).load(labels=True)
        assert arrays["condition"].shape[1:] == (41, 41)
        assert np.all(np.abs(arrays["residual"]) <= 32.5)
        centre = arrays["condition"][:, 20, 20]
        assert np.all(centre == arrays["condition"].max(axis=(1, 2)))
        assert arrays["match_class"].min() >= 0 and arrays["match_class"].max() < len(CLASSES)
        assert arrays["terrain"].min() >= 0 and arrays["terrain"].max() < len(TERRAINS)
    card = (data.folder / "card.md").read_text()
    assert f"from the {geometry['landmarks']} of flight small's database" in card
    assert "±4 px of the window centre per axis in 50% of the rows, ±16 px" in card


def test_builds_are_deterministic_whatever_the_shard_jobs(built, tmp_path, capsys):
    recipe, data = built
    again = build_dataset(recipe, root=tmp_path / "again", progress=False)
    build_dataset(recipe, root=tmp_path / "jobs", shard=(1, 2), progress=False)
    jobs = build_dataset(recipe, root=tmp_path / "jobs", shard=(0, 2), progress=False)
    assert jobs.complete and len(list(data.folder.glob("*.h5"))) == 4
    assert _files(data.folder) == _files(again.folder) == _files(jobs.folder)
    train = data.split("train").load()["residual"]
    assert not np.array_equal(train[:100], train[100:])
    # A changed flight under a carded version is refused before anything is written.
    cards = data.folder.parent.parent.parent / "cards"
    flight = recipe.folder / "flight.toml"
    original = flight.read_text()
    try:
        flight.write_text(original.replace("keep = 0.5", "keep = 0.25"))
        path = recipe.folder / "data.toml"
        elsewhere = tmp_path / "elsewhere"
        assert run(["build-data", str(path), "--out", str(elsewhere), "--cards", str(cards)]) == 2
        assert "is the card of another recipe of flight-small@1.0.0" in _one_line_error(capsys)
        assert not elsewhere.exists()
    finally:
        flight.write_text(original)


def test_rows_are_the_flight_landmarks_at_the_drawn_offsets(tmp_path):
    recipe = load_recipe(_write(tmp_path, offsets="max = 16\nnear_fraction = 0.25\nnear = 2"))
    source = FlightRows(recipe)
    draw = source.simulator.draw(np.random.default_rng(0), 300)
    database = Flight.from_recipe(load_flight_recipe(tmp_path / "flight.toml")).landmarks
    assert draw.landmark.min() >= 0 and draw.landmark.max() < len(database)
    assert np.array_equal(source.simulator.flight.landmarks, database)
    assert len(np.unique(draw.landmark)) > len(database) / 2
    # The offsets: uniform over ±16 px but for a quarter of the rows within ±2 px.
    reach = np.abs(draw.offset).max(axis=1)
    assert reach.max() <= 16 and reach.max() > 14
    assert 0.2 < np.mean(reach <= 2) < 0.4
    # The scene patch grows beyond the matcher's 4 px: far offsets are matched right too.
    inlier = draw.match_class == CLASSES.index("inlier")
    far = inlier & (reach > 8)
    assert far.sum() > 50 and np.median(np.hypot(*draw.residual[far].T)) < 0.5
    # The same stream gives the same rows; an empty draw has the shapes.
    again = source.simulator.draw(np.random.default_rng(0), 300)
    assert np.array_equal(again.condition, draw.condition)
    assert source.simulator.draw(np.random.default_rng(0), 0).condition.shape == (0, 41, 41)


def test_small_offsets_give_small_residuals(tmp_path):
    flight = Flight.from_recipe(load_flight_recipe(_write(tmp_path).parent / "flight.toml"))
    draw = FlightSurfaces(flight, Offsets(2.0, near=2.0)).draw(np.random.default_rng(1), 200)
    assert np.abs(draw.offset).max() <= 2
    inlier = draw.match_class == CLASSES.index("inlier")
    assert inlier.mean() > 0.8 and np.quantile(np.hypot(*draw.residual[inlier].T), 0.9) < 0.5
    with pytest.raises(ValueError, match="beyond the matcher's 16 px search radius"):
        FlightSurfaces(flight, Offsets(17.0))


def test_a_huge_procedural_map_is_refused_before_anything_is_allocated(tmp_path, capsys):
    folder = tmp_path / "huge"
    path = _write(folder, map="size = 100000000")
    recipe = load_flight_recipe(folder / "flight.toml")
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(InputError, match=r"^\[map\] size 100000000 needs about [\d,.]+ GiB"):
            Flight.from_recipe(recipe)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20 and time.perf_counter() - start < 1
    out = tmp_path / "out"
    assert run(["build-data", str(path), "--out", str(out), "--cards", str(out)]) == 2
    error = _one_line_error(capsys)
    assert "recipe flight-small@1.0.0: [map] size 100000000 needs about" in error
    assert "GiB available" in error and not out.exists()
    arguments = ["fly", str(folder / "flight.toml"), "--model", str(MODEL)]
    assert run([*arguments, "--out", str(tmp_path / "fly")]) == 2
    assert "[map] size 100000000 needs about" in _one_line_error(capsys)


def test_the_memory_estimate_bounds_the_procedural_map(monkeypatch, tmp_path):
    tracemalloc.start()
    try:
        TerrainMap.procedural(np.random.default_rng(0), 512, 128)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= TerrainMap.procedural_bytes(512, 128) <= 1.3 * peak
    available = machine.available_memory()
    assert available is None or available > 0
    monkeypatch.setattr(machine, "MEMINFO", tmp_path / "absent")
    fallback = machine.available_memory()
    assert fallback is None or fallback > 0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"text": lambda t: t.replace('[flight]\nrecipe = "flight.toml"', "")}, "[flight] table"),
        ({"flight": "absent.toml"}, "cannot read flight recipe"),
        ({"camera": "zoom = 2"}, "[camera] unknown key 'zoom'"),
        ({"map": 'image = "absent.npy"'}, "cannot read terrain image"),
        ({"landmarks": "min_texture = 10.0"}, "flight 'small' has no landmarks"),
        ({"offsets": "max = 20"}, "max = 20 px exceeds the matcher's 16 px search radius"),
        ({"offsets": "max = 0"}, "max must be above 0 px"),
        ({"offsets": "near_fraction = 1.5"}, "near_fraction is a share in [0, 1]"),
        ({"offsets": "max = 6\nnear = 8"}, "near must lie in (0, max = 6] px"),
        ({"offsets": 'max = "wide"'}, "max must be a number"),
        ({"offsets": "wobble = 1"}, "[offsets] unknown key 'wobble'"),
        ({"top": "[simulator]\nmax_offset = 4.0"}, "takes no [simulator] table"),
        ({"top": "K = 3"}, "K must be 2"),
        ({"top": "bounds = [-16.0, 16.0]"}, "2B an odd number of pixels"),
        ({"top": "bounds = [-10.5, 16.5]"}, "[-B, B] in both dimensions"),
        ({"text": lambda t: t.replace("trn-flight", "trn-surface")}, "takes no [flight] table"),
        ({"text": lambda t: t + "\n[flight.extra]\n"}, "unknown flight field 'extra'"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, change, message):
    change = dict(change)
    edit = change.pop("text", None)
    path = _write(tmp_path, **change)
    if edit is not None:
        path.write_text(edit(path.read_text()))
    out = tmp_path / "out"
    assert run(["build-data", str(path), "--out", str(out), "--cards", str(out)]) == 2
    assert message in _one_line_error(capsys)
    assert not out.exists()
