"""Tiny trained runs of every family and their exports, built once per test session.

Export traces every graph with the dynamo exporter (seconds each, in one thread), so the test
modules of the export, the runtime and the bench share one set of exports through
:func:`exports`, made by two processes. Under pytest-xdist the workers of a session share it
too: the first to ask builds it under a lock, the others wait and read what it built.
"""

import fcntl
import functools
import json
import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from zoo.data import build_dataset
from zoo.data.recipe import parse_recipe
from zoo.export import export_run
from zoo.training.train import TrainConfig, train


def _recipe(name, K, source="sged-scalar", simulator=None):
    return {
        "name": name,
        "version": "1.0.0",
        "source": source,
        "seed": 5,
        "K": K,
        "shard_rows": 600,
        "bounds": [-4.0, 4.0],
        "splits": {"train": 600, "val": 200, "test": 100},
        "simulator": simulator or {"modes": 2},
    }


DATASETS = {
    "k2": _recipe("tiny-k2", 2),
    "k1": _recipe("tiny-k1", 1),
    "image": _recipe("tiny-image", 2, "sged-image", {"image_size": 8}),
}
SMALL = {"width": 16, "depth": 1}
CASES = {
    # case: (dataset, family, hyper-parameters)
    "fixed-gaussian": ("k2", "fixed-gaussian", {"background": True}),
    "gaussian": ("k2", "gaussian", SMALL),
    "gmm": ("k2", "gmm", {**SMALL, "components": 3, "background": True}),
    "discretized": ("k2", "discretized", {**SMALL, "bins": 16}),
    "flow": ("k2", "flow", {**SMALL, "transforms": 2, "hidden": 16}),
    "flow-spline": ("k2", "flow", {**SMALL, "transforms": 2, "hidden": 16, "coupling": "spline"}),
    "flow-k1": ("k1", "flow", {**SMALL, "transforms": 2, "bins": 8}),
    "gmm-image": ("image", "gmm", {**SMALL, "components": 2}),
    "sged-mixture": ("k2", "sged-mixture", {**SMALL, "components": 2, "background": True}),
}
COMMON = {"log_prob", "grid_log_prob", "set_log_prob", "encode", "encoded_set_log_prob", "sample"}
# Every family whose density depends on its condition carries the unfamiliarity score.
COMMON |= {"unfamiliarity", "encoded_unfamiliarity"}
GRAPHS = {
    "fixed-gaussian": (COMMON - {"unfamiliarity", "encoded_unfamiliarity"}) | {"params"},
    "gaussian": COMMON | {"params"},
    "gmm": COMMON | {"params"},
    "discretized": COMMON | {"bin_probs"},
    "flow": COMMON,
    "sged-mixture": (COMMON - {"sample"}) | {"params"},
}
FAST = TrainConfig(max_epochs=2, batch_size=200, learning_rate=3e-3, warmup_epochs=1)


def _export(run, out):
    torch.set_num_threads(1)
    return export_run(run, out)


@functools.cache
def _exports(root):
    root = Path(root)
    folders = {
        key: build_dataset(parse_recipe(recipe), root=root / "data", progress=False).folder
        for key, recipe in DATASETS.items()
    }
    for case, (dataset, family, options) in CASES.items():
        train(folders[dataset], family, out=root / "runs" / case, config=FAST,
              hyperparameters=options, progress=False)  # fmt: skip
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=context) as pool:
        futures = {
            case: pool.submit(_export, root / "runs" / case, root / "export" / case)
            for case in CASES
        }
        exported = {case: future.result() for case, future in futures.items()}
    return folders, exported


@functools.cache
def _shared_exports(root):
    root = Path(root)
    built = root / "built.pickle"
    with open(root.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not built.exists():
            built.write_bytes(pickle.dumps(_exports(str(root))))
    return pickle.loads(built.read_bytes())


def exports(tmp_path_factory):
    """The built datasets and the export of every case, made on first use."""
    base = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:
        # The workers' temporary folders share their parent, the session's.
        return _shared_exports(str(base.parent / "exports"))
    return _exports(str(base / "exports"))


def rewrite_manifest(folder, change):
    r"""Applies ``change`` to the manifest of export ``folder`` in place: an export of another
    kind, for the tests of what the runtime makes of it."""
    manifest = json.loads((folder / "manifest.json").read_text())
    change(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))
