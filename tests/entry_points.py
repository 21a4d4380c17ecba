"""Running train.py / evaluate.py / predict.py / export.py as a user would, and reading what they
said: the helpers of the tests of failures through the entry points."""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = f"--config={ROOT / 'configs' / 'synthetic.py'}:tiny"
KITTI_TINY = f"--config={ROOT / 'configs' / 'overfit_kitti_tiny.py'}:tiny"
VIDEO_TINY = f"--config={ROOT / 'configs' / 'video.py'}:tiny"
# A short run: checkpoints at steps 2 and 4, a progress line and a validation at each.
SHORT = [
    "--config.num_devices=1",
    "--config.train.num_steps=4",
    "--config.train.checkpoint_every=2",
    "--config.train.log_every=2",
    "--config.train.val_every=2",
    "--config.eval.at_end=False",
]
# Warnings that the runs of these tests rightly print (a KITTI or own-footage run from random
# weights, the start-up report of own footage).
EXPECTED_WARNINGS = ("start from random weights", "starts from random weights")
# What predict.py and export.py print on stderr while they work (their progress, not errors).
PROGRESS_PREFIXES = ("predict: ", "export: ")


def run(
    script: str, *args, timeout: float = 600, env: dict | None = None, cwd=ROOT
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / script), *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env or dict(os.environ),
    )


def start(script: str, *args, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(ROOT / script), *map(str, args)],
        cwd=ROOT,
        env=env or dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def snapshot(folder: pathlib.Path) -> dict[str, str]:
    """relative path -> sha256 of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [
        line
        for line in proc.stderr.splitlines()
        if line.strip()
        and not any(w in line for w in EXPECTED_WARNINGS)
        and not line.startswith(PROGRESS_PREFIXES)
    ]


def assert_one_line_error(proc, *fragments: str, status: int = 1) -> str:
    """The process failed with ``status`` and said so in one ``error:`` line holding ``fragments``."""
    lines = error_lines(proc)
    assert proc.returncode == status, (proc.returncode, proc.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def copy_of(run_dir: pathlib.Path, tmp_path: pathlib.Path, name: str = "run") -> pathlib.Path:
    """A copy of a run folder under ``tmp_path / name``, for a test to damage."""
    target = tmp_path / name
    shutil.copytree(run_dir, target)
    return target


def truncate_newest_checkpoint(workdir: pathlib.Path) -> pathlib.Path:
    """Cuts the largest data file of the newest step to 1000 bytes (a copy that stopped short)."""
    step_dir = workdir / "checkpoints" / "4"
    biggest = max(
        (p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
    )
    biggest.write_bytes(biggest.read_bytes()[:1000])
    return step_dir
