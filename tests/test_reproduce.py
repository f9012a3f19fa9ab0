"""zoo reproduce: the path from recipe to table, its resumption, and its bad input."""

import dataclasses
import json

import numpy as np
import pytest

from zoo.cli import run
from zoo.data import build_dataset
from zoo.errors import InputError
from zoo.registry.catalogue import catalogue
from zoo.reproduce import PAPER, TABLES, reproduce, select_cells
from zoo.reproduce.cell import LOG_PROB, RECORD, _train
from zoo.reproduce.run import QUICK_SPLITS, column_recipe
from zoo.reproduce.run import _task as cell_task

ROWS = ["fixed-gaussian", "gmm"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    r"""``table1 --quick`` on one column, two rows."""
    root = tmp_path_factory.mktemp("reproduce")
    result = reproduce("table1", root=root, columns=["param-k1"], rows=ROWS, quick=True)
    return root, result


def test_every_cell_has_a_family_and_every_paper_row_a_value():
    for table in TABLES.values():
        for cell in table.cells:
            assert cell.column in table.columns
            if cell.paper_row is not None:
                assert cell.paper_row in PAPER[table.name][cell.column]
        names = [(cell.column, cell.name) for cell in table.cells]
        assert len(names) == len(set(names))
    # the discretized family only where K <= 3
    assert not select_cells(TABLES["table1"], ["scalar-k6"], ["discretized"])
    # A row's name is that row alone; a family that names no row, all of its rows.
    picked = select_cells(TABLES["table2"], ["trn-synthetic"], ["gmm", "discretized"])
    assert [cell.name for cell in picked] == ["gmm", "discretized"]
    ensembles = select_cells(TABLES["table1"], None, ["ensemble"])
    assert [cell.name for cell in ensembles] == ["gmm-ensemble"] * len(TABLES["table1"].columns)


@pytest.mark.slow
def test_quick_writes_the_table_beside_the_paper_cards_and_exports(quick):
    root, result = quick
    table = json.loads(result.json.read_text())
    assert result.json.parent == root / "results" and table["quick"] is True
    rows = table["columns"]["param-k1"]["rows"]
    assert [row["name"] for row in rows] == ROWS
    assert table["columns"]["param-k1"]["dataset"] == "param-k1-quick@2.0.0"
    gmm = rows[1]
    assert gmm["paper"] == {
        "row": "gmm",
        "nll": 0.314,
        "gap": pytest.approx(0.004),
        "hellinger": 0.033,
    }
    # the gap is paired to the truth, whose NLL the table also gives
    truth = table["columns"]["param-k1"]["truth_nll"]
    assert gmm["gap"] == pytest.approx(gmm["nll"] - truth, abs=1e-9)
    assert 0 < gmm["hellinger"] < 1 and gmm["ece"] is not None
    for name in ROWS:
        folder = root / "param-k1" / name
        assert (folder / "export" / "manifest.json").exists()
        assert (folder / "export" / "README.md").exists()
        assert (root / "cards" / f"{name}.param-k1.md").exists()
        assert len(np.load(folder / LOG_PROB)) == QUICK_SPLITS["test"]
    markdown = result.markdown.read_text()
    assert "| gmm |" in markdown and "0.314" in markdown
    # zoo models finds the exports in the cells' folders, with their card's NLL
    listed = {row["model_id"]: row for row in catalogue(root)}
    assert set(listed) == {f"{name}.param-k1" for name in ROWS}
    assert listed["gmm.param-k1"]["nll"] == pytest.approx(gmm["nll"], abs=1e-3)
    figure = root / "results" / "table1-param-k1-calibration.png"
    assert figure.read_bytes().startswith(b"\x89PNG") and figure.name in markdown


@pytest.mark.slow
def test_a_rerun_keeps_finished_cells_and_an_unscored_run_is_not_retrained(quick):
    root, _ = quick
    folder = root / "param-k1" / "gmm"
    weights = (folder / "model.safetensors").stat().st_mtime_ns
    record = (folder / RECORD).read_text()
    reproduce("table1", root=root, columns=["param-k1"], rows=["gmm"], quick=True)
    assert (folder / RECORD).read_text() == record

    (folder / RECORD).unlink()
    log = (folder / "train_log.jsonl").read_text()
    again = reproduce("table1", root=root, columns=["param-k1"], rows=["gmm"], quick=True)
    assert (folder / "model.safetensors").stat().st_mtime_ns == weights
    assert (folder / "train_log.jsonl").read_text() == log
    # both rows are still in the table, though one was selected
    assert len(again.table["columns"]["param-k1"]["rows"]) == 2


@pytest.mark.slow
def test_a_folder_of_another_run_is_refused(quick):
    root, _ = quick
    config = root / "param-k1" / "gmm" / "config.json"
    saved = config.read_text()
    data = json.loads(saved)
    data["training"]["learning_rate"] = 0.5
    config.write_text(json.dumps(data))
    (config.parent / RECORD).rename(config.parent / "record.bak")
    try:
        with pytest.raises(InputError, match="holds a run of other settings"):
            reproduce("table1", root=root, columns=["param-k1"], rows=["gmm"], quick=True)
    finally:
        config.write_text(saved)
        (config.parent / "record.bak").rename(config.parent / RECORD)


@pytest.mark.slow
def test_a_streamed_run_is_the_same_run_and_resumes(quick):
    # A split too large for memory streams, and its run records the one stream it resolved.
    root, _ = quick
    folder = root / "param-k1" / "gmm"
    config = folder / "config.json"
    saved = config.read_text()
    data = json.loads(saved)
    data["training"]["streams"] = 1
    config.write_text(json.dumps(data))
    (folder / RECORD).rename(folder / "record.bak")
    weights = (folder / "model.safetensors").stat().st_mtime_ns
    try:
        reproduce("table1", root=root, columns=["param-k1"], rows=["gmm"], quick=True)
        assert (folder / "model.safetensors").stat().st_mtime_ns == weights
        data["training"]["streams"] = 2
        config.write_text(json.dumps(data))
        (folder / RECORD).unlink()
        with pytest.raises(InputError, match="holds a run of other settings"):
            reproduce("table1", root=root, columns=["param-k1"], rows=["gmm"], quick=True)
    finally:
        config.write_text(saved)
        (folder / "record.bak").rename(folder / RECORD)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["table3"], "no table 'table3'"),
        (["table1", "--column", "scalar-k9"], "no column scalar-k9"),
        (["table2", "--family", "gmm-k9"], "no row gmm-k9"),
        (["table1", "--workers", "0"], "workers must be at least 1"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    assert run(["reproduce", *argv, "--root", str(tmp_path), "--quick"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_a_root_holding_another_recipe_under_the_same_name_is_refused(tmp_path):
    other = dataclasses.replace(column_recipe("param-k1", quick=True), seed=1)
    build_dataset(other, root=tmp_path / "datasets", progress=False)
    manifest = (tmp_path / "datasets" / other.name / other.version / "manifest.json").read_bytes()
    with pytest.raises(InputError, match="different recipe"):
        reproduce("table1", root=tmp_path, columns=["param-k1"], rows=["gmm"], quick=True)
    # nothing of the earlier build is lost, and no cell was started
    assert (
        tmp_path / "datasets" / other.name / other.version / "manifest.json"
    ).read_bytes() == manifest
    assert not (tmp_path / "param-k1").exists()


def test_the_tables_ensembles_are_five_seeds_of_their_gmm_rows():
    columns = [("table1", column) for column in TABLES["table1"].columns]
    for table, column in [*columns, ("table2", "trn-synthetic")]:
        cells = {cell.name: cell for cell in select_cells(TABLES[table], [column], None)}
        gmm, ensemble = cells["gmm"], cells["gmm-ensemble"]
        assert (ensemble.family, ensemble.member_family, ensemble.seeds) == ("ensemble", "gmm", 5)
        assert (ensemble.training, ensemble.hyperparameters) == (gmm.training, gmm.hyperparameters)


@pytest.mark.slow
def test_an_ensemble_cell_trains_its_seeds_then_combines_them(tmp_path):
    # Param-k1's gmm in five seeds, of which --quick trains two: the tables' path, at less cost.
    table = TABLES["table1"]
    (cell,) = select_cells(table, ["param-k1"], ["gmm-ensemble"])
    result = reproduce("table1", root=tmp_path, columns=["param-k1"], rows=["ensemble"],
                       quick=True)  # fmt: skip
    folder = tmp_path / "param-k1" / "gmm-ensemble"
    members = [folder / "members" / f"seed{seed}" for seed in range(2)]
    configs = [json.loads((member / "config.json").read_text()) for member in members]
    assert [config["seed"] for config in configs] == [0, 1]
    assert sorted(path.name for path in (folder / "members").iterdir()) == ["seed0", "seed1"]
    assert {config["hyperparameters"]["components"] for config in configs} == {8}
    ensemble = json.loads((folder / "config.json").read_text())
    assert ensemble["family"] == "ensemble" and ensemble["model_id"] == "gmm-ensemble.param-k1"
    runs = [member["run"] for member in ensemble["training"]["members"]]
    assert runs == [str(member.resolve()) for member in members]
    (row,) = result.table["columns"]["param-k1"]["rows"]
    assert row["family"] == "ensemble" and row["gap"] is not None
    record = json.loads((folder / RECORD).read_text())
    assert record["metrics"]["epistemic"]["rows"] == QUICK_SPLITS["test"]
    assert record["train_seconds"] == pytest.approx(
        sum(
            json.loads((m / "train_log.jsonl").read_text().splitlines()[-1])["seconds"]
            for m in members
        )  # fmt: skip
    )
    assert (tmp_path / "cards" / "gmm-ensemble.param-k1.md").exists()
    assert (folder / "export" / "epistemic.onnx").exists()

    # Trained again, the cell keeps its members and its ensemble.
    weights = [(m / "model.safetensors").stat().st_mtime_ns for m in [folder, *members]]
    recipe = column_recipe("param-k1", quick=True)
    dataset = (tmp_path / "datasets" / recipe.name / recipe.version, recipe.hash)
    task = cell_task(cell, dataset, tmp_path, tmp_path / "cards", table, quick=True)
    _train(task)
    assert [(m / "model.safetensors").stat().st_mtime_ns for m in [folder, *members]] == weights
    other = json.loads((folder / "config.json").read_text())
    other["training"]["members"].pop()
    (folder / "config.json").write_text(json.dumps(other))
    with pytest.raises(InputError, match="holds another ensemble than cell"):
        _train(task)


def test_a_table_keeps_the_cells_its_root_holds_no_record_of(tmp_path):
    from zoo.reproduce.run import _keep_earlier_cells
    from zoo.reproduce.tables import _name

    table = TABLES["table2"]
    earlier = {
        "table": "table2",
        "quick": False,
        "command": "zoo reproduce table2",
        "machine": {"cpu": "the earlier CPU"},
        "columns": {
            "trn-synthetic": {"rows": [{"name": "gmm", "nll": 1.0}], "dataset": "trn-synthetic@1"},
            "trn-loop": {
                "rows": [{"name": "flow", "nll": 2.0}, {"name": "gmm", "nll": 3.0}],
                "dataset": "trn-loop@2",
            },
        },
    }
    path = tmp_path / "table2.json"
    path.write_text(json.dumps(earlier))
    now = {"rows": [{"name": "gmm", "nll": 4.0}], "extra": 1, "dataset": "trn-loop@2"}
    result = {"columns": {"trn-loop": now}}
    _keep_earlier_cells(result, path, table)
    # In the table's column order; a column of no record here is kept whole, with its writer.
    assert list(result["columns"]) == ["trn-synthetic", "trn-loop"]
    kept = result["columns"]["trn-synthetic"]
    assert kept["written_by"] == {"command": "zoo reproduce table2", "machine": earlier["machine"]}
    # In a column run now, its rows replace theirs; the others stay, in the table's row order,
    # each saying who wrote it.
    loop = result["columns"]["trn-loop"]
    assert loop["extra"] == 1 and "written_by" not in loop
    assert [(row["name"], row["nll"]) for row in loop["rows"]] == [("gmm", 4.0), ("flow", 2.0)]
    assert "written_by" not in loop["rows"][0]
    assert loop["rows"][1]["written_by"]["command"] == "zoo reproduce table2"
    assert [_name(row) for row in loop["rows"]] == ["gmm", "flow †"]
    # Rows scored on another version of the column's dataset are not this column's rows.
    result = {"columns": {"trn-loop": {"rows": [{"name": "gmm"}], "dataset": "trn-loop@3"}}}
    _keep_earlier_cells(result, path, table)
    assert [row["name"] for row in result["columns"]["trn-loop"]["rows"]] == ["gmm"]
    # A quick table, or none, keeps nothing.
    path.write_text(json.dumps({**earlier, "quick": True}))
    result = {"columns": {"trn-loop": {"rows": [{"name": "gmm"}], "dataset": "trn-loop@2"}}}
    _keep_earlier_cells(result, path, table)
    assert list(result["columns"]) == ["trn-loop"]
    assert len(result["columns"]["trn-loop"]["rows"]) == 1
    _keep_earlier_cells(result, tmp_path / "none.json", table)
    assert list(result["columns"]) == ["trn-loop"]
