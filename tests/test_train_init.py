"""zoo train --init: the parent's function to start from, its record, exact resume, refusals."""

import json
import shutil

import numpy as np
import pytest
import torch
from export_cases import CASES, exports

import zoo.training.train as training
from zoo.cli import run
from zoo.core.run_folder import exported_run
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.export import export_run
from zoo.export.parent import load_parent
from zoo.registry.card import model_card
from zoo.training.checkpoint import load_model
from zoo.training.ensemble import make_ensemble
from zoo.training.input import MemoryRows
from zoo.training.train import TrainConfig, train

FAST = TrainConfig(max_epochs=4, batch_size=200, learning_rate=1e-3, warmup_epochs=1)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _rows(data):
    split = Dataset.open(data).split("test").load()
    return torch.from_numpy(split["condition"]), torch.from_numpy(split["residual"])


def _run(built, case):
    exported = built[1][case]
    return exported_run(exported.folder, exported.manifest)


@pytest.mark.parametrize("case", ["gmm", "gmm-image", "sged-mixture", "discretized"])
def test_an_export_gives_back_its_run(built, case):
    folders, exported = built
    parent = load_parent(exported[case].folder)
    condition, residual = _rows(folders[CASES[case][0]])
    with torch.no_grad():
        want = load_model(_run(built, case)).log_prob(condition, residual)
        got = parent.model.log_prob(condition, residual)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    # The image encoder's batch norms are folded into its convolutions by the export.
    assert bool(parent.folded) == (case == "gmm-image")
    assert parent.record["sha256"] == exported[case].manifest["weights"]["sha256"]


def test_folded_batch_norms_are_rebuilt_as_the_identity_on_the_data(built):
    folders, exported = built
    parent = load_parent(exported["gmm-image"].folder)
    child = load_model(_run(built, "gmm-image"))
    data = Dataset.open(folders["image"]).split("train").load()
    rows = MemoryRows(
        torch.from_numpy(data["condition"]), torch.from_numpy(data["residual"]), 200, 0, 0, 1
    )
    parent.initialise(child, rows, "keep", 256)
    condition, residual = _rows(folders["image"])
    with torch.no_grad():
        want = parent.model.log_prob(condition, residual)
        got = child.eval().log_prob(condition, residual)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
        # In training mode a batch is normalised by its own moments: those the norms took.
        child.train()
        for name in parent.folded:
            norm = child.get_submodule(name)
            assert (norm.weight > 0).all() and torch.equal(norm.bias, norm.running_mean)
        training_mode = child.log_prob(condition, residual)
    assert (training_mode - want).abs().mean() < 0.1


@pytest.mark.parametrize("standardisation", ["keep", "refit"])
def test_fine_tuning_records_its_parent_and_its_standardisation(built, tmp_path, standardisation):
    folders, exported = built
    parent = exported["gmm"]
    result = train(
        folders["k2"], "gmm", out=tmp_path / "child", config=TrainConfig(max_epochs=1),
        parent=load_parent(parent.folder), standardisation=standardisation, progress=False,
    )  # fmt: skip
    config = json.loads((result.folder / "config.json").read_text())
    assert config["init"] == {
        "model": str(parent.folder),
        "model_id": "gmm.tiny-k2",
        "family": "gmm",
        "version": None,
        "sha256": parent.manifest["weights"]["sha256"],
        "standardisation": standardisation,
    }
    assert config["hyperparameters"] == parent.manifest["hyperparameters"]
    assert "- Fine-tuned from `gmm.tiny-k2` (weights sha256" in model_card(result.folder)
    child, source = load_model(result.folder), load_model(_run(built, "gmm"))
    scratch = train(
        folders["k2"], "gmm", out=tmp_path / "scratch", config=TrainConfig(max_epochs=1),
        hyperparameters=parent.manifest["hyperparameters"], progress=False,
    )  # fmt: skip
    fitted = load_model(scratch.folder)
    for key in ("condition_mean", "condition_std", "residual_mean", "residual_std"):
        expected = (source if standardisation == "keep" else fitted).state_dict()[key]
        torch.testing.assert_close(child.state_dict()[key], expected)


