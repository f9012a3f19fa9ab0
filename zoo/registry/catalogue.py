r"""``zoo models``: the exported models under a folder, a line each, from their own files.

Each export folder's ``manifest.json`` gives the model, family, data and shapes; its
``README.md`` (the model card of ``zoo card --export``) the measured test NLL; its
``bench.json`` (``zoo bench``) the batch-1 latency of ``log_prob``. Folders without a card or a
bench leave those columns empty.
"""

__all__ = [
    "catalogue",
    "catalogue_table",
    "describe_export",
    "registry_catalogue",
    "registry_table",
]

import json
import re
from pathlib import Path
from typing import Any

from zoo.errors import InputError
from zoo.registry.card import AUROC_TESTS
from zoo.runtime.model import MANIFEST, check_manifest
from zoo.trn import training_offsets_caveat

# The NLL entry of a card's model-index, as zoo.registry.card writes it.
_NLL = re.compile(r"\{type: nll, value: ([^,]+),")
_AUROC = {
    key: re.compile(rf"^\| {re.escape(test)} \| ([0-9.]+) \|$", re.MULTILINE)
    for key, test in AUROC_TESTS.items()
}


def describe_export(folder: Path) -> dict[str, Any] | None:
    r"""One export folder's line: model, family, dataset, shapes, test NLL and the
    unfamiliarity score's AUROCs (from its card), batch-1 ``log_prob`` latency (from its
    bench), and the caveat of a TRN model trained on offsets short of its search radius;
    ``None`` if it is not an export folder."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        check_manifest(manifest)
    except (OSError, ValueError, InputError):
        return None
    geometry = manifest.get("dataset", {}).get("geometry") or {}
    row = {
        "folder": str(folder),
        "model_id": manifest["model_id"],
        "family": manifest["family"],
        "dataset": manifest.get("dataset", {}).get("identifier"),
        "K": manifest["K"],
        "condition_shape": manifest["condition_shape"],
        "nll": None,
        "log_prob_us": None,
        "max_offset": geometry.get("max_offset"),
        "caveat": training_offsets_caveat(geometry),
        "unfamiliarity_auroc": None,
    }
    try:
        card = (folder / "README.md").read_text()
    except OSError:
        card = ""
    found = _NLL.search(card)
    row["nll"] = float(found.group(1)) if found else None
    matches = {key: pattern.search(card) for key, pattern in _AUROC.items()}
    row["unfamiliarity_auroc"] = {
        key: float(match.group(1)) for key, match in matches.items() if match
    } or None
    try:
        bench = json.loads((folder / "bench.json").read_text())
        graph = next(g for g in bench["graphs"] if g["graph"] == "log_prob")
        row["log_prob_us"] = graph["batch1"]["onnxruntime"]["median_us"]
    except (OSError, ValueError, KeyError, StopIteration):
        pass
    return row


def catalogue(root: Path) -> list[dict[str, Any]]:
    r"""The export folders under ``root``, at any depth (``zoo reproduce`` puts each in its
    cell's folder), or ``root`` itself; sorted by model id.

    Raises:
        InputError: ``root`` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root} is not a folder")
    rows = [
        row
        for manifest in sorted(root.rglob(MANIFEST))
        if (row := describe_export(manifest.parent))
    ]
    return sorted(rows, key=lambda row: row["model_id"])


def catalogue_table(rows: list[dict[str, Any]], root: Path) -> Any:
    r"""A :class:`rich.table.Table` of :func:`catalogue`'s rows."""
    from rich.table import Table

    table = Table(title=f"{len(rows)} exported models under {root}")
    columns = (
        "model",
        "family",
        "dataset",
        "K",
        "condition",
        "offsets",
        "test NLL",
        "log_prob µs",
        "unfamiliar AUROC",
    )
    for column in columns:
        # Ids fold rather than end in an ellipsis: a list of models is read to find one.
        table.add_column(
            column, justify="right" if column in ("K", "test NLL") else "left", overflow="fold"
        )
    for row in rows:
        table.add_row(
            row["model_id"],
            row["family"],
            row["dataset"] or "",
            str(row["K"]),
            "×".join(map(str, row["condition_shape"])),
            _offsets(row),
            f"{row['nll']:.4f}" if row["nll"] is not None else "",
            f"{row['log_prob_us']:.1f}" if row["log_prob_us"] is not None else "",
            _aurocs(row),
        )
    table.caption = _caveats(rows)
    return table


