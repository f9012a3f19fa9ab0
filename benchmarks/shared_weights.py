"""One copy of the weights per export: folder size and loaded-model memory, before and after.

For every export folder given (by default every shipped model), the benchmark rebuilds the
export as it was before the weights were stored once (format 1: every graph holding all of its
weights, each graph re-serialised with its external data inlined) and compares:

- the folder's size on disk, both ways;
- the resident memory a fresh process gains by loading the model with :mod:`zoo.runtime`
  (after importing onnxruntime and numpy), both ways, median of three processes each.

    python benchmarks/shared_weights.py [EXPORT ...] [--json FILE]
"""

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import onnx
from rich.console import Console
from rich.table import Table

from zoo.core.files import sha256_file
from zoo.core.machine import describe_machine
from zoo.export.bench import loaded_memory
from zoo.registry.index import SHIPPED, read_index

RESULTS = Path(__file__).parent / "results"


def inline_copy(folder: Path, target: Path) -> Path:
    r"""``folder`` rewritten as a format-1 export: each graph with its weights inside."""
    shutil.copytree(folder, target)
    manifest = json.loads((target / "manifest.json").read_text())
    for graph in manifest["graphs"].values():
        path = target / graph["file"]
        model = onnx.load(str(path))  # reads the external data from weights.bin
        onnx.save_model(model, str(path), save_as_external_data=False)
        graph.pop("initializers", None)
        graph.update(sha256=sha256_file(path), bytes=path.stat().st_size)
    (target / manifest.pop("weights")["file"]).unlink()
    manifest["format"] = "aleatoric-zoo/export/1"
    (target / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return target


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def loaded_memory_bytes(folder: Path) -> int:
    """The median of three fresh processes' resident memory gain from loading ``folder``."""
    return loaded_memory(folder, repeats=3)["loaded_bytes"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("exports", nargs="*", type=Path)
    parser.add_argument("--json", type=Path, default=RESULTS / "shared_weights.json")
    args = parser.parse_args()
    folders = args.exports or [
        SHIPPED / name / max(versions, key=lambda v: tuple(map(int, v.split("."))))
        for name, versions in sorted(read_index(SHIPPED)["models"].items())
    ]
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for folder in folders:
            manifest = json.loads((folder / "manifest.json").read_text())
            inline = inline_copy(folder, Path(scratch) / folder.parent.name / folder.name)
            rows.append(
                {
                    "model": manifest["model_id"],
                    "graphs": len(manifest["graphs"]),
                    "weights_bytes": manifest["weights"]["bytes"],
                    "folder_bytes_before": folder_bytes(inline),
                    "folder_bytes_after": folder_bytes(folder),
                    "loaded_bytes_before": loaded_memory_bytes(inline),
                    "loaded_bytes_after": loaded_memory_bytes(folder),
                }
            )
    table = Table(title="One copy of the weights per export (sizes in MB)")
    for column in ("model", "graphs", "weights", "folder before", "folder after",
                   "loaded before", "loaded after"):  # fmt: skip
        table.add_column(column, justify="left" if column == "model" else "right")
    for row in rows:
        table.add_row(
            row["model"],
            str(row["graphs"]),
            *(
                f"{row[key] / 1e6:.2f}"
                for key in (
                    "weights_bytes",
                    "folder_bytes_before",
                    "folder_bytes_after",
                    "loaded_bytes_before",
                    "loaded_bytes_after",
                )  # fmt: skip
            ),
        )
    total = {
        key: sum(row[key] for row in rows) for key in ("folder_bytes_before", "folder_bytes_after")
    }
    Console().print(table)
    print(f"all folders: {total['folder_bytes_before'] / 1e6:.1f} MB before, "
          f"{total['folder_bytes_after'] / 1e6:.1f} MB after")  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps({"machine": describe_machine(), "rows": rows, "total": total}, indent=2) + "\n"
    )
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
