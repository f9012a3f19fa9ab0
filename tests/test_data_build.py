"""Building shards: contracts, truth, determinism, resume, refusal and corruption."""

import json
import multiprocessing
import pickle

import h5py
import numpy as np
import pytest

from zoo.core.files import sha256_file
from zoo.data import Dataset, build_dataset, load_recipe
from zoo.errors import ChecksumError, InputError
from zoo.sim import MMSGED

SOURCES = [
    ("sged-scalar", 1, "modes = 3"),
    ("sged-scalar", 2, "modes = 2"),
    ("sged-param", 2, ""),
    ("sged-image", 2, "image_size = 8"),
]


def _files(folder):
    return {path.name: sha256_file(path) for path in sorted(folder.iterdir()) if path.is_file()}


@pytest.mark.parametrize(("source", "K", "simulator"), SOURCES)
def test_shards_follow_the_contract(tiny_recipe, tmp_path, source, K, simulator):
    recipe = load_recipe(tiny_recipe(source=source, K=K, simulator=simulator))
    result = build_dataset(recipe, root=tmp_path / "out", progress=False)
    assert result.complete and result.written == 3 + 1 + 1
    manifest = json.loads((result.folder / "manifest.json").read_text())
    assert manifest["name"] == "tiny" and manifest["recipe_hash"] == recipe.hash
    assert [s["file"] for s in manifest["splits"]["train"]["shards"]] == [
        "train-00000-of-00003.h5",
        "train-00001-of-00003.h5",
        "train-00002-of-00003.h5",
    ]
    assert manifest["rows"] == 750
    for split in manifest["splits"].values():
        for shard in split["shards"]:
            assert sha256_file(result.folder / shard["file"]) == shard["sha256"]
    with h5py.File(result.folder / "train-00002-of-00003.h5") as file:
        assert file.attrs["split"] == "train" and file.attrs["shard_index"] == 2
        assert file["condition"].dtype == np.float32 and file["residual"].shape == (100, K)
        assert file["condition"].shape == (100, *manifest["condition_shape"])
        assert file["residual"].compression == "gzip" and file["residual"].shuffle
        assert set(file["truth"]) == {
            "weight", "loc", "scale", "skew", "kurtosis", "rotation", "log_prob"
        }  # fmt: skip
    assert (result.folder / "card.md").read_text().startswith("---\nname: tiny\n")


@pytest.mark.parametrize(("source", "K", "simulator"), SOURCES)
def test_truth_log_prob_is_the_density_of_the_stored_residual(
    tiny_recipe, tmp_path, source, K, simulator
):
    recipe = load_recipe(tiny_recipe(source=source, K=K, simulator=simulator))
    data = Dataset.open(build_dataset(recipe, root=tmp_path, progress=False).folder)
    arrays = data.split("test").load(truth=True)
    density = MMSGED.from_truth(arrays)
    expected = density.log_prob(arrays["residual"].astype(np.float64))
    np.testing.assert_allclose(arrays["log_prob"], expected, rtol=1e-10, atol=1e-10)
    true_nll = data.manifest["splits"]["test"]["true_nll"]
    assert true_nll["mean"] == pytest.approx(-arrays["log_prob"].mean(), rel=1e-12)
    standard_error = arrays["log_prob"].std(ddof=1) / np.sqrt(len(arrays["log_prob"]))
    assert true_nll["standard_error"] == pytest.approx(standard_error, rel=1e-9)
    # The splits are different draws, not copies of one another.
    assert not np.array_equal(data.split("val").load()["residual"][:10], arrays["residual"][:10])


def test_output_does_not_depend_on_workers_or_shard_jobs(tiny_recipe, tmp_path):
    recipe = load_recipe(tiny_recipe(train=900))
    one = build_dataset(recipe, root=tmp_path / "one", workers=1, progress=False)
    two = build_dataset(recipe, root=tmp_path / "two", workers=2, progress=False)
    first = build_dataset(recipe, root=tmp_path / "jobs", shard=(0, 2), progress=False)
    assert not first.complete and not (first.folder / "manifest.json").exists()
    last = build_dataset(recipe, root=tmp_path / "jobs", shard=(1, 2), progress=False)
    assert last.complete
    assert _files(one.folder) == _files(two.folder) == _files(last.folder)


