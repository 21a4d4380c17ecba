"""The code style the repository keeps: ruff's linter and formatter (pyproject.toml) find nothing."""

import shutil
import subprocess

import pytest

from suite_env import ROOT


def _ruff(*args: str) -> subprocess.CompletedProcess:
    if shutil.which("ruff") is None:
        pytest.fail("ruff is not installed: pip install -e '.[test]' brings it")
    return subprocess.run(["ruff", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_ruff_check_finds_nothing():
    proc = _ruff("check", "--output-format=concise", ".")
    assert proc.returncode == 0, (
        f"ruff check (fix with `ruff check --fix .`):\n{proc.stdout}{proc.stderr}"
    )


def test_ruff_format_changes_nothing():
    proc = _ruff("format", "--check", ".")
    assert proc.returncode == 0, (
        f"ruff format would change (run `ruff format .`):\n{proc.stdout}{proc.stderr}"
    )
