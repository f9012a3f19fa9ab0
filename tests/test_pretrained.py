"""The shipped models: the committed registry is whole, and every model loads by name with
torch absent and reproduces its own test data."""

import hashlib
import json
import os
import subprocess
import sys

import pytest

from zoo.cli import DEMO_MODELS
from zoo.registry.index import INDEX, SHIPPED, read_index, version_key

BUDGET = 50e6
r"""Bytes the shipped models may take in git, all together: every published version stays, so
that a pinned name keeps loading; re-publishing every model with its unfamiliarity score took
the total from 25 to 46 MB."""


@pytest.fixture(scope="module")
def index():
    return read_index(SHIPPED)


def test_every_listed_file_is_committed_with_its_sha256(index):
    total = 0
    for name, versions in index["models"].items():
        for version, entry in versions.items():
            folder = SHIPPED / name / version
            on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
            assert on_disk == set(entry["files"]), name
            for path, file in entry["files"].items():
                data = (folder / path).read_bytes()
                assert hashlib.sha256(data).hexdigest() == file["sha256"], f"{name}: {path}"
                assert len(data) == file["bytes"]
                total += len(data)
            assert entry["command"].startswith("zoo reproduce"), name
            assert entry["card"]["nll"] is not None and entry["card"]["log_prob_us"] is not None
    assert (SHIPPED / INDEX).is_file() and total <= BUDGET


def test_the_shipped_models_are_the_cells_of_cells_txt_and_the_demo_flies_two(index):
    cells = [line.split("/") for line in (SHIPPED / "cells.txt").read_text().split()]
    assert set(index["models"]) == {f"{row}.{column}" for _, column, row in cells}
    for table, column, row in cells:
        entry = index["models"][f"{row}.{column}"]
        command = f"zoo reproduce {table} --column {column} --family {row}"
        assert {version["command"] for version in entry.values()} == {command}
    assert set(DEMO_MODELS) <= set(index["models"])


BLOCKED = """
import json, sys

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "safetensors"}:
            raise ImportError(f"{name} is blocked")

sys.meta_path.insert(0, Block())
import numpy as np
import onnx
from onnx import numpy_helper
from zoo.runtime import DensityModel

def read_test_data(folder):
    tensors = {"input": {}, "output": {}}
    for kind in tensors:
        for path in sorted(folder.glob(f"{kind}_*.pb"), key=lambda p: int(p.stem.split("_")[1])):
            proto = onnx.TensorProto()
            proto.ParseFromString(path.read_bytes())
            tensors[kind][proto.name] = numpy_helper.to_array(proto)
    return tensors["input"], tensors["output"]

for name in json.loads(sys.argv[1]):
    model = DensityModel.load(name)
    for graph, session in model.sessions.items():
        entry = model.manifest["graphs"][graph]
        inputs, outputs = read_test_data(model.folder / entry["test_data"])
        got = session.run(list(outputs), inputs)
        for (output, want), have in zip(outputs.items(), got):
            finite = np.isfinite(want)
            assert np.array_equal(have[~finite], want[~finite]), (name, graph, output)
            np.testing.assert_allclose(have[finite], want[finite], rtol=1e-4, atol=1e-4,
                                       err_msg=f"{name} {graph} {output}")
    print(name, len(model.sessions))
print("torch:", any(k.split(".")[0] == "torch" for k in sys.modules))
"""


def test_every_shipped_model_loads_by_name_without_torch_and_gives_its_test_data(index, tmp_path):
    names = sorted(index["models"])
    environment = {**os.environ, "ZOO_CACHE": str(tmp_path / "cache")}
    environment.pop("ZOO_REGISTRY", None)
    result = subprocess.run(
        [sys.executable, "-c", BLOCKED, json.dumps(names)],
        capture_output=True,
        text=True,
        timeout=300,
        env=environment,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert [line.split()[0] for line in lines[:-1]] == names
    assert lines[-1] == "torch: False"


def test_a_shipped_trn_model_trained_short_of_the_search_radius_says_so(index):
    from zoo.registry.catalogue import registry_catalogue, registry_table

    short = []
    for name, versions in index["models"].items():
        for version, entry in versions.items():
            manifest = json.loads((SHIPPED / name / version / "manifest.json").read_text())
            geometry = manifest["dataset"].get("geometry") or {}
            card = entry["card"]
            assert card["max_offset"] == geometry.get("max_offset"), name
            if geometry and geometry["max_offset"] < geometry["search_range"] / 2:
                assert "the learned ±4 px models lose track" in card["caveat"], name
                short.append(name)
            else:
                assert card["caveat"] is None, name
    assert "gmm.trn-synthetic" in short and "gmm.trn-loop" not in short
    table = registry_table(*registry_catalogue(str(SHIPPED)))
    assert "offsets ±4 px: trained on true offsets within ±4 px" in table.caption


def test_every_shipped_models_newest_version_judges_its_conditions(index):
    # The newest version of every model whose density depends on its condition carries the
    # unfamiliarity score, with its threshold, its AUROCs in the card for the TRN models;
    # a fixed Gaussian says it has none.
    for name, versions in index["models"].items():
        newest = max(versions, key=version_key)
        folder = SHIPPED / name / newest
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["format"] == "aleatoric-zoo/export/3", name
        card = (folder / "README.md").read_text()
        assert "## Unfamiliarity" in card, name
        if manifest["family"] == "fixed-gaussian":
            assert manifest["unfamiliarity"] is None and "unfamiliarity" not in manifest["graphs"]
            continue
        entry = manifest["unfamiliarity"]
        assert entry["threshold"] == entry["quantiles"]["val"]["q99"], name
        assert {"unfamiliarity", "encoded_unfamiliarity"} <= set(manifest["graphs"]), name
        if manifest["dataset"].get("geometry"):
            assert "photographs" in versions[newest]["card"]["unfamiliarity_auroc"], name