def test_resume_keeps_finished_shards(tiny_recipe, tmp_path):
    recipe = load_recipe(tiny_recipe())
    reference = _files(build_dataset(recipe, root=tmp_path / "ref", progress=False).folder)
    # An interrupted build: one shard job done, a half-written shard left behind.
    partial = build_dataset(recipe, root=tmp_path / "out", shard=(0, 3), progress=False)
    kept = {p.name: p.stat().st_mtime_ns for p in partial.folder.glob("*.h5")}
    (partial.folder / "val-00000-of-00001.h5.partial-999").write_bytes(b"half")
    resumed = build_dataset(recipe, root=tmp_path / "out", progress=False)
    assert resumed.complete and resumed.skipped == len(kept)
    assert {
        p.name: p.stat().st_mtime_ns for p in resumed.folder.glob("*.h5") if p.name in kept
    } == kept
    assert _files(resumed.folder) == reference
    again = build_dataset(recipe, root=tmp_path / "out", progress=False)
    assert again.written == 0 and _files(again.folder) == reference


def test_a_different_recipe_for_the_same_version_is_refused(tiny_recipe, tmp_path):
    built = build_dataset(load_recipe(tiny_recipe()), root=tmp_path / "out", progress=False)
    before = _files(built.folder)
    changed = load_recipe(tiny_recipe(simulator="modes = 3"))
    with pytest.raises(InputError, match="different recipe"):
        build_dataset(changed, root=tmp_path / "out", progress=False)
    assert _files(built.folder) == before
    replaced = build_dataset(changed, root=tmp_path / "out", force=True, progress=False)
    assert (
        json.loads((replaced.folder / "manifest.json").read_text())["recipe_hash"] == changed.hash
    )


def test_corrupt_shard_is_detected_and_never_overwritten(tiny_recipe, tmp_path):
    built = build_dataset(load_recipe(tiny_recipe()), root=tmp_path, progress=False)
    shard = built.folder / "train-00001-of-00003.h5"
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="train-00001-of-00003.h5"):
        Dataset.open(built.folder)
    with pytest.raises(InputError, match="does not match its manifest"):
        build_dataset(load_recipe(tiny_recipe()), root=tmp_path, progress=False)
    assert shard.read_bytes() == bytes(data)


def test_unwritable_output_folder(tiny_recipe, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="cannot write output folder"):
        build_dataset(load_recipe(tiny_recipe()), root=blocker, progress=False)
    assert blocker.read_text() == "not a folder"


def test_bad_shard_job_and_workers(tiny_recipe, tmp_path):
    recipe = load_recipe(tiny_recipe())
    with pytest.raises(InputError, match="shard job 2/2"):
        build_dataset(recipe, root=tmp_path, shard=(2, 2), progress=False)
    with pytest.raises(InputError, match="workers"):
        build_dataset(recipe, root=tmp_path, workers=0, progress=False)
    assert not (tmp_path / "tiny").exists()


def _first_row(split):
    return split[0][1].tolist()


def test_reader_rows_agree_and_survive_pickle_and_fork(tiny_recipe, tmp_path):
    data = Dataset.open(
        build_dataset(load_recipe(tiny_recipe()), root=tmp_path, progress=False).folder
    )
    train = data.split("train")
    arrays = train.load()
    assert len(train) == len(arrays["residual"]) == 500
    for index in (0, 199, 200, 499, -1):
        condition, residual = train[index]
        np.testing.assert_array_equal(residual, arrays["residual"][index])
        np.testing.assert_array_equal(condition, arrays["condition"][index])
    with pytest.raises(IndexError):
        train[500]
    assert pickle.loads(pickle.dumps(train))[250][1].tolist() == arrays["residual"][250].tolist()
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply(_first_row, (train,)) == arrays["residual"][0].tolist()
    assert data.bounds[0].tolist() == [-4.0, -4.0]
    with pytest.raises(InputError, match="unknown split"):
        data.split("holdout")


def test_open_by_name_and_version(tiny_recipe, tmp_path):
    build_dataset(load_recipe(tiny_recipe()), root=tmp_path, progress=False)
    assert Dataset.open("tiny@1.0.0", root=tmp_path).identifier == "tiny@1.0.0"
    with pytest.raises(InputError, match="does not exist"):
        Dataset.open("tiny@9.9.9", root=tmp_path)
    unfinished = build_dataset(
        load_recipe(tiny_recipe(name="half")), root=tmp_path, shard=(0, 2), progress=False
    )
    with pytest.raises(InputError, match="unfinished"):
        Dataset.open(unfinished.folder)
