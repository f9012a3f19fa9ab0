"""The adapters' extras: a clear line when one is missing, and no torch when they are there."""

import importlib
import subprocess
import sys

import pytest

from zoo.errors import MissingExtra


@pytest.mark.parametrize("package", ["stonesoup", "gtsam"])
def test_without_the_extra_the_import_names_what_to_install(monkeypatch, package):
    for name in [name for name in sys.modules if name.split(".")[0] == package]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, package, None)
    monkeypatch.delitem(sys.modules, f"zoo.estimators.{package}", raising=False)
    with pytest.raises(MissingExtra, match=rf"pip install 'aleatoric-zoo\[{package}\]'"):
        importlib.import_module(f"zoo.estimators.{package}")


def test_the_adapters_need_no_torch_and_zoo_estimators_needs_no_adapter():
    pytest.importorskip("stonesoup", reason="the stonesoup extra is not installed")
    pytest.importorskip("gtsam", reason="the gtsam extra is not installed")
    # Not by blocking torch: scipy.stats, which Stone Soup imports, looks for it.
    code = (
        "import sys\n"
        "import zoo.estimators\n"
        "assert 'gtsam' not in sys.modules and 'stonesoup' not in sys.modules\n"
        "import zoo.estimators.gtsam, zoo.estimators.stonesoup\n"
        "assert 'torch' not in sys.modules and 'onnx' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
