r"""An export of an earlier format to this one, without its run: the unfamiliarity score added.

The score (:mod:`zoo.export.unfamiliarity`) needs only the exported ``encode`` graph and the
rows the model was trained on, so a shipped model whose run is gone gains it from its dataset,
rebuilt from its recipe. The dataset must be the model's: the same name, version and recipe
hash, and, where the export records it, the same range of training conditions to within
float32 rounding (:data:`ROWS_RTOL`). Its manifest's sha256 may differ: the simulator's float32
arithmetic rounds differently with other builds of its numerical libraries (a rebuilt
trn-loop@3.0.0's conditions differ from the shipped model's by up to 2e-6 relative), and the
shards' bytes with it. Every existing graph is kept and must give its
test data's outputs bit for bit after its weights are stored again with the new graphs'.
"""

__all__ = ["ROWS_RTOL", "upgrade_export"]

import json
import shutil
from pathlib import Path

import numpy as np

from zoo.core.claim import CLAIM, claim
from zoo.data.dataset import resolve_dataset
from zoo.errors import InputError
from zoo.export.exporter import (
    ExportResult,
    _install,
    _prepare,
    _share,
    condition_range,
)
from zoo.core.files import write_json
from zoo.export.unfamiliarity import export_score
from zoo.registry.card import README, replace_unfamiliarity_section
from zoo.runtime.model import EXPORT_FORMAT, MANIFEST, DensityModel

ROWS_RTOL = 1e-5
r"""How far, relative, a rebuilt dataset's range of training conditions may differ from the
export's record: float32 rounding; another recipe's differs by far more."""


def _dataset(manifest: dict, root: Path) -> Path:
    r"""The folder of the export's own dataset under ``root``.

    Raises:
        InputError: It is missing or is built from another recipe.
    """
    recorded = manifest.get("dataset", {})
    identifier = recorded.get("identifier")
    if identifier is None:
        raise InputError(f"{manifest['model_id']}'s manifest names no dataset to fit the score on")
    folder = resolve_dataset(identifier, root)
    if not (folder / "manifest.json").is_file():
        raise InputError(
            f"{identifier} is not built under {root}; build it with zoo build-data first"
        )
    built = json.loads((folder / "manifest.json").read_text())
    if built.get("recipe_hash") != recorded.get("recipe_hash"):
        raise InputError(f"{folder} is {identifier} from another recipe than the model's")
    return folder


def _same_rows(manifest: dict, folder: Path) -> None:
    r"""Refuses a dataset whose training conditions span another range than the export's."""
    recorded = manifest.get("condition_range")
    if recorded is None:
        return
    rebuilt = condition_range(folder, recorded["image"])
    for key in ("lower", "upper", "std"):
        if not np.allclose(rebuilt[key], recorded[key], rtol=ROWS_RTOL, atol=ROWS_RTOL):
            raise InputError(
                f"{folder}'s training conditions are not the ones {manifest['model_id']} was "
                f"trained on (their {key} differs); rebuild the dataset from its recipe"
            )


def upgrade_export(
    folder: Path, out: Path | None = None, root: Path = Path("datasets")
) -> ExportResult:
    r"""Writes ``folder``'s export in this version's format, with the unfamiliarity score
    fitted on its dataset under ``root``.

    Arguments:
        folder: An export folder, of any readable format.
        out: The new export folder; ``folder`` itself by default, replaced only when done.
        root: The folder of built datasets.

    Raises:
        InputError: ``folder`` is not an export, or its dataset is missing or another build.
        ChecksumError: A file of ``folder`` does not match its manifest.
        ParityError: A graph changed, or the score's graphs do not reproduce it.
    """
    folder = Path(folder)
    out = folder if out is None else Path(out)
    # Loading checks the manifest and every file's sha256.
    manifest = DensityModel.load(folder).manifest
    if "encode" not in manifest["graphs"]:
        raise InputError(f"{folder} has no encode graph; export its run again")
    data = None if manifest["family"] == "fixed-gaussian" else _dataset(manifest, root)
    if data is not None:
        _same_rows(manifest, data)
    with claim(out.parent, "zoo export", name=f"{CLAIM}-{out.name}"):
        partial = _prepare(out)
        try:
            shutil.copytree(folder, partial, dirs_exist_ok=True)
            graphs = dict(manifest["graphs"])
            for name in ("unfamiliarity", "encoded_unfamiliarity"):
                graphs.pop(name, None)
            manifest = {**manifest, "format": EXPORT_FORMAT, "unfamiliarity": None}
            if data is not None:
                score_graphs, manifest["unfamiliarity"] = export_score(
                    partial, manifest, _widths(manifest), data
                )
                graphs.update(score_graphs)
            manifest.pop("graphs")
            manifest.pop("weights", None)
            manifest = {**manifest, "weights": _share(partial, graphs), "graphs": graphs}
            write_json(partial / MANIFEST, manifest)
            readme = partial / README
            if readme.is_file():
                readme.write_text(replace_unfamiliarity_section(readme.read_text(), manifest))
            _install(partial, out)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
    return ExportResult(out, manifest)


def _widths(manifest: dict) -> list[int]:
    r"""The members' feature widths of the export's ``encode``: an ensemble's are its members'
    side by side, equal where its members are alike (one family, one set of
    hyper-parameters).

    Raises:
        InputError: An ensemble of members unlike each other, whose widths the manifest does
            not record.
    """
    width = int(manifest["graphs"]["encode"]["outputs"][0]["shape"][1])
    if manifest["family"] != "ensemble":
        return [width]
    members = manifest.get("hyperparameters", {}).get("members") or []
    if not members or any(member != members[0] for member in members) or width % len(members):
        raise InputError(
            f"{manifest['model_id']} is an ensemble of members unlike each other, whose "
            "feature widths its manifest does not record; export it again from its run"
        )
    return [width // len(members)] * len(members)
