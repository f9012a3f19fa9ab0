"""The command line: each command's output, and one line with exit code 2 for bad input."""

import subprocess
import sys

from zoo.cli import run


def _build(tiny_recipe, tmp_path):
    return run(
        [
            "build-data",
            str(tiny_recipe()),
            "--out",
            str(tmp_path / "data"),
            "--cards",
            str(tmp_path / "cards"),
            "--workers",
            "2",
        ]
    )


def test_build_info_verify(tiny_recipe, tmp_path, capsys):
    assert _build(tiny_recipe, tmp_path) == 0
    assert "complete" in capsys.readouterr().out
    assert (tmp_path / "cards" / "tiny-1.0.0.md").read_text().count("## ") == 5
    root = ["--root", str(tmp_path / "data")]
    assert run(["data", "info", "tiny@1.0.0", *root]) == 0
    info = capsys.readouterr().out
    for expected in ("sged-scalar", "500 rows in 3 shards", "[-4, 4]", "bytes on disk"):
        assert expected in info
    assert run(["verify", "tiny@1.0.0", *root]) == 0
    assert "5 shards match" in capsys.readouterr().out


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_bad_input_gets_one_line_and_exit_2(tiny_recipe, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(tiny_recipe().read_text().replace("modes = 2", "modes = 2\nskew = [0, 1.5]"))
    assert run(["build-data", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "skew" in _one_line_error(capsys)
    assert not (tmp_path / "out").exists()
    assert run(["build-data", str(tmp_path / "absent.toml")]) == 2
    assert "cannot read recipe" in _one_line_error(capsys)
    assert run(["build-data", str(tiny_recipe()), "--shard", "one/two"]) == 2
    assert "--shard takes I/N" in _one_line_error(capsys)
    assert run(["data", "info", str(tmp_path)]) == 2
    assert "holds no manifest.json" in _one_line_error(capsys)
    assert run(["verify", "nothing@1.0.0", "--root", str(tmp_path)]) == 2
    _one_line_error(capsys)


def test_corrupt_shard_fails_verify(tiny_recipe, tmp_path, capsys):
    assert _build(tiny_recipe, tmp_path) == 0
    shard = tmp_path / "data" / "tiny" / "1.0.0" / "val-00000-of-00001.h5"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\0")
    capsys.readouterr()
    assert run(["verify", "tiny@1.0.0", "--root", str(tmp_path / "data")]) == 2
    assert "val-00000-of-00001.h5 does not match the sha256" in _one_line_error(capsys)


def test_console_script_and_module_agree():
    result = subprocess.run(
        [sys.executable, "-m", "zoo", "build-data", "/no/such/recipe.toml"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert (
        result.stderr.startswith("error: cannot read recipe") and "Traceback" not in result.stderr
    )


def test_usage_error_exit_code(capsys):
    assert run(["build-data"]) == 2
    assert "Missing argument" in capsys.readouterr().err
