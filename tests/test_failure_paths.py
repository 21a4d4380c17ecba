"""What users meet when something goes wrong, through the real entry points.

Every case runs train.py / evaluate.py / predict.py as a user would and checks the exit status, how
many lines reach stderr and what they say, and that files which must not change stay byte-identical.
The trained runs are the tiny synthetic config (the same compiled programs as test_training's).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from entry_points import (
    KITTI_TINY,
    ROOT,
    SHORT,
    TINY,
    copy_of,
    run,
    snapshot,
    truncate_newest_checkpoint,
)
from fmdepth_jax.train import checkpointing

DRIVE = "2011_09_26/2011_09_26_drive_0023_sync"


# A warning a KITTI run from random weights rightly prints (configs/overfit_kitti_tiny.py:tiny).
EXPECTED_WARNING = "start from random weights"


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [
        line for line in proc.stderr.splitlines() if line.strip() and EXPECTED_WARNING not in line
    ]


def assert_one_line_error(proc, *fragments: str, status: int = 1) -> str:
    """The process failed with ``status`` and said so in one ``error:`` line holding ``fragments``."""
    lines = error_lines(proc)
    assert proc.returncode == status, (proc.returncode, proc.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> pathlib.Path:
    """A finished 4-step tiny run (checkpoints 2 and 4, no results.json); tests copy it."""
    workdir = tmp_path_factory.mktemp("finished") / "run"
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).all_steps() == [2, 4]
    return workdir


# ----------------------------------------------------------------------------------------------
# 1. A resume with another config
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_resume_with_another_config_changes_nothing(finished_run, tmp_path):
    workdir = copy_of(finished_run, tmp_path)
    before = snapshot(workdir)
    proc = run(
        "train.py",
        TINY,
        f"--workdir={workdir}",
        *SHORT,
        "--config.train.num_steps=6",
        "--config.model.depth_kwargs.width=16",
        "--config.train.lr=1e-3",
    )
    assert_one_line_error(
        proc,
        "model.depth_kwargs.width: 8 there, 16 here",
        "train.lr",
        "Nothing was changed",
        "another --workdir",
        "train.allow_config_change=True",
    )
    assert snapshot(workdir) == before
    # predict.py still reads the run: its config.json still describes its checkpoints.
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((64, 96, 3), 128, np.uint8))
    proc = run("predict.py", f"--checkpoint={workdir}", image, f"--out={tmp_path / 'out'}")
    assert proc.returncode == 0, proc.stderr[-3000:]


# ----------------------------------------------------------------------------------------------
# 2. Re-running a finished run
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_rerun_of_a_finished_run_says_so_and_evaluates_only_what_is_missing(finished_run, tmp_path):
    workdir = copy_of(finished_run, tmp_path)
    before = snapshot(workdir)
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "already trained" in proc.stdout and "step 4" in proc.stdout, proc.stdout
    assert error_lines(proc) == [], proc.stderr[-3000:]
    assert snapshot(workdir) == before
    # Stopped during its final evaluation (results.json missing): the same command evaluates.
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.eval.at_end=True")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "results.json is missing: evaluating" in proc.stdout
    assert json.loads((workdir / "results.json").read_text())["num_test_images"] == 8
    assert checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).all_steps() == [2, 4]


# ----------------------------------------------------------------------------------------------
# 3 and 10. SIGTERM while the periodic checkpoint of that step is written; preemption's exit status
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_during_the_periodic_save_exits_143_and_the_run_finishes(tmp_path):
    workdir = tmp_path / "run"
    args = [
        TINY,
        f"--workdir={workdir}",
        "--config.num_devices=1",
        "--config.train.log_every=2",
        "--config.train.checkpoint_every=2",
        "--config.train.val_every=2",
        "--config.train.async_checkpoints=True",
        "--config.eval.at_end=False",
    ]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *args, "--config.train.num_steps=1000"],
        cwd=ROOT,
        env=dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 600
    while time.time() < deadline:  # the progress line of step 2 comes just before its save
        line = proc.stdout.readline()
        if not line or line.startswith("step 2/"):
            break
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 143, (proc.returncode, err[-3000:])
    assert "SIGTERM received: saving a checkpoint at step 2" in out, out
    assert [line for line in err.splitlines() if line.strip()] == [
        "stopped by SIGTERM at step 2; run the same command to go on"
    ], err[-3000:]
    assert checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).all_steps() == [2]
    # The same command with the real length finishes, and the log has one record per step and kind.
    proc = run("train.py", *args, "--config.train.num_steps=4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"Resumed from {workdir / 'checkpoints'} at step 2." in proc.stdout
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    kinds = [
        (r["step"], "val" if any(k.startswith("val/") for k in r) else "train") for r in records
    ]
    assert sorted(kinds) == [(2, "train"), (2, "val"), (4, "train"), (4, "val")], kinds


# ----------------------------------------------------------------------------------------------
# 4. data.skip_unreadable in the evaluation; 7. bad data found before the first step, or saved on
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def kitti_copy(shared_data, tmp_path) -> pathlib.Path:
    root = tmp_path / "kitti"
    shutil.copytree(shared_data / "kitti_raw_tiny", root)
    return root


def corrupt(path: pathlib.Path) -> None:
    path.write_bytes(path.read_bytes()[:2000])


@pytest.mark.slow
def test_skip_unreadable_is_honoured_by_evaluate(finished_run, kitti_copy, tmp_path):
    corrupt(kitti_copy / DRIVE / "image_02" / "data" / "0000000003.png")  # in test samples 2, 3, 4
    # The tiny KITTI config builds the tiny synthetic networks, so the synthetic run's weights fit.
    common = [
        KITTI_TINY,
        f"--config.data.root={kitti_copy}",
        f"--checkpoint={finished_run}",
        "--baselines=False",
    ]
    proc = run("evaluate.py", *common, f"--workdir={tmp_path / 'plain'}")
    assert_one_line_error(proc, "0000000003.png cannot be decoded")
    assert not (tmp_path / "plain").exists()
    proc = run(
        "evaluate.py",
        *common,
        f"--workdir={tmp_path / 'skipping'}",
        "--config.data.skip_unreadable=True",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "3 of 5 samples unreadable and left out of the metrics" in proc.stdout, proc.stdout
    results = json.loads((tmp_path / "skipping" / "results.json").read_text())
    assert results["num_test_images"] == 2 and results["num_unreadable_skipped"] == 3


@pytest.mark.slow
def test_missing_files_fail_at_once_and_a_corrupt_one_saves_before_stopping(kitti_copy, tmp_path):
    images = kitti_copy / DRIVE
    workdir = tmp_path / "run"
    command = [
        KITTI_TINY,
        f"--config.data.root={kitti_copy}",
        f"--workdir={workdir}",
        "--config.num_devices=1",
        "--config.train.num_steps=6",
        "--config.train.checkpoint_every=100",
        "--config.train.log_every=4",
        "--config.eval.at_end=False",
    ]
    missing = images / "image_02" / "data" / "0000000002.png"
    kept = missing.read_bytes()
    missing.unlink()
    start = time.time()
    proc = run("train.py", *command)
    line = assert_one_line_error(
        proc,
        "data.train_lines, line 3",
        f"'{DRIVE} 2 l'",
        "0000000002.png does not exist",
        "data.skip_unreadable=True",
    )
    assert time.time() - start < 60, line  # before anything is compiled
    assert not workdir.exists()
    missing.write_bytes(kept)
    # Only training sample '5 r' reads image_03/6 (its next frame): it fails at the step that loads it.
    broken = images / "image_03" / "data" / "0000000006.png"
    good = broken.read_bytes()
    corrupt(broken)
    proc = run("train.py", *command)
    line = assert_one_line_error(proc, "0000000006.png cannot be decoded", "A checkpoint of step")
    saved = checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).latest_step()
    assert saved is not None and f"A checkpoint of step {saved} is saved" in line, line
    # The steps since the last progress line (every 4) travel in the checkpoint, for the next mean.
    meta = json.loads((workdir / "checkpoints" / str(saved) / "meta" / "metadata").read_text())
    assert len(meta["partial_history"]) == saved % 4 and all(
        "total" in h for h in meta["partial_history"]
    )
    broken.write_bytes(good)
    proc = run("train.py", *command)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"at step {saved}." in proc.stdout
    assert checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).latest_step() == 6
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "train/total" in r] == [4, 6]


# ----------------------------------------------------------------------------------------------
# 5. Numbers; 9. user errors (flags, files, devices, Ctrl-C)
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, message",
    [
        ("--config.train.num_steps=-5", "train.num_steps=-5: must be at least 1"),
        ("--config.train.batch_size=0", "train.batch_size=0: must be at least 1"),
        ("--config.train.checkpoint_every=0", "train.checkpoint_every=0: must be at least 1"),
        ("--config.loss.fm_weight=nan", "loss.fm_weight=nan: must be a finite number"),
        ("--config.train.lr=-1e-4", "train.lr=-0.0001: must be greater than 0"),
    ],
)
def test_config_numbers_are_checked_before_anything_runs(tmp_path, override, message):
    proc = run("train.py", TINY, f"--workdir={tmp_path / 'run'}", override, timeout=120)
    assert_one_line_error(proc, message)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (
            [TINY, "--config.train.nope=1"],
            "--config.train.nope: train has no field 'nope'; its fields are "
            "allow_config_change, async_checkpoints, batch_size",
        ),
        (
            ["--config=configs/nope.py"],
            ("no config file configs/nope.py (looked from", "configs/ holds autoencoder_kitti.py,"),
        ),
        (
            ["--config.train.lr=0.1"],
            "--config.train.lr overrides a field of a config, but no --config=FILE names one",
        ),
        (
            [TINY, "--config.num_devices=8", "--config.train.batch_size=3"],
            "train.batch_size=3 is not divisible by the 8 devices",
        ),
    ],
)
def test_user_errors_are_one_line(tmp_path, args, message):
    proc = run("train.py", *args, f"--workdir={tmp_path / 'run'}", timeout=300)
    assert_one_line_error(proc, *([message] if isinstance(message, str) else message))
    assert not (tmp_path / "run").exists()


def test_a_file_as_workdir_and_debug_shows_the_traceback(tmp_path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    proc = run("train.py", TINY, f"--workdir={a_file}")
    assert_one_line_error(proc, f"{a_file} is a file, not a folder")
    proc = run("evaluate.py", TINY, f"--workdir={a_file}")
    assert_one_line_error(proc, f"{a_file} is a file, not a folder")
    assert a_file.read_text() == "mine"
    proc = run("train.py", TINY, f"--workdir={a_file}", "--debug")
    assert proc.returncode == 1 and "Traceback (most recent call last)" in proc.stderr
    assert "errors.UsageError: --workdir" in proc.stderr


@pytest.mark.slow
def test_ctrl_c_during_start_up_is_one_line(tmp_path):
    workdir = tmp_path / "run"
    # SIGINT at its default, as in a terminal: pytest-xdist's workers ignore it, and a child inherits
    # that (a Ctrl-C it ignores would simply be lost).
    proc = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "train.py"),
            TINY,
            f"--workdir={workdir}",
            "--config.num_devices=1",
            "--config.eval.at_end=False",
        ],
        cwd=ROOT,
        env=dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    # The first line on stdout comes from inside the run (past the imports, which a fresh install
    # makes slow); the signal then lands in the set-up: tracing, compiling, or the first steps.
    first = proc.stdout.readline()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    out = first + out
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    if (
        "SIGINT received" in out
    ):  # the start-up was quicker than the wait: the loop saved and stopped
        assert len(lines) == 1 and lines[0].startswith("stopped by SIGINT at step "), err
        return
    assert len(lines) == 1 and lines[0].startswith("error: interrupted (Ctrl-C)"), err[-3000:]


# ----------------------------------------------------------------------------------------------
# 6. A truncated checkpoint; evaluate.py and predict.py create nothing they do not write
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_truncated_checkpoint_falls_back_to_the_newest_complete_one(finished_run, tmp_path):
    workdir = copy_of(finished_run, tmp_path)
    step_dir = truncate_newest_checkpoint(workdir)
    proc = run("evaluate.py", TINY, f"--workdir={workdir}", "--baselines=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = error_lines(proc)
    warnings = [line for line in lines if str(step_dir) in line]
    assert len(warnings) == 1 and "using step 2, the newest that could" in warnings[0], lines
    assert len(lines) <= 4, lines  # the warning and the progress line, no tracebacks
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((64, 96, 3), 128, np.uint8))
    proc = run("predict.py", f"--checkpoint={workdir}", image, f"--out={tmp_path / 'out'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "out" / "predictions.json").read_text())["step"] == 2
    # Training resumes from step 2, keeps the bad copy aside and logs each step once.
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.train.num_steps=6")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and len(error_lines(proc)) <= 2, proc.stderr[-3000:]
    assert (workdir / "unreadable_checkpoints" / "4" / "state").is_dir()
    assert checkpointing.Checkpointer(workdir / "checkpoints", read_only=True).all_steps() == [
        2,
        4,
        6,
    ]
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    train_steps = [r["step"] for r in records if "train/total" in r]
    assert train_steps == [2, 4, 6], train_steps


def test_evaluate_on_a_folder_without_checkpoints_creates_nothing(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run("evaluate.py", TINY, f"--workdir={empty}")
    assert_one_line_error(proc, "a folder with no checkpoints/")
    assert list(empty.iterdir()) == []
    proc = run("evaluate.py", TINY, f"--workdir={tmp_path / 'absent'}")
    assert_one_line_error(proc, "no such file or folder")
    assert not (tmp_path / "absent").exists()


# ----------------------------------------------------------------------------------------------
# 8. predict.py checks every input before writing anything
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad_name, content, message",
    [
        ("b_truncated.png", "truncated", "cannot read image"),
        ("b_notes.png", b"these are notes, not a picture", "cannot read image"),
        ("b_clip.mp4", b"not a video at all", "cannot read video"),
    ],
)
def test_predict_checks_every_input_first(tmp_path, bad_name, content, message):
    frames = tmp_path / "frames"
    frames.mkdir()
    good = frames / "a_good.png"
    cv2.imwrite(str(good), (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8))
    bad = tmp_path / bad_name
    bad.write_bytes(good.read_bytes()[:300] if content == "truncated" else content)
    out = tmp_path / "out"
    # The checkpoint is never read: the inputs are checked first.
    proc = run(
        "predict.py",
        f"--checkpoint={tmp_path / 'no_such_run'}",
        good,
        bad,
        f"--out={out}",
        timeout=120,
    )
    assert_one_line_error(proc, message, bad.name, "nothing was written")
    assert not out.exists()