def _aurocs(row: dict[str, Any]) -> str:
    r"""The unfamiliarity score's AUROCs from a model's card, held-out terrain / photographs /
    offsets beyond 4 px, ``–`` for a test not measured: ``0.52/0.75/–``; empty without any."""
    found = row.get("unfamiliarity_auroc") or {}
    if not found:
        return ""
    return "/".join(f"{found[key]:.2f}" if key in found else "–" for key in AUROC_TESTS)


def _offsets(row: dict[str, Any]) -> str:
    r"""The true offsets of a TRN model's training surfaces, ``±4 px``; empty for others."""
    return f"±{row['max_offset']:g} px" if row.get("max_offset") is not None else ""


def _caveats(rows: list[dict[str, Any]]) -> str | None:
    r"""Each distinct caveat of the rows once, after the offsets it is about."""
    caveats = {_offsets(row): row["caveat"] for row in rows if row.get("caveat")}
    return "\n".join(f"offsets {offsets}: {line}" for offsets, line in caveats.items()) or None


def registry_catalogue(
    registry: str | None = None, cache: Path | None = None
) -> tuple[str, list[dict[str, Any]]]:
    r"""The newest version of every model of a registry, with its card's summary, size and
    the versions in the cache; where the registry cannot be reached, the cached models, with a
    warning.

    Returns:
        The registry's name and its rows, sorted by name.
    """
    import warnings

    from zoo.registry import RegistryUnreachable, cache_root, cached_versions, read_index
    from zoo.registry.fetch import ENTRY
    from zoo.registry.index import default_registry, version_key

    where = str(registry if registry is not None else default_registry())
    cache = cache if cache is not None else cache_root()
    try:
        models = read_index(where)["models"]
    except RegistryUnreachable as error:
        warnings.warn(f"{error}; listing the cached models only", stacklevel=2)
        models = {}
        for folder in sorted(cache.glob(f"*/*/{ENTRY}")):
            entry = json.loads(folder.read_text())
            models.setdefault(folder.parent.parent.name, {})[folder.parent.name] = entry
    rows = []
    for name, versions in sorted(models.items()):
        newest = max(versions, key=version_key)
        entry = versions[newest]
        rows.append(
            {
                **entry.get("card", {}),
                "model_id": name,
                "version": newest,
                "bytes": entry.get("bytes"),
                "cached": cached_versions(name, cache),
            }
        )
    return where, rows


def registry_table(where: str, rows: list[dict[str, Any]]) -> Any:
    r"""A :class:`rich.table.Table` of :func:`registry_catalogue`'s rows."""
    from rich.table import Table

    table = Table(title=f"{len(rows)} models in {where}")
    # A name is read to be typed: whole on one line, the other columns fold around it.
    table.add_column("model", no_wrap=True)
    for column in ("K", "condition", "offsets", "NLL", "µs", "AUROC", "MB", "cached"):
        numeric = column in ("K", "NLL", "µs", "MB")
        table.add_column(column, justify="right" if numeric else "left", overflow="fold")
    for row in rows:
        table.add_row(
            f"{row['model_id']}@{row['version']}",
            str(row.get("K", "")),
            "×".join(map(str, row.get("condition_shape", ()))),
            _offsets(row),
            f"{row['nll']:.3f}" if row.get("nll") is not None else "",
            f"{row['log_prob_us']:.0f}" if row.get("log_prob_us") is not None else "",
            _aurocs(row),
            f"{row['bytes'] / 1e6:.1f}" if row.get("bytes") else "",
            ", ".join(row["cached"]) or "no",
        )
    legend = (
        "model: family.dataset@version; NLL: test NLL (nats) from its card; µs: batch-1 "
        "log_prob from its bench.json; AUROC: its unfamiliarity score's from its card, "
        "water held out / photographs / offsets beyond 4 px (benchmarks/unfamiliarity.py)"
    )
    caveats = _caveats(rows)
    table.caption = legend + (f"\n{caveats}" if caveats else "")
    return table
