"""The import rule of the layout: the torch-free half never imports torch, onnx or the torch half,
and no package imports one above it (docs/architecture.md)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ZOO = Path(__file__).resolve().parent.parent / "zoo"

LAYERS = {
    "errors": 0,
    "core": 0,
    "sim": 1,
    "trn": 1,
    "data": 2,
    "metrics": 2,
    "runtime": 3,
    "registry": 3,
    "estimators": 4,
    "models": 5,
    "training": 6,
    "export": 7,
    "reproduce": 8,
    "cli": 9,
    "__main__": 10,
}
r"""Each package of :mod:`zoo` by layer: a package imports its own layer and those below."""

TORCH_FREE = {name for name, layer in LAYERS.items() if layer <= LAYERS["estimators"]}
TORCH_LIBRARIES = {"torch", "onnx", "onnxscript", "onnxslim", "safetensors"}
MODULES = sorted(ZOO.rglob("*.py"))


def _package(path: Path) -> str:
    parts = path.relative_to(ZOO).with_suffix("").parts
    return parts[0]


def _imports(path: Path) -> list[tuple[int, str]]:
    r"""Every module the file imports, at any depth (a lazy import inside a function counts)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def test_every_package_has_a_layer():
    packages = {_package(path) for path in MODULES} - {"__init__"}
    assert packages <= set(LAYERS), f"give {sorted(packages - set(LAYERS))} a layer in LAYERS"


@pytest.mark.parametrize("path", MODULES, ids=lambda path: str(path.relative_to(ZOO.parent)))
def test_imports_follow_the_layers(path: Path):
    package = _package(path)
    if package == "__init__":
        package = "core"
    where = path.relative_to(ZOO.parent)
    for line, module in _imports(path):
        parts = module.split(".")
        if package in TORCH_FREE and parts[0] in TORCH_LIBRARIES:
            pytest.fail(
                f"{where}:{line} imports {parts[0]}: {package} is in the torch-free half; move "
                "the code to zoo.models, zoo.training or zoo.export"
            )
        if parts[0] != "zoo" or len(parts) < 2 or parts[1] == package:
            continue
        imported = parts[1]
        if LAYERS[imported] > LAYERS[package]:
            half = "the torch half" if imported not in TORCH_FREE else f"layer {LAYERS[imported]}"
            pytest.fail(
                f"{where}:{line} imports zoo.{imported} ({half}) from zoo.{package} (layer "
                f"{LAYERS[package]}): an import may only go down (docs/architecture.md)"
            )


def test_the_command_line_and_the_torch_free_half_load_without_torch():
    packages = sorted(TORCH_FREE - {"errors", "core"}) + ["cli"]
    code = (
        "import sys, importlib\n"
        f"for name in {packages!r}:\n"
        "    importlib.import_module('zoo.' + name)\n"
        f"torch = {sorted(TORCH_LIBRARIES)!r}\n"
        "print(','.join(sorted({m.split('.')[0] for m in sys.modules} & set(torch))))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "", f"importing them loaded {result.stdout.strip()}"
