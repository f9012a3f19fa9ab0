"""zoo eval of any model: an export scores as its run, names load, pairs compare, bad input."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from export_cases import CASES, exports

from zoo.cli import run
from zoo.core.run_folder import exported_run
from zoo.errors import InputError
from zoo.export import export_run
from zoo.metrics.scoring import COMPARISON, EPISTEMIC, LOG_PROB, paired_comparison
from zoo.registry import publish
from zoo.training.ensemble import make_ensemble
from zoo.training.evaluate import evaluate_run
from zoo.training.scoring import evaluate_models


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


def _run_copy(built, case, tmp_path):
    exported = built[1][case]
    folder = tmp_path / "run"
    shutil.copytree(exported_run(exported.folder, exported.manifest), folder)
    return folder


# Families whose runs hold every graph the metrics use; the ensemble's are its members'.
@pytest.mark.parametrize("case", ["gmm", "flow-k1", "gmm-image", "discretized", "sged-mixture"])
def test_an_export_scores_as_its_run(built, case, tmp_path):
    folders, exported = built
    data = folders[CASES[case][0]]
    run_folder = _run_copy(built, case, tmp_path)
    from_run = evaluate_run(run_folder, data=data, plots=False)
    scored = evaluate_models([exported[case].folder], data=data, out=tmp_path / "e", plots=False)
    from_export = scored.metrics[0]
    torch_rows = np.load(run_folder / LOG_PROB)
    runtime_rows = np.load(tmp_path / "e" / LOG_PROB)
    assert torch_rows.shape == runtime_rows.shape == (from_run["rows"],)
    np.testing.assert_allclose(runtime_rows, torch_rows, rtol=0, atol=1e-4)
    assert from_export["nll"]["nll"] == pytest.approx(from_run["nll"]["nll"], abs=1e-4)
    assert from_export["nll"]["gap"] == pytest.approx(from_run["nll"]["gap"], abs=1e-4)
    hellinger = from_run["hellinger"]["mean"]
    assert from_export["hellinger"]["mean"] == pytest.approx(hellinger, abs=1e-3)
    assert from_export["out_of_range_fraction"] == 0.0
    assert 0 <= from_export["unfamiliar_fraction"] <= 0.2


def test_an_export_is_scored_without_torch(built, tmp_path):
    folders, exported = built
    script = (
        "import sys; from zoo.training.scoring import evaluate_models; "
        f"evaluate_models([{str(exported['gmm'].folder)!r}], data={str(folders['k2'])!r}, "
        f"out={str(tmp_path / 'e')!r}, plots=False); "
        "heavy = {'torch', 'onnx', 'safetensors'} & set(sys.modules); "
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", script], check=True)
    assert (tmp_path / "e" / LOG_PROB).is_file()


def test_a_registry_name_scores_without_its_folder(built, tmp_path, monkeypatch):
    folders, exported = built
    registry = tmp_path / "registry"
    publish(exported["gmm"].folder, registry, version="1.0.0")
    monkeypatch.setenv("ZOO_CACHE", str(tmp_path / "cache"))
    root = folders["k2"].parent.parent
    scored = evaluate_models(
        ["gmm.tiny-k2@1.0.0"], registry=str(registry), out=tmp_path / "e", root=root
    )
    assert scored.metrics[0]["dataset"] == "tiny-k2@1.0.0"
    assert (tmp_path / "e" / "densities.png").is_file()
    by_folder = np.load(tmp_path / "e" / LOG_PROB)
    evaluate_models([exported["gmm"].folder], data=folders["k2"], out=tmp_path / "f", plots=False)
    np.testing.assert_array_equal(by_folder, np.load(tmp_path / "f" / LOG_PROB))


def test_two_models_are_compared_row_by_row(built, tmp_path):
    folders, exported = built
    models = [exported["gmm"].folder, exported["fixed-gaussian"].folder, exported["gmm"].folder]
    scored = evaluate_models(models, data=folders["k2"], out=tmp_path / "pair", plots=False)
    written = json.loads((tmp_path / "pair" / COMPARISON).read_text())
    assert written == scored.comparison and written["reference"] == str(models[0])
    first, fixed, again = (
        np.load(tmp_path / "pair" / name / LOG_PROB)
        for name in ("gmm.tiny-k2-1", "fixed-gaussian.tiny-k2", "gmm.tiny-k2-2")
    )
    entry = written["models"][0]["all"]
    assert entry["difference"] == pytest.approx(np.mean(first - fixed))
    assert entry["se"] == pytest.approx(np.std(first - fixed, ddof=1) / np.sqrt(len(first)))
    assert written["models"][1]["all"]["difference"] == 0.0


def test_the_command_prints_the_comparison_and_writes_json(built, tmp_path, capsys):
    folders, exported = built
    models = [str(exported["gmm"].folder), str(exported["fixed-gaussian"].folder)]
    argv = ["eval", *models, "--data", str(folders["k2"]), "--out", str(tmp_path / "c")]
    assert run([*argv, "--json", str(tmp_path / "c.json")]) == 0
    printed = capsys.readouterr().out
    assert "NLL against gmm.tiny-k2" in printed and "fixed-gaussian.tiny-k2" in printed
    summary = json.loads((tmp_path / "c.json").read_text())
    assert [m["model_id"] for m in summary["metrics"]] == ["gmm.tiny-k2", "fixed-gaussian.tiny-k2"]
    assert summary["comparison"]["reference"] == models[0]


def test_the_paired_difference_by_label_and_at_infinity():
    reference = np.array([-1.0, -2.0, -3.0, -np.inf, -1.0, -2.0])
    other = np.array([-2.0, -2.0, -np.inf, -1.0, -3.0, 0.0])
    labels = {"terrain": np.array([0, 0, 1, 1, 1, 1])}
    comparison = paired_comparison(["a", "b"], [reference, other], labels, {"terrain": ["x", "y"]})
    entry = comparison["models"][0]
    assert entry["infinite_rows"] == 2
    assert entry["all"]["rows"] == 4 and entry["all"]["difference"] == pytest.approx(0.25)
    assert entry["by_label"]["terrain"]["x"]["difference"] == pytest.approx(0.5)
    assert entry["by_label"]["terrain"]["y"]["rows"] == 2
    assert entry["by_label"]["terrain"]["y"]["difference"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="two or more"):
        paired_comparison(["a"], [reference])


def test_bad_input_gets_one_line_and_nothing_written(built, tmp_path, capsys):
    folders, exported = built
    out = tmp_path / "never"
    with pytest.raises(InputError, match=r"K = 2 .* models K = 1"):
        evaluate_models([exported["flow-k1"].folder], data=folders["k2"], out=out)
    with pytest.raises(InputError, match="conditions"):
        evaluate_models(
            [exported["gmm"].folder, exported["gmm-image"].folder], data=folders["k2"], out=out
        )
    with pytest.raises(InputError, match="neither a run folder"):
        evaluate_models([tmp_path], data=folders["k2"], out=out)
    with pytest.raises(InputError, match="name a model"):
        evaluate_models([], data=folders["k2"], out=out)
    assert not out.exists()
    code = run(["eval", str(exported["flow-k1"].folder), "--data", str(folders["k2"]),
                "--out", str(out)])  # fmt: skip
    error = capsys.readouterr().err.strip()
    assert code == 2 and len(error.splitlines()) == 1 and "models K = 1" in error
    assert not out.exists()


@pytest.mark.slow
def test_an_exported_ensemble_reports_its_epistemic_score(built, tmp_path):
    folders, exported = built
    members = [exported_run(exported[case].folder, exported[case].manifest)
               for case in ("gmm", "gaussian")]  # fmt: skip
    ensemble = make_ensemble(members, tmp_path / "run").folder
    export = export_run(ensemble, tmp_path / "export").folder
    metrics = evaluate_models([export], data=folders["k2"], out=tmp_path / "e").metrics[0]
    scores = np.load(tmp_path / "e" / EPISTEMIC)
    assert scores.shape == (metrics["rows"],) and (scores >= 0).all()
    assert metrics["epistemic"]["mean"] == pytest.approx(scores.mean())
    from_run = evaluate_run(ensemble, data=folders["k2"], plots=False)
    # Another sampler's draws behind the same mutual information.
    assert metrics["epistemic"]["mean"] == pytest.approx(from_run["epistemic"]["mean"], rel=0.3)
