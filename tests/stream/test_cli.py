"""The ``torquematch`` entry point: --version, help, usage errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from torquematch.stream.cli import main

REPO = Path(__file__).resolve().parents[2]


def _declared_version() -> str:
    """pyproject.toml's [project] version (a regex: tomllib needs Python 3.11, we support 3.10)."""
    text = (REPO / "pyproject.toml").read_text()
    return re.search(r'^\[project\][^\[]*?^version\s*=\s*"([^"]+)"', text, re.MULTILINE | re.DOTALL).group(1)


def test_version_is_the_installed_distributions(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out == f"torquematch {_declared_version()}\n"


def test_version_from_the_command_line():
    proc = subprocess.run([sys.executable, "-m", "torquematch.stream.cli", "--version"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert re.fullmatch(r"torquematch \d+\.\d+\S*\n", proc.stdout), proc.stdout


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for command in ("serve", "replay", "listen", "demo", "build", "inspect"):
        assert re.search(rf"^\s+{command}\s", out, re.MULTILINE), f"{command} missing from --help"


def test_workers_without_ray_is_a_one_line_usage_error(capsys, tmp_path):
    assert main(["serve", "--index", str(tmp_path / "x.tqm"), "--workers", "2"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "torquematch serve: error: --workers needs --ray (without it the streams run in this process)"
    assert main(["serve", "--index", str(tmp_path / "x.tqm"), "--resume-history", "100"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "torquematch serve: error: --resume-history needs --ray (in one process a stream's state never moves)"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--top-up", "--coalesce-ms", "inf"], "--coalesce-ms must be between 0 and 50"),
        (["--top-up", "--coalesce-ms", "-1"], "--coalesce-ms must be between 0 and 50"),
        (["--coalesce-ms", "0.5"], "--coalesce-ms needs --top-up"),
        (["--top-up", "--physics"], "--top-up works with the streams in this process only"),
    ],
)
def test_serve_refuses_batching_options_it_cannot_honour(tmp_path, capsys, extra, message):
    """Said in one line before anything starts (an endless wait would hang the poll thread)."""
    assert main(["serve", "--index", str(tmp_path / "none.tqm"), *extra]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
