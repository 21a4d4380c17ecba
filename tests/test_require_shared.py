"""FMDEPTH_REQUIRE_SHARED=1 (set by .ci/run): the skips for a missing real-data folder, a missing
package or missing reference code fail instead, and the other skips stay skips.

A small suite runs in a pytest subprocess with this suite's conftest.py and suite_env.py, once
without the variable and once with it; nothing here imports jax.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from suite_env import REQUIRE_SHARED, ROOT

TESTS = {
    "test_data.py": "def test_reads_real_data(shared_data):\n    pass\n",
    "test_package.py": (
        "import pytest\n\n\ndef test_needs_a_package():\n"
        "    pytest.importorskip('fmdepth_no_such_package')\n"
    ),
    "test_module_package.py": (
        "import pytest\n\npytest.importorskip('fmdepth_no_such_package')\n\n\n"
        "def test_never_collected():\n    pass\n"
    ),
    "test_module_reference.py": (
        "from suite_env import missing\n\n"
        "missing('the reference code is absent', 'clone it', allow_module_level=True)\n\n\n"
        "def test_never_collected():\n    pass\n"
    ),
    "test_backend.py": (
        "import pytest\n\n\ndef test_cpu_only():\n    pytest.skip('a CPU-only check')\n"
    ),
}


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    folder = tmp_path_factory.mktemp("suite")
    for name in ("conftest.py", "suite_env.py"):
        shutil.copy(ROOT / "tests" / name, folder / name)
    for name, text in TESTS.items():
        (folder / name).write_text(text)
    (folder / "pytest.ini").write_text("[pytest]\n")
    return folder


def _run(folder, **env) -> tuple[dict[str, int], str]:
    """(counts of the summary line by outcome, the output) of pytest over ``folder``."""
    environment = {k: v for k, v in os.environ.items() if not k.startswith("FMDEPTH_")}
    environment.update(FMDEPTH_SHARED_DATA=str(folder / "no_such_folder"), **env)
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rfEs", "-p", "no:cacheprovider"]
        + ["--continue-on-collection-errors", str(folder)],
        cwd=folder,
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    summary = out.stdout.strip().splitlines()[-1]
    counts = {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", summary)}
    return counts, out.stdout + out.stderr


def test_without_the_variable_every_missing_prerequisite_skips(suite):
    counts, output = _run(suite)
    assert counts == {"skipped": 5}, output


def test_with_the_variable_they_fail_and_other_skips_stay(suite):
    counts, output = _run(suite, **{REQUIRE_SHARED: "1"})
    # The data fixture's test errors at set-up, the package test fails, the two modules fail to
    # collect; only the CPU-only skip is left.
    assert counts == {"failed": 1, "skipped": 1, "errors": 3}, output
    assert f"{REQUIRE_SHARED}=1 and the real-data folder" in output, output
    assert "set FMDEPTH_SHARED_DATA to the folder of real KITTI samples" in output, output
    assert f"{REQUIRE_SHARED}=1 and could not import 'fmdepth_no_such_package'" in output, output
    assert "pip install -e '.[test,parity,export]'" in output, output
    assert f"{REQUIRE_SHARED}=1 and the reference code is absent: clone it" in output, output
    assert "SKIPPED [1] test_backend.py" in output, output


def test_zero_means_unset(suite):
    counts, output = _run(suite, **{REQUIRE_SHARED: "0"})
    assert counts == {"skipped": 5}, output
