"""Registries: publish into a folder, pull from it or over HTTP into a verified cache."""

import errno
import http.server
import json
import shutil
import threading

import numpy as np
import pytest
from export_cases import exports

from zoo.cli import run
from zoo.errors import ChecksumError, InputError
from zoo.registry import publish, pull
from zoo.registry.fetch import ENTRY
from zoo.runtime import DensityModel

NAME = "gmm.tiny-k2"


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return exports(tmp_path_factory)[1]["gmm"].folder


@pytest.fixture
def registry(export, tmp_path):
    folder = tmp_path / "registry"
    publish(export, folder, command="zoo train tiny")
    return folder


class _Server:
    r"""A registry folder served over HTTP on 127.0.0.1, counting requests; ``cut`` names a
    file whose transfer stops half-way."""

    def __init__(self, folder):
        self.requests, self.cut = [], None
        server = self

        class Handler(http.server.SimpleHTTPRequestHandler):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, directory=str(folder), **kwargs)

            def log_message(self, *args):
                pass

            def do_GET(self):  # noqa: N802 - the name http.server calls
                server.requests.append(self.path)
                if server.cut and self.path.endswith(server.cut):
                    data = (folder / self.path.lstrip("/")).read_bytes()
                    self.send_response(200)
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data[: len(data) // 2])
                    self.close_connection = True
                    return
                super().do_GET()

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def stop(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(registry):
    served = _Server(registry)
    yield served
    served.stop()


def _probe(folder):
    model = DensityModel.load(folder)
    return model.log_prob(np.zeros((2, 1)), np.zeros((2, 2)))


def test_publish_writes_the_files_and_an_index_with_their_sha256(registry, export):
    index = json.loads((registry / "index.json").read_text())
    entry = index["models"][NAME]["1.0.0"]
    assert entry["command"] == "zoo train tiny" and entry["card"]["family"] == "gmm"
    assert {"manifest.json", "weights.bin", "log_prob.onnx"} <= set(entry["files"])
    assert entry["bytes"] == sum(f["bytes"] for f in entry["files"].values())
    copied = registry / NAME / "1.0.0"
    for path in entry["files"]:
        assert (copied / path).read_bytes() == (export / path).read_bytes()


def test_pull_over_http_caches_once_and_then_asks_nothing(server, tmp_path, export):
    cache = tmp_path / "cache"
    folder = pull(NAME, registry=server.url, cache=cache)
    assert folder == cache / NAME / "1.0.0" and (folder / ENTRY).is_file()
    np.testing.assert_array_equal(_probe(folder), _probe(export))
    asked = len(server.requests)
    assert asked > 3
    assert pull(NAME, registry=server.url, cache=cache) == folder
    assert pull(f"{NAME}@1.0.0", registry=server.url, cache=cache) == folder
    assert len(server.requests) == asked
    # Nothing but the model's folder: no partial left behind.
    assert [p.name for p in (cache / NAME).iterdir()] == ["1.0.0"]


def test_a_tampered_file_is_refused_and_nothing_is_cached(server, registry, tmp_path):
    weights = registry / NAME / "1.0.0" / "weights.bin"
    data = bytearray(weights.read_bytes())
    data[100] ^= 1
    weights.write_bytes(bytes(data))
    cache = tmp_path / "cache"
    with pytest.raises(ChecksumError, match="does not match its sha256 in the index: refused"):
        pull(NAME, registry=server.url, cache=cache)
    assert not any((cache / NAME).iterdir())
    with pytest.raises(ChecksumError, match="refused"):
        pull(NAME, registry=registry, cache=cache)
    assert not any((cache / NAME).iterdir())


def test_an_interrupted_transfer_leaves_no_file(server, tmp_path):
    server.cut = "weights.bin"
    cache = tmp_path / "cache"
    with pytest.raises(InputError, match="nothing was cached"):
        pull(NAME, registry=server.url, cache=cache)
    assert [p for p in cache.rglob("*") if p.is_file()] == []
    server.cut = None
    assert (pull(NAME, registry=server.url, cache=cache) / "weights.bin").is_file()


def test_an_unreachable_registry_falls_back_to_the_cache(server, tmp_path):
    cache = tmp_path / "cache"
    folder = pull(NAME, registry=server.url, cache=cache)
    server.stop()
    with pytest.warns(UserWarning, match=rf"cannot be reached.*using the cached copy of {NAME}"):
        assert pull(NAME, registry=server.url, cache=cache, force=True) == folder
    with pytest.raises(InputError, match=f"registry {server.url} cannot be reached"):
        pull(NAME, registry=server.url, cache=tmp_path / "empty")


def test_a_damaged_cache_is_refused_and_force_fetches_again(registry, tmp_path):
    cache = tmp_path / "cache"
    folder = pull(NAME, registry=registry, cache=cache)
    (folder / "log_prob.onnx").write_bytes(b"not a graph")
    with pytest.raises(ChecksumError, match="cached copy .* is damaged.*--force"):
        pull(NAME, registry=registry, cache=cache)
    assert pull(NAME, registry=registry, cache=cache, force=True) == folder
    assert _probe(folder).shape == (2,)


def test_a_full_disk_mid_pull_leaves_nothing(registry, tmp_path, monkeypatch):
    copied, real = [], shutil.copyfile

    def copyfile(source, target):
        if copied:
            raise OSError(errno.ENOSPC, "No space left on device")
        copied.append(real(source, target))

    monkeypatch.setattr("zoo.registry.fetch.shutil.copyfile", copyfile)
    cache = tmp_path / "cache"
    with pytest.raises(InputError, match="No space left on device; nothing was cached"):
        pull(NAME, registry=registry, cache=cache)
    assert [p for p in cache.rglob("*") if p.is_file()] == []


def test_versions_names_and_publishing_a_changed_version(registry, export, tmp_path):
    cache = tmp_path / "cache"
    # The same files again are no change; other files under the version are refused.
    assert publish(export, registry)["files"] == publish(export, registry)["files"]
    changed = tmp_path / "changed"
    shutil.copytree(export, changed)
    (changed / "README.md").write_text("another card\n")
    before = (registry / "index.json").read_text()
    with pytest.raises(InputError, match="published .* with other files .*README.md"):
        publish(changed, registry)
    assert (registry / "index.json").read_text() == before
    publish(changed, registry, version="1.1.0")
    assert pull(NAME, registry=registry, cache=cache).name == "1.1.0"
    assert pull(f"{NAME}@1.0.0", registry=registry, cache=cache).name == "1.0.0"
    with pytest.raises(InputError, match=r"no model 'gmm\.tiny-k3' .* closest: gmm\.tiny-k2"):
        pull("gmm.tiny-k3", registry=registry, cache=cache)
    with pytest.raises(InputError, match="has no version 2.0.0 .* versions: 1.0.0, 1.1.0"):
        pull(f"{NAME}@2.0.0", registry=registry, cache=cache)
    with pytest.raises(InputError, match="a version is MAJOR.MINOR.PATCH"):
        pull(f"{NAME}@latest", registry=registry, cache=cache)


def test_load_and_the_command_line_take_names(registry, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ZOO_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ZOO_REGISTRY", str(registry))
    monkeypatch.chdir(tmp_path)
    model = DensityModel.load(NAME)
    assert model.folder == tmp_path / "cache" / NAME / "1.0.0"
    with pytest.raises(InputError, match="gmm.tiny is not an export folder, and there is no"):
        DensityModel.load("gmm.tiny")
    assert run(["models"]) == 0
    listed = capsys.readouterr().out
    assert NAME in listed and "1.0.0" in listed
    assert run(["pull", "gmm.tiny-k9"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "closest: gmm.tiny-k2" in error
    assert run(["bench", NAME, "--seconds", "0.001", "--no-torch"]) == 0
    bench = json.loads((tmp_path / "runs" / "bench" / f"{NAME}.json").read_text())
    assert bench["model_id"] == NAME
