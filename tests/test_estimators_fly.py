"""zoo fly end to end with small exported TRN models: results, figures, determinism, bad input."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from export_cases import exports

from zoo.cli import run
from zoo.data import build_dataset
from zoo.data.recipe import parse_recipe
from zoo.errors import InputError
from zoo.estimators import FilterSettings, Flight, load_flight_recipe
from zoo.estimators.fix import FixSearch
from zoo.estimators.fly import fly_model
from zoo.export import export_run
from zoo.runtime import DensityModel
from zoo.training.train import TrainConfig, train

TINY = Path(__file__).resolve().parents[1] / "flights" / "tiny.toml"
SURFACES = {
    "name": "fly-surfaces",
    "version": "1.0.0",
    "source": "trn-surface",
    "seed": 31,
    "K": 2,
    "shard_rows": 400,
    "splits": {"train": 400, "val": 100, "test": 100},
    "simulator": {},
}


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    r"""A fixed Gaussian with background and a small gmm on TRN surfaces of the flights'
    geometry, exported."""
    root = tmp_path_factory.mktemp("fly")
    data = build_dataset(parse_recipe(SURFACES), root=root / "data", progress=False).folder
    config = TrainConfig(max_epochs=1, batch_size=100, learning_rate=3e-3, warmup_epochs=1)
    cases = {
        "fixed-gaussian": {"background": True},
        "gmm": {"width": 16, "depth": 1, "components": 2, "background": True},
    }
    folders = {}
    for family, options in cases.items():
        run_folder = root / "runs" / family
        train(data, family, out=run_folder, config=config, hyperparameters=options,
              progress=False)  # fmt: skip
        folders[family] = export_run(run_folder, root / "export" / family).folder
    return folders


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    r"""The export of every case of :mod:`export_cases`, for the models of other data."""
    return exports(tmp_path_factory)[1]


def _fly(models, out, *extra):
    arguments = ["fly", str(TINY), "--out", str(out), "--particles", "200"]
    for folder in models.values():
        arguments += ["--model", str(folder)]
    return run([*arguments, *extra])


def test_fly_writes_results_and_figures(models, tmp_path, capsys):
    assert _fly(models, tmp_path / "out") == 0
    captured = capsys.readouterr()
    assert "dead reckoning" in captured.out
    # Both were trained on surfaces of the default ±4 px offsets; the search radius is 16.
    warned = [line for line in captured.err.splitlines() if line.startswith("warning: ")]
    assert len(warned) == 2 and all("within ±4 px" in line for line in warned)
    assert all("short of the 16 px search radius" in line for line in warned)
    assert all("the learned ±4 px models lose track" in line for line in warned)
    results = json.loads((tmp_path / "out" / "flight.json").read_text())
    recipe = load_flight_recipe(TINY)
    assert results["frames"] == recipe.frames and len(results["models"]) == 2
    for model in results["models"].values():
        assert len(model["series"]["filter_error"]) == recipe.frames
        assert len(model["series"]["window_offset"]) == recipe.frames
        assert model["window_offset"]["max"] >= model["window_offset"]["median"] >= 0
        assert isinstance(model["textureless"], list)
        assert isinstance(model["reacquisitions"], list)
        assert model["filter"]["lost_episodes"] >= 0 and 0 <= model["filter"]["coverage_95"] <= 1
        assert model["time_ms"]["likelihood"]["median"] > 0
        assert model["landmarks_per_frame"] <= recipe.landmarks.per_frame
    for figure in ("tracks.png", "errors.png", "cdf.png"):
        assert (tmp_path / "out" / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The landmarks bring the filter far closer than dead reckoning with the fixed Gaussian,
    # fitted in closed form (the gmm is trained for one epoch on 400 surfaces: it flies, no more).
    fixed = results["models"]["fixed-gaussian.fly-surfaces"]
    assert fixed["filter"]["cep50"] < results["dead_reckoning"]["cep50"] / 10
    assert fixed["filter"]["lost_episodes"] == 0


def test_the_gtsam_estimator_fixes_every_frame_beside_the_grid_fix(
    models, exported, tmp_path, capsys
):
    pytest.importorskip("gtsam", reason="the gtsam extra is not installed")
    assert _fly(models, tmp_path / "out", "--estimator", "gtsam") == 0
    assert "fixed-gaussian.fly-surfaces · gtsam" in capsys.readouterr().out
    results = json.loads((tmp_path / "out" / "flight.json").read_text())
    for model in results["models"].values():
        fixed = model["other_fixes"]["gtsam"]
        assert len(fixed["series"]) == results["frames"] and fixed["time_ms"]["median"] > 0
    # The robust factor's cost is the fixed Gaussian + background's negative log likelihood:
    # Levenberg-Marquardt ends where the grid fix does, to the grid's finest step, 1/512 px.
    fixed = results["models"]["fixed-gaussian.fly-surfaces"]["other_fixes"]["gtsam"]
    assert fixed["from_grid_fix"]["p90"] < 2 / 512
    # A family without Gaussian params cannot give GTSAM factors; the flight says so first.
    flight = Flight.from_recipe(load_flight_recipe(TINY))
    flow = DensityModel.load(exported["flow"].folder)
    with pytest.raises(InputError, match="the flow family has no params graph of Gaussians"):
        fly_model(flight, flow, FilterSettings(particles=100), FixSearch(), estimators=["gtsam"])


def test_the_gaussian_filters_fly_their_own_loops_beside_the_particle_filter(
    models, tmp_path, capsys
):
    assert _fly(models, tmp_path / "out", "--estimator", "gsf", "--estimator", "ekf") == 0
    assert "gmm.fly-surfaces · gsf" in capsys.readouterr().out
    results = json.loads((tmp_path / "out" / "flight.json").read_text())
    names = {f"{model} · {kind}" for model in ("gmm", "fixed-gaussian") for kind in ("gsf", "ekf")}
    assert {f"{name.split(' ')[0]}.fly-surfaces{name[name.index(' ') :]}" for name in names} <= (
        set(results["models"])
    )
    fixed = results["models"]["fixed-gaussian.fly-surfaces · ekf"]
    assert fixed["filter"]["cep50"] < results["dead_reckoning"]["cep50"] / 10
    for name, model in results["models"].items():
        assert model["filter"]["lost_episodes"] == 0, name
        assert model["time_ms"]["update"]["median"] > 0
    # Both Gaussian filters start at the flight's start itself, the particles about it: their
    # first windows are placed alike.
    first = {
        name: model["series"]["window_offset"][0] for name, model in results["models"].items()
    }
    assert len({first[name] for name in first if " · " in name}) == 1


def test_without_the_gtsam_extra_fly_names_what_to_install(models, tmp_path, monkeypatch, capsys):
    import zoo.estimators

    for name in [name for name in sys.modules if name.split(".")[0] == "gtsam"]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "gtsam", None)
    monkeypatch.delitem(sys.modules, "zoo.estimators.gtsam", raising=False)
    monkeypatch.delattr(zoo.estimators, "gtsam", raising=False)
    assert _fly(models, tmp_path / "out", "--estimator", "gtsam") == 2
    assert "pip install 'aleatoric-zoo[gtsam]'" in _one_line_error(capsys)
    assert not (tmp_path / "out" / "flight.json").exists()


def test_a_seeded_flight_flies_bit_for_bit(models):
    flight = Flight.from_recipe(load_flight_recipe(TINY))
    model = DensityModel.load(models["gmm"])
    settings, search = FilterSettings(particles=100, seed=3), FixSearch(radius=16.0)
    first, second = (fly_model(flight, model, settings, search) for _ in range(2))
    np.testing.assert_array_equal(first.filter_estimate, second.filter_estimate)
    np.testing.assert_array_equal(first.fix, second.fix)
    other = fly_model(flight, model, FilterSettings(particles=100, seed=4), search)
    assert not np.array_equal(first.filter_estimate, other.filter_estimate)
    # The posterior of the lost-track hypothesis is a probability; tracking a tiny flight from
    # a start within the windows, the filter never needs it.
    assert ((first.lost_mass >= 0) & (first.lost_mass <= 1)).all()
    assert first.lost_mass.max() < 0.5


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_bad_input_gets_one_line_exit_2_and_keeps_earlier_results(
    models, exported, tmp_path, capsys
):
    out = tmp_path / "out"
    out.mkdir()
    (out / "flight.json").write_text("earlier results")
    bad_recipe = tmp_path / "bad.toml"
    bad_recipe.write_text(TINY.read_text().replace("[camera]", "[camera]\nzoom = 2"))
    assert run(["fly", str(bad_recipe), "--model", str(models["gmm"]), "--out", str(out)]) == 2
    assert "zoom" in _one_line_error(capsys)

    corrupt = tmp_path / "corrupt"
    shutil.copytree(models["gmm"], corrupt)
    with open(corrupt / "set_log_prob.onnx", "ab") as file:
        file.write(b"\0")
    assert _fly({"gmm": corrupt}, out) == 2
    assert "does not match the sha256" in _one_line_error(capsys)

    # Models of other data: 8 x 8 image conditions, and K = 1 residuals.
    assert _fly({"image": exported["gmm-image"].folder}, out) == 2
    assert "takes 8×8 conditions, but landmark matches are surfaces re-centred on their peaks" in (
        _one_line_error(capsys)
    )
    assert _fly({"k1": exported["flow-k1"].folder}, out) == 2
    assert "K = 1 residuals" in _one_line_error(capsys)

    assert _fly({**models, "again": models["gmm"]}, out) == 2
    assert "give each once" in _one_line_error(capsys)
    assert _fly(models, out, "--estimator", "ukf") == 2
    assert "no estimator ukf; estimators: gsf, ekf, gtsam" in _one_line_error(capsys)
    assert _fly(models, out, "--estimator", "gsf", "--components", "0") == 2
    assert "needs a component cap of at least 1, got 0" in _one_line_error(capsys)
    assert _fly(models, out, "--estimator", "ekf", "--frame-error", "-0.1") == 2
    assert "shared error must be at least 0 px, got -0.1" in _one_line_error(capsys)
    assert _fly({**models, "flow": exported["flow"].folder}, out, "--estimator", "gsf") == 2
    assert "(flow) has no params graph: the Gaussian-sum filter and the EKF take" in (
        _one_line_error(capsys)
    )
    assert run(["fly", str(TINY), "--out", str(out)]) == 2  # no --model: the parser's usage
    assert (out / "flight.json").read_text() == "earlier results"
    assert sorted(p.name for p in out.iterdir()) == ["flight.json"]


def test_frames_without_landmarks_keep_the_prediction(models, tmp_path):
    recipe = tmp_path / "bare.toml"
    recipe.write_text(TINY.read_text().replace("[landmarks]", "[landmarks]\nmin_texture = 1e9"))
    flight = Flight.from_recipe(load_flight_recipe(recipe))
    assert len(flight.landmarks) == 0
    settings = FilterSettings(particles=100)
    run = fly_model(flight, DensityModel.load(models["gmm"]), settings, FixSearch())
    assert (run.landmarks == 0).all() and not run.resampled.any()
    np.testing.assert_array_equal(run.fix, run.filter_estimate)
    # The filter follows the odometry alone: its mean leaves dead reckoning only by the mean of
    # its particles' process noise, a random walk of sigma sqrt(frames / particles) per axis.
    odometry = flight.recipe.odometry
    sigma = np.sqrt(odometry.noise**2 + odometry.bias**2 + odometry.bias_walk**2)
    walk = sigma * np.sqrt(len(flight.truth) / settings.particles)
    drift = np.abs(run.filter_estimate - flight.dead_reckoning)
    assert drift.max() < 4 * walk