def test_a_fine_tune_resumes_bit_for_bit(built, tmp_path, monkeypatch):
    folders, exported = built
    options = {"config": FAST, "progress": False}
    straight = train(folders["k2"], "gmm", out=tmp_path / "straight",
                     parent=load_parent(exported["gmm"].folder), **options)  # fmt: skip
    calls = {"n": 0}
    original = training._append_log

    def append_then_stop(folder, entry):
        original(folder, entry)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(training, "_append_log", append_then_stop)
        with pytest.raises(KeyboardInterrupt):
            train(folders["k2"], "gmm", out=tmp_path / "resumed",
                  parent=load_parent(exported["gmm"].folder), **options)  # fmt: skip
    resumed = train(folders["k2"], "gmm", out=tmp_path / "resumed", resume=True,
                    parent=load_parent(exported["gmm"].folder), **options)  # fmt: skip
    assert resumed.epochs == straight.epochs == 4
    for name in ("model.safetensors", "last.safetensors"):
        assert (straight.folder / name).read_bytes() == (resumed.folder / name).read_bytes()
    with pytest.raises(InputError, match="other settings"):
        train(folders["k2"], "gmm", out=tmp_path / "resumed", resume=True, config=FAST,
              progress=False)  # fmt: skip


def test_bad_init_gets_one_line_and_no_run(built, tmp_path, capsys):
    folders, exported = built
    out = tmp_path / "never"
    k2, gmm = folders["k2"], exported["gmm"].folder

    def refused(match, init, data=k2, family="gmm", **options):
        with pytest.raises(InputError, match=match):
            train(data, family, out=out, parent=load_parent(init), progress=False, **options)

    refused("is a gmm model, not flow", gmm, family="flow")
    refused("has K", gmm, data=folders["k1"])
    refused("has conditions", gmm, data=folders["image"])
    refused("has components 3, not 5", gmm, hyperparameters={"components": 5})
    refused("standardisation must be one of keep, refit", gmm, standardisation="mean")
    refused("fitted, not trained", exported["fixed-gaussian"].folder, family="fixed-gaussian")
    refused("fitted, not trained", _run(built, "fixed-gaussian"), family="fixed-gaussian")
    refused("not an export folder", tmp_path / "nothing")
    members = [_run(built, "gmm"), _run(built, "gaussian")]
    ensemble = make_ensemble(members, tmp_path / "ensemble").folder
    refused("is an ensemble: fine-tune one of its members", ensemble)
    assert not out.exists()
    code = run(["train", str(k2), "--family", "flow", "--init", str(gmm), "--out", str(out)])
    error = capsys.readouterr().err.strip()
    assert code == 2 and len(error.splitlines()) == 1 and "not flow" in error
    assert not out.exists()


def test_a_run_is_a_parent_too(built, tmp_path):
    folders, _ = built
    source = tmp_path / "source"
    shutil.copytree(_run(built, "gmm"), source)
    parent = load_parent(source)
    assert parent.folded == () and parent.record["model_id"] == "gmm.tiny-k2"
    want = load_model(source).state_dict()
    for key, value in parent.model.state_dict().items():
        assert torch.equal(value, want[key])
    child = train(folders["k2"], "gmm", out=tmp_path / "child",
                  config=TrainConfig(max_epochs=1), parent=parent, progress=False)  # fmt: skip
    assert np.isfinite(child.best_val_nll)


@pytest.mark.slow
def test_an_export_of_a_fine_tune_names_its_parent_by_no_path(built, tmp_path):
    folders, exported = built
    child = train(folders["k2"], "gmm", out=tmp_path / "child", config=TrainConfig(max_epochs=1),
                  parent=load_parent(exported["gmm"].folder), progress=False)  # fmt: skip
    manifest = export_run(child.folder, tmp_path / "export").manifest
    assert manifest["init"]["model"] is None and manifest["init"]["model_id"] == "gmm.tiny-k2"
    assert manifest["init"]["sha256"] == exported["gmm"].manifest["weights"]["sha256"]
    assert str(tmp_path) not in json.dumps(manifest)
