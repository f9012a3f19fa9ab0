"""Model cards: every number from the run's and export's files; the export folder as a repo."""

import json
import shutil

import numpy as np
import pytest
from export_cases import exports

from zoo.cli import run
from zoo.core.files import write_json
from zoo.core.run_folder import exported_run
from zoo.data import build_dataset
from zoo.data.recipe import parse_recipe
from zoo.errors import InputError
from zoo.export.bench import bench
from zoo.registry.card import README, model_card, write_model_card
from zoo.registry.catalogue import catalogue
from zoo.runtime import DensityModel
from zoo.training.checkpoint import load_model
from zoo.training.evaluate import evaluate_run
from zoo.training.train import train


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return exports(tmp_path_factory)


@pytest.fixture
def scored(built, tmp_path):
    r"""A copy of the gmm's run, scored by zoo eval, and of its export, benched."""
    _, exported = built
    source = exported["gmm"]
    run_folder, export = tmp_path / "run", tmp_path / "export"
    shutil.copytree(exported_run(source.folder, source.manifest), run_folder)
    shutil.copytree(source.folder, export)
    metrics = evaluate_run(run_folder, plots=False)
    write_json(export / "bench.json", bench(export, torch_eager=False, seconds=0.02))
    return run_folder, export, metrics


def test_card_numbers_come_from_the_files(scored):
    run_folder, export, metrics = scored
    card = model_card(run_folder, export)
    front, body = card.split("\n---\n", 1)
    assert front.startswith("---\nlicense: mit\nlibrary_name: aleatoric-zoo\n")
    nll = metrics["nll"]
    assert f"{{type: nll, value: {nll['nll_finite']:.6g}," in front
    assert f"{{type: nll_gap, value: {nll['gap']:.6g}," in front
    assert f"{{type: hellinger, value: {metrics['hellinger']['mean']:.6g}," in front
    assert f"| NLL (nats) | {nll['nll_finite']:.4f} ± {nll['nll_finite_se']:.4f} |" in body
    state = load_model(run_folder).state_dict()
    assert f"- Weights: {sum(t.numel() for t in state.values()):,} in" in body
    manifest = json.loads((export / "manifest.json").read_text())
    for entry in manifest["graphs"].values():
        # The score's graphs are judged against its numpy evaluation, the others against torch.
        reference = "numpy" if entry["file"].endswith("unfamiliarity.onnx") else "torch"
        assert (
            f"| `{entry['file']}` | `{entry['sha256'][:16]}…` | reproduces {reference} |" in body
        )
    timings = json.loads((export / "bench.json").read_text())
    latency = timings["graphs"][0]["batch1"]["onnxruntime"]["median_us"]
    assert f"| `{timings['graphs'][0]['graph']}` | {latency:.1f} |" in body
    for section in ("Model details", "Intended use", "Factors", "Metrics", "Caveats", "Export"):
        assert f"\n## {section}\n" in body


def test_an_export_with_its_card_is_a_repository_that_still_loads(scored, tmp_path):
    run_folder, export, _ = scored
    paths = write_model_card(run_folder, export, out=tmp_path / "cards" / "gmm.md")
    assert paths == [tmp_path / "cards" / "gmm.md", export / README]
    assert paths[0].read_text() == paths[1].read_text() == model_card(run_folder, export)
    model = DensityModel.load(export)
    x, eps = np.zeros((1, *model.condition_shape)), np.zeros((1, model.K))
    assert np.isfinite(model.log_prob(x, eps)).all()


def test_a_card_without_metrics_says_so(built, tmp_path):
    _, exported = built
    run_folder = tmp_path / "run"
    shutil.copytree(exported_run(exported["flow"].folder, exported["flow"].manifest), run_folder)
    (run_folder / "metrics.json").unlink(missing_ok=True)
    card = model_card(run_folder)
    assert "Not measured: run `zoo eval" in card and "type: nll" not in card
    assert "## Export" not in card


def test_bad_input_is_one_line_and_exit_2(built, tmp_path, capsys):
    _, exported = built
    gmm, flow = exported["gmm"], exported["flow"]
    with pytest.raises(InputError, match="holds flow.tiny-k2, not gmm.tiny-k2"):
        model_card(exported_run(gmm.folder, gmm.manifest), flow.folder)
    with pytest.raises(InputError, match="is not an export folder"):
        model_card(exported_run(gmm.folder, gmm.manifest), tmp_path)
    unfinished = tmp_path / "unfinished"
    shutil.copytree(exported_run(gmm.folder, gmm.manifest), unfinished)
    state = json.loads((unfinished / "last.json").read_text())
    (unfinished / "last.json").write_text(json.dumps({**state, "epoch": 1, "stale_epochs": 0}))
    assert run(["card", str(unfinished), "--out", str(tmp_path / "card.md")]) == 2
    assert "has not finished training" in capsys.readouterr().err
    assert run(["card", str(tmp_path), "--out", str(tmp_path / "card.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    assert not (tmp_path / "card.md").exists()


def test_zoo_models_lists_exports_with_their_card_and_bench(scored, built, tmp_path, capsys):
    run_folder, export, metrics = scored
    write_model_card(run_folder, export, out=tmp_path / "card.md")
    shutil.copytree(built[1]["flow"].folder, tmp_path / "flow")
    (tmp_path / "not-an-export").mkdir()
    rows = catalogue(tmp_path)
    assert [row["model_id"] for row in rows] == ["flow.tiny-k2", "gmm.tiny-k2"]
    flow, gmm = rows
    assert gmm["nll"] == pytest.approx(metrics["nll"]["nll_finite"], rel=1e-5)
    assert gmm["log_prob_us"] > 0 and flow["nll"] is None and flow["log_prob_us"] is None
    assert run(["models", "--local", str(tmp_path)]) == 0
    assert "2 exported models" in capsys.readouterr().out
    assert run(["models", "--local", str(tmp_path / "absent")]) == 2


def test_a_trn_card_breaks_the_nll_down_by_match_class_and_terrain(tmp_path):
    recipe = {
        "name": "card-surfaces",
        "version": "1.0.0",
        "source": "trn-surface",
        "seed": 3,
        "K": 2,
        "shard_rows": 200,
        "splits": {"train": 200, "val": 100, "test": 200},
        "simulator": {},
    }
    data = build_dataset(parse_recipe(recipe), root=tmp_path / "data", progress=False).folder
    run_folder = tmp_path / "run"
    train(data, "fixed-gaussian", out=run_folder, hyperparameters={"background": True},
          progress=False)  # fmt: skip
    metrics = evaluate_run(run_folder, plots=False)
    factors = metrics["factors"]
    assert set(factors) == {"match_class", "terrain"}
    assert sum(row["rows"] for row in factors["match_class"].values()) == 200
    card = model_card(run_folder)
    inliers = factors["match_class"]["inlier"]
    row = f"| inlier | {inliers['rows']:,} | {inliers['nll_finite']:.4f} ± "
    assert "| match_class | rows | NLL |" in card and row in card
