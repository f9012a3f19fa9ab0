"""The TRN flight simulator: the map, recipes, the path and odometry, and closed-loop matches
that are the trn-surface source's on the flight's patches."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from zoo.errors import InputError
from zoo.estimators.navigation import reacquisition, textureless_stretches
from zoo.trn import TERRAINS, SurfaceSimulator, TRNConfig, match_landmarks
from zoo.trn.flight import Flight, Observation
from zoo.trn.flight_recipe import FlightRecipe, load_flight_recipe
from zoo.trn.terrain_map import TerrainMap, crop, texture

FLIGHTS = Path(__file__).parent.parent / "flights"
TINY = FLIGHTS / "tiny.toml"


@pytest.fixture(scope="module")
def recipe():
    return load_flight_recipe(TINY)


@pytest.fixture(scope="module")
def flight(recipe):
    return Flight.from_recipe(recipe)


def _write(folder, text, name="flight.toml"):
    path = folder / name
    path.write_text(text)
    return path


def test_recipes_load_with_their_documented_settings(recipe):
    assert recipe.name == "tiny" and recipe.frames == 12 and recipe.map.size == 1024
    assert recipe.landmarks.per_frame == 10 and recipe.camera.step == 20.0
    assert recipe.camera.matcher.condition_size == 41
    benchmark = load_flight_recipe(FLIGHTS / "benchmark.toml")
    assert benchmark.map.size == 4096 and benchmark.frames == 200
    assert benchmark.landmarks.per_frame == 30 and benchmark.seed not in (4242, 5005)
    assert benchmark.camera.matcher == TRNConfig()


def test_procedural_map_is_a_mosaic_of_every_terrain():
    terrain = TerrainMap.procedural(np.random.default_rng(0), 768, 128)
    assert terrain.shape == (768, 768) and terrain.terrain_names == TERRAINS
    for layer in (terrain.reference, terrain.scene):
        assert layer.dtype == np.float32 and 0 <= layer.min() and layer.max() <= 1
    assert terrain.terrain.dtype == np.int8
    assert set(np.unique(terrain.terrain)) == set(range(len(TERRAINS)))
    # The scene differs from the map only where the terrain changes with time.
    changed = terrain.reference != terrain.scene
    assert changed.any() and not changed[terrain.terrain == TERRAINS.index("urban")].any()
    again = TerrainMap.procedural(np.random.default_rng(0), 768, 128)
    assert np.array_equal(again.reference, terrain.reference)


def test_crop_and_texture():
    image = np.arange(100, dtype=np.float32).reshape(10, 10)
    patches = crop(image, np.array([[4.5, 4.5], [0.5, 8.5]]), 4)
    assert np.array_equal(patches[0], image[3:7, 3:7])
    # Beyond the border the image repeats its edge.
    assert patches[1][0].tolist() == [7, 8, 9, 9] and patches[1][:, 0].tolist() == [7, 7, 17, 27]
    flat, edge = np.zeros((40, 40), np.float32), np.zeros((40, 40), np.float32)
    edge[:, 20:] = 1
    rng = np.random.default_rng(0)
    textured = rng.random((40, 40)).astype(np.float32)
    centre = np.array([[19.5, 19.5]])
    scores = [texture(image, centre, 16)[0] for image in (flat, edge, textured)]
    # A lone straight edge pins down one direction only: it scores like flat ground.
    assert scores[0] == 0 and scores[1] < 1e-6 < 0.1 < scores[2]


def test_path_odometry_and_landmarks(flight, recipe):
    camera, config = recipe.camera, recipe.camera.matcher
    assert flight.truth.shape == (12, 2) and flight.odometry.shape == (11, 2)
    step = np.hypot(*np.diff(flight.truth, axis=0).T)
    assert np.allclose(step, camera.step, rtol=0.01)
    # The footprint and the patches of every landmark in view stay inside the map.
    margin = (camera.footprint - config.window_size) / 2 + (config.patch_size - 1) / 2
    assert flight.truth.min() >= margin and flight.truth.max() <= 1023 - margin
    assert flight.start.shape == (2,) and flight.start_std == recipe.start.std == 1.5
    assert len(flight.landmarks) > 100 and flight.landmark_terrain.shape == (
        len(flight.landmarks),
    )
    kept = texture(flight.map.reference, flight.landmarks, config.template_size)
    assert kept.min() > 0.01


def test_flight_matches_are_the_trn_surface_sources(flight, recipe):
    config = recipe.camera.matcher
    # The source's rows are match_landmarks on its own draws.
    simulator = SurfaceSimulator(config)
    rng, replay = np.random.default_rng(7), np.random.default_rng(7)
    draw = simulator.draw(rng, 5)
    kinds = replay.choice(len(TERRAINS), 5, p=simulator.terrain_weights).astype(np.int8)
    reference, scene = simulator._patches(replay, kinds)
    offset = replay.uniform(-config.max_offset, config.max_offset, (5, 2))
    angle = np.radians(replay.uniform(-config.rotation, config.rotation, 5))
    scale = 1 + replay.uniform(-config.scale, config.scale, 5)
    again = match_landmarks(replay, reference, scene, offset, angle, scale, config)
    assert np.array_equal(again.condition, draw.condition)
    assert np.array_equal(again.residual, draw.residual)
    assert np.array_equal(again.match_class, draw.match_class)

    # A flight's frame is match_landmarks on patches of the map about its landmarks.
    frame, predicted = 5, flight.truth[5] + np.array([1.3, -2.2])
    observation = flight.observe(frame, predicted)
    n = len(observation.landmarks)
    assert n == recipe.landmarks.per_frame
    rng = flight.frame_rng(frame)
    reach = (recipe.camera.footprint - config.window_size) / 2
    visible = np.flatnonzero(np.all(np.abs(flight.landmarks - flight.truth[frame]) <= reach, 1))
    chosen = np.sort(rng.permutation(visible)[:n])
    angle = np.radians(rng.uniform(-config.rotation, config.rotation))
    scale = 1 + rng.uniform(-config.scale, config.scale)
    points = flight.landmarks[chosen]
    P = config.patch_size
    expected = match_landmarks(
        rng,
        crop(flight.map.reference, points, P),
        crop(flight.map.scene, points, P),
        np.tile(predicted - flight.truth[frame], (n, 1)),
        np.full(n, angle),
        np.full(n, scale),
        config,
    )
    assert np.array_equal(observation.landmarks, points)
    assert np.array_equal(observation.conditions, expected.condition)
    assert np.array_equal(observation.truth_residual, expected.residual)
    assert np.array_equal(observation.match_class, expected.match_class)
    assert observation.conditions.dtype == np.float32 and observation.conditions.shape[1:] == (
        41,
        41,
    )
    assert observation.match_class.dtype == np.int8 and observation.terrain.dtype == np.int8


def test_every_condition_side_sees_the_same_matches(flight):
    frame, predicted = 4, flight.truth[4] + np.array([6.5, -11.0])
    small, large = flight.observe(frame, predicted), flight.observe(frame, predicted, 65)
    assert small.conditions.shape[1:] == (41, 41) and large.conditions.shape[1:] == (65, 65)
    np.testing.assert_array_equal(large.conditions[:, 12:53, 12:53], small.conditions)
    np.testing.assert_array_equal(large.matches, small.matches)
    np.testing.assert_array_equal(large.truth_residual, small.truth_residual)
    np.testing.assert_array_equal(large.match_class, small.match_class)


@pytest.mark.parametrize("error", [(0.0, 0.0), (2.7, -1.4), (9.0, 13.0), (25.0, -30.0)])
def test_residual_at_the_truth_is_the_matchers(flight, error):
    frame = 7
    observation = flight.observe(frame, flight.truth[frame] + np.array(error))
    residual = (observation.landmarks - flight.truth[frame]) - observation.matches
    np.testing.assert_allclose(residual, observation.truth_residual, atol=1e-5)
    hypotheses = np.stack([flight.truth[frame], flight.truth[frame] + 1])
    residuals = observation.residuals(hypotheses)
    assert residuals.shape == (2, len(observation.landmarks), 2)
    np.testing.assert_allclose(residuals[0], residual)
    np.testing.assert_allclose(residuals[1], residual - 1)


def test_a_seeded_flight_is_reproducible(flight, recipe):
    other = Flight.from_recipe(recipe)
    for key in ("truth", "odometry", "start", "landmarks"):
        assert np.array_equal(getattr(other, key), getattr(flight, key))
    predicted = flight.truth[3] + np.array([0.7, -1.1])
    first, second = flight.observe(3, predicted), other.observe(3, predicted)
    for key in Observation.__dataclass_fields__:
        assert np.array_equal(getattr(first, key), getattr(second, key))
    # Common random numbers: another prediction matches the same landmarks.
    moved = flight.observe(3, predicted + 2)
    assert np.array_equal(moved.landmarks, first.landmarks)
    assert not np.array_equal(moved.matches, first.matches)
    reseeded = Flight.from_recipe(dataclasses.replace(recipe, seed=recipe.seed + 1))
    assert not np.array_equal(reseeded.truth, flight.truth)
    assert not np.array_equal(reseeded.map.reference, flight.map.reference)


def test_a_bad_prediction_gives_outliers(flight):
    def outliers(error):
        classes = [flight.observe(k, flight.truth[k] + error).match_class for k in range(12)]
        return np.mean(np.concatenate(classes) == 1)

    # Beyond the 16 px search range the landmark cannot be found at all.
    good, bad = outliers(np.zeros(2)), outliers(np.array([20.0, -12.0]))
    assert good < 0.2 and bad > 0.7


def test_dead_reckoning_drifts(recipe):
    errors = []
    for seed in range(3):
        long = dataclasses.replace(recipe, seed=seed, frames=200)
        flight = Flight.from_recipe(long)
        errors.append(np.hypot(*(flight.dead_reckoning - flight.truth).T))
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert rms[180:].mean() > 3 * rms[:20].mean()
    assert np.allclose(flight.dead_reckoning[0], flight.start)


def test_observe_rejects_bad_arguments(flight):
    with pytest.raises(IndexError, match="frame 12 is not in"):
        flight.observe(12, flight.truth[0])
    with pytest.raises(ValueError, match="two finite numbers"):
        flight.observe(0, np.array([1.0, np.nan]))


def test_ortho_recipe_flies_over_a_user_image(tmp_path):
    image = TerrainMap.procedural(np.random.default_rng(3), 512, 128).reference
    np.save(tmp_path / "ortho.npy", image[:, :500])
    recipe = load_flight_recipe(_write(tmp_path, (FLIGHTS / "ortho.toml").read_text()))
    assert recipe.map.image == tmp_path / "ortho.npy"
    flight = Flight.from_recipe(recipe)
    assert flight.map.shape == (512, 500) and flight.terrain_names == ("image",)
    assert np.array_equal(flight.map.scene, flight.map.reference)
    observation = flight.observe(0, flight.truth[0])
    assert len(observation.landmarks) == 10 and not observation.terrain.any()


BASE = (TINY).read_text()


@pytest.mark.parametrize(
    "section, key",
    [
        ("", "planes = 2"),
        ("[map]", "tiles = 4"),
        ("[camera]", "zoom = 2.0"),
        ("[landmarks]", "count = 3"),
        ("[odometry]", "drift = 0.1"),
        ("[start]", "error = 1.0"),
    ],
)
def test_unknown_keys_are_refused(tmp_path, section, key):
    if section:
        text = BASE.replace(f"{section}\n", f"{section}\n{key}\n")
    else:
        text = f"{key}\n{BASE}"
    name = key.split()[0]
    where = rf"\[{section[1:-1]}\] " if section else ""
    with pytest.raises(InputError, match=rf"flight\.toml: {where}unknown key '{name}'"):
        load_flight_recipe(_write(tmp_path, text))


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("frames = 12", 'frames = "12"', r"frames must be an integer, got '12'"),
        ("speed = 40.0", 'speed = "fast"', r"\[camera\] speed must be a number"),
        ("per_frame = 10", "per_frame = 2.5", r"\[landmarks\] per_frame must be an integer"),
        ("keep = 0.5", "keep = 1.5", r"\[landmarks\] keep must lie in \(0, 1\], got 1.5"),
        ("noise = 0.5", "noise = -1", r"\[odometry\] noise must be non-negative"),
        ("std = 1.5", "std = true", r"\[start\] std must be a number, got True"),
        ("size = 1024", "size = 400", r"\[map\] size 400 is smaller than the 468 px"),
        ("tile = 256", "terrain = {lava = 1.0}", r"\[map\] unknown terrain \['lava'\]"),
        ("window_size = 64", "window_size = 30", r"\[camera\] template_size \(32\) must be"),
        ("footprint = 384", "footprint = 64", r"\[camera\] footprint must be an integer above"),
        (
            "window_size = 64",
            "window_size = 64\nrotation = 60.0",
            r"\[camera\] rotation must lie in \[0, 45\] degrees, got 60.0",
        ),
        ("size = 1024", 'size = 1024\nimage = "a.npy"', r"\[map\] give either image or size"),
        ("seed = 9191\n", "", r"flight\.toml: missing key 'seed'"),
        ("std = 1.5", "std = 20.0", r"\[start\] std = 20 px exceeds the matcher's 16 px"),
        ("bias = 0.1", "bias = 17.0", r"\[odometry\] bias = 17 px a frame exceeds the"),
    ],
)
def test_bad_values_are_refused(tmp_path, old, new, message):
    assert old in BASE
    text = BASE.replace(old, new, 1)
    with pytest.raises(InputError, match=message):
        load_flight_recipe(_write(tmp_path, text))


def test_a_section_must_be_a_table(tmp_path):
    # [start] is the recipe's last table: drop it, and give start as a number instead.
    text = BASE[: BASE.index("[start]")].replace("[map]", "start = 3\n[map]")
    with pytest.raises(InputError, match=r"flight\.toml: \[start\] must be a table"):
        load_flight_recipe(_write(tmp_path, text))


def test_bad_files_are_refused(tmp_path):
    with pytest.raises(InputError, match="cannot read flight recipe .*missing.toml"):
        load_flight_recipe(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="does not parse"):
        load_flight_recipe(_write(tmp_path, "name = "))
    ortho = (FLIGHTS / "ortho.toml").read_text()
    path = _write(tmp_path, ortho)
    with pytest.raises(InputError, match=r"\[map\] image: cannot read terrain image .*ortho\.npy"):
        load_flight_recipe(path)
    (tmp_path / "ortho.npy").write_bytes(b"not an array")
    with pytest.raises(InputError, match=r"flight\.toml: \[map\] image: cannot read"):
        load_flight_recipe(path)
    np.save(tmp_path / "ortho.npy", np.random.default_rng(0).random((400, 600)))
    with pytest.raises(InputError, match=r"400×600 pixels, smaller than the 468×468"):
        load_flight_recipe(path)


def test_recipe_dataclasses_validate_themselves():
    with pytest.raises(ValueError, match="frames must be an integer of at least 1"):
        FlightRecipe(name="x", seed=0, frames=0)


def test_flight_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None\n"
        "import zoo.trn.flight, zoo.trn.flight_recipe\n"
        "assert 'h5py' not in sys.modules and 'zoo.data' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_frame_without_landmarks_in_view(recipe):
    bare = dataclasses.replace(
        recipe, landmarks=dataclasses.replace(recipe.landmarks, min_texture=10.0)
    )
    flight = Flight.from_recipe(bare)
    observation = flight.observe(0, flight.truth[0])
    assert len(flight.landmarks) == 0 and observation.conditions.shape == (0, 41, 41)
    assert observation.residuals(flight.truth[:3]).shape == (3, 0, 2)


def test_textureless_stretches_and_reacquisition():
    inliers = np.array([9, 9, 1, 0, 0, 1, 8, 9, 0, 1, 9, 0, 0, 0])
    stretches = textureless_stretches(inliers, min_inliers=2, min_frames=3)
    # Frames 8-9 are too short a stretch; the last one lasts to the end.
    assert stretches == [(2, 6), (11, 14)]
    errors = np.array([0.1, 0.1, 0.5, 2.0, 4.0, 6.0, 3.0, 0.8, 0.4, 0.3, 0.2, 1.5, 2.5, 3.5])
    events = reacquisition(errors, stretches, radius=1.0)
    assert events[0] == {"start": 2, "stop": 6, "drift": 6.0, "frames": 1}
    assert events[1]["frames"] is None and events[1]["drift"] == 3.5
    assert reacquisition(errors, [(2, 7)], radius=1.0)[0]["frames"] == 0
