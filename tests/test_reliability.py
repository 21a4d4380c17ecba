"""Reliability through the entry points: one writer per run folder, non-finite values refused where
they enter, checkpoints read on any number of devices, the run's identity kept in its checkpoints,
full disks and read-only places, hostile weight files, and the smaller cases beside them.

Each case runs train.py / evaluate.py / predict.py / export.py as a user would and checks the exit
status, that stderr holds one ``error:`` line naming the file, field or flag, and that nothing was
written that should not be. Cases that need no trained model fail before anything is compiled and
run in seconds; those that train or evaluate are marked slow. Full disks and read-only places are
small tmpfs mounts (skipped where this process may not mount one).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import tracemalloc
import zipfile

import cv2
import numpy as np
import pytest

from entry_points import (
    KITTI_TINY,
    SHORT,
    TINY,
    VIDEO_TINY,
    assert_one_line_error,
    copy_of,
    error_lines,
    run,
    snapshot,
    start,
    truncate_newest_checkpoint,
)
from fmdepth_jax import config_base, system, weights
from fmdepth_jax.runtime import errors, files, lock, logs
from fmdepth_jax.train import checkpointing, experiment, training
from fmdepth_jax.weights import convert

DRIVE = "2011_09_26/2011_09_26_drive_0023_sync"


# ----------------------------------------------------------------------------------------------
# Fixtures: a finished run, a model file, a tmpfs
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> pathlib.Path:
    """A finished 4-step tiny run (checkpoints 2 and 4, no results.json); tests copy it."""
    workdir = tmp_path_factory.mktemp("finished") / "run"
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return workdir


def tiny_variables() -> dict:
    """``{"depth"|"pose"|"feature": {"params", "batch_stats"}}`` of the tiny config's networks as
    numpy: weights zero, BatchNorm statistics mean 0 and variance 1 (a model whose depth is
    finite everywhere)."""
    config = config_base.load_config("configs/synthetic.py:tiny")
    nets = system.build_networks(config)
    params, stats = system.variable_shapes(nets, config.data)

    def values(tree, fill):
        return {
            k: values(v, fill) if isinstance(v, dict) else np.full(v.shape, fill(k), v.dtype)
            for k, v in tree.items()
        }

    return {
        net: {
            "params": values(params[net], lambda _: 0.0),
            "batch_stats": values(stats.get(net, {}), lambda k: 1.0 if k == "var" else 0.0),
        }
        for net in params
    }


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> pathlib.Path:
    """The tiny networks as a converted .msgpack (predict.py / export.py read it with TINY)."""
    path = tmp_path_factory.mktemp("model") / "tiny.msgpack"
    convert.save_variables(path, tiny_variables(), meta={"kind": "featdepth"})
    return path


@pytest.fixture
def frame(tmp_path) -> pathlib.Path:
    path = tmp_path / "frame.png"
    rng = np.random.default_rng(0)
    assert cv2.imwrite(str(path), (rng.random((64, 96, 3)) * 255).astype(np.uint8))
    return path


@contextlib.contextmanager
def tmpfs(path: pathlib.Path, size: str, read_only: bool = False):
    """A tmpfs of ``size`` at ``path`` (a small disk that fills, or a read-only place); skips the
    test where mounting is not allowed. Root ignores permission bits, so a read-only mount is the
    one way to make a place that nobody can write."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.decode().strip()})")
    try:
        if read_only:
            (path / "existing").mkdir()
            subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True)
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


# ----------------------------------------------------------------------------------------------
# 1. One writer per run folder
# ----------------------------------------------------------------------------------------------
def test_lock_is_reentrant_kept_across_holders_and_removes_the_folders_it_made(tmp_path):
    workdir = tmp_path / "new" / "run"
    with lock.kept(workdir):
        with lock.held(workdir, "train.py"):
            assert (workdir / lock.LOCK_NAME).read_text().startswith("train.py (process ")
            with lock.held(workdir, "evaluate.py"):  # the same process: re-entered
                pass
            assert lock.is_held(workdir)
        assert lock.is_held(workdir)  # between training and its evaluation: still held
    assert not lock.is_held(workdir)
    assert not (tmp_path / "new").exists()  # made by the lock, left empty: removed
    workdir.mkdir(parents=True)
    (workdir / "results.json").write_text("{}")
    with lock.held(workdir):
        pass
    assert sorted(p.name for p in workdir.iterdir()) == ["results.json"]


HOLD = (
    "import sys, time\n"
    "from fmdepth_jax.runtime import lock\n"
    "with lock.held(sys.argv[1], 'train.py'):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(120)\n"
)


def test_a_held_lock_names_its_holder_and_one_left_by_a_killed_process_is_taken_over(tmp_path):
    workdir = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(workdir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            errors.WorkdirInUse, match=rf"in use by train.py \(process {holder.pid} "
        ):
            with lock.held(workdir, "evaluate.py"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (workdir / lock.LOCK_NAME).exists()  # SIGKILL leaves the file, but no lock
    with lock.held(workdir, "evaluate.py"):
        assert "evaluate.py" in (workdir / lock.LOCK_NAME).read_text()


@pytest.mark.slow
def test_a_second_train_or_evaluate_on_a_workdir_in_use_stops_at_once(tmp_path):
    workdir = tmp_path / "run"
    first = start(
        "train.py", TINY, f"--workdir={workdir}", "--config.num_devices=1",
        "--config.train.num_steps=100000", "--config.eval.at_end=False",
    )  # fmt: skip
    try:
        wait_for(lambda: (workdir / lock.LOCK_NAME).is_file(), 300, "the first run's lock")
        before = snapshot(workdir)
        began = time.time()
        second = run(
            "train.py", TINY, f"--workdir={workdir}", "--config.num_devices=1",
            "--config.seed=1", "--config.train.lr=0.001", timeout=300,
        )  # fmt: skip
        assert_one_line_error(
            second, f"--workdir {workdir} is in use by train.py (process {first.pid} on ",
            "wait for it to end or pass another --workdir",
        )  # fmt: skip
        assert time.time() - began < 120  # before anything is compiled
        evaluate = run("evaluate.py", TINY, f"--workdir={workdir}", timeout=300)
        assert_one_line_error(evaluate, f"is in use by train.py (process {first.pid} ")
        assert snapshot(workdir) == before  # the refused ones wrote nothing
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate()
    # The killed run's lock file is left behind; it locks nothing: evaluate.py goes on and says
    # what it finds (no checkpoint yet), not that the folder is in use.
    proc = run("evaluate.py", TINY, f"--workdir={workdir}", timeout=300)
    line = assert_one_line_error(proc)
    assert "in use" not in line and "checkpoint" in line, line


# ----------------------------------------------------------------------------------------------
# 2. Non-finite values are refused where they enter
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def kitti_copy(shared_data, tmp_path) -> pathlib.Path:
    root = tmp_path / "kitti"
    shutil.copytree(shared_data / "kitti_raw_tiny", root)
    return root


def _edit_calibration(path: pathlib.Path, key: str, edit) -> None:
    lines = []
    for line in path.read_text().splitlines():
        if line.startswith(f"{key}:"):
            values = line.split()[1:]
            edit(values)
            line = f"{key}: " + " ".join(values)
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "name, key, edit, message",
    [
        ("calib_cam_to_cam.txt", "P_rect_02", lambda v: v.__setitem__(0, "nan"), "not a finite"),
        (
            "calib_cam_to_cam.txt",
            "P_rect_02",
            lambda v: (v.__setitem__(0, "0"), v.__setitem__(5, "0")),
            "fx=0, fy=0",
        ),
        ("calib_velo_to_cam.txt", "T", lambda v: v.__setitem__(1, "inf"), "not a finite"),
        (
            "calib_cam_to_cam.txt",
            "S_rect_02",
            lambda v: v.__setitem__(0, "0"),
            "an image size of 0x",
        ),
    ],
)
def test_a_calibration_that_no_camera_has_is_refused_naming_the_file_and_key(
    kitti_copy, tmp_path, name, key, edit, message
):
    calibration = kitti_copy / "2011_09_26" / name
    _edit_calibration(calibration, key, edit)
    workdir = tmp_path / "run"
    proc = run(
        "train.py", KITTI_TINY, f"--config.data.root={kitti_copy}", f"--workdir={workdir}", *SHORT,
        timeout=300,
    )  # fmt: skip
    assert_one_line_error(proc, f"calibration file {calibration}", f"key {key!r}", message)
    assert not workdir.exists()


@pytest.mark.parametrize("setting", ["inf,inf,100,60", "nan,500,100,60", "500,500,inf,60"])
def test_non_finite_video_intrinsics_in_the_config_are_refused(tmp_path, setting):
    proc = run(
        "train.py", VIDEO_TINY, f"--config.data.root={tmp_path}", f"--config.data.intrinsics={setting}",
        f"--workdir={tmp_path / 'run'}", timeout=300,
    )  # fmt: skip
    assert_one_line_error(proc, f"data.intrinsics={setting!r}: fx, fy, cx and cy must be finite")
    assert not (tmp_path / "run").exists()


def test_an_intrinsics_file_with_nan_is_refused_naming_it(shared_data, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for png in sorted((shared_data / "kitti_raw_tiny" / DRIVE / "image_02" / "data").glob("*.png")):
        shutil.copy(png, frames / png.name)
    (frames / "intrinsics.txt").write_text("721.5 0 609.6\n0 nan 172.9\n0 0 1\n")
    proc = run(
        "train.py", VIDEO_TINY, "--config.num_devices=1", f"--config.data.root={frames}",
        f"--config.data.cache_dir={tmp_path / 'cache'}",
        f"--workdir={tmp_path / 'run'}", timeout=300,
    )  # fmt: skip
    assert_one_line_error(proc, f"intrinsics file {frames / 'intrinsics.txt'}", "not a finite")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "override, message",
    [
        ("--config.data.fov_deg=inf", "data.fov_deg=inf: must be a finite number"),
        ("--config.data.stereo_baseline=nan", "data.stereo_baseline=nan: must be a finite number"),
    ],
)
def test_every_config_number_must_be_finite(tmp_path, override, message):
    proc = run("train.py", TINY, f"--workdir={tmp_path / 'run'}", override, timeout=300)
    assert_one_line_error(proc, message)
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def nan_model_file(tmp_path_factory) -> pathlib.Path:
    """The tiny networks with one NaN in DepthNet's first convolution kernel."""
    variables = tiny_variables()
    kernel = variables["depth"]["params"]["encoder"]["conv1"]["kernel"]
    kernel.flat[3] = np.nan
    path = tmp_path_factory.mktemp("nan") / "diverged.msgpack"
    convert.save_variables(path, variables, meta={"kind": "featdepth"})
    return path


NAN_MESSAGE = "depth/params/encoder/conv1/kernel holds 1 non-finite values (NaN or infinity)"


def test_weights_holding_nan_are_refused_by_every_reader(nan_model_file, frame, tmp_path):
    out = tmp_path / "out"
    proc = run("predict.py", f"--checkpoint={nan_model_file}", TINY, frame, f"--out={out}")
    assert_one_line_error(proc, str(nan_model_file), NAN_MESSAGE)
    assert not out.exists()
    proc = run("export.py", f"--checkpoint={nan_model_file}", TINY, f"--out={tmp_path / 'd.onnx'}")
    assert_one_line_error(proc, str(nan_model_file), NAN_MESSAGE)
    assert not (tmp_path / "d.onnx").exists()
    proc = run(
        "evaluate.py", TINY, f"--checkpoint={nan_model_file}", f"--workdir={tmp_path / 'eval'}"
    )
    assert_one_line_error(proc, str(nan_model_file), NAN_MESSAGE)
    assert not (tmp_path / "eval").exists()
    proc = run(
        "train.py", TINY, f"--config.init_from={nan_model_file}", f"--workdir={tmp_path / 'run'}",
        *SHORT,
    )  # fmt: skip
    assert_one_line_error(proc, str(nan_model_file), NAN_MESSAGE)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_run_whose_newest_checkpoint_holds_nan_is_refused_by_training_and_its_readers(
    finished_run, tmp_path, frame
):
    workdir = copy_of(finished_run, tmp_path)
    directory = workdir / "checkpoints"
    reader = checkpointing.Checkpointer(directory, read_only=True)
    state, meta = reader.restore_raw(4), reader.read_meta(4)
    reader.close()
    kernel = np.array(state["params"]["depth"]["encoder"]["conv1"]["kernel"])
    kernel.flat[0] = np.inf
    state["params"]["depth"]["encoder"]["conv1"]["kernel"] = kernel
    kept_data = tmp_path / "data"
    shutil.copytree(directory / "4" / "data", kept_data)
    shutil.rmtree(directory / "4")
    writer = checkpointing.Checkpointer(directory, async_save=False)
    writer.save(4, state, {}, meta=meta)
    writer.close()
    shutil.rmtree(directory / "4" / "data")
    shutil.copytree(kept_data, directory / "4" / "data")  # the data iterator's state as it was
    before = snapshot(workdir)
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.train.num_steps=6")
    assert_one_line_error(
        proc, f"checkpoint {directory / '4'}: params/depth/encoder/conv1/kernel: 1 non-finite",
        "move that step folder away",
    )  # fmt: skip
    proc = run("predict.py", f"--checkpoint={workdir}", frame, f"--out={tmp_path / 'out'}")
    assert_one_line_error(proc, f"{workdir} (step 4): depth/params/encoder/conv1/kernel holds 1")
    assert snapshot(workdir) == before and not (tmp_path / "out").exists()
    proc = run("predict.py", f"--checkpoint={directory / '2'}", frame, f"--out={tmp_path / 'out'}")
    assert proc.returncode == 0, proc.stderr[-3000:]  # the earlier checkpoint is still usable


class _Batches:
    """A data iterator with grain's get_state / set_state over fixed batches."""

    def __init__(self, batches):
        self.batches, self.position = batches, 0

    def __next__(self):
        self.position += 1
        return self.batches[self.position - 1]

    def get_state(self):
        return {"position": self.position}

    def set_state(self, state):
        self.position = state["position"]


def test_a_first_batch_with_nan_is_refused_naming_the_field_and_the_iterator_is_put_back():
    good = {"images": np.zeros((2, 3, 8, 8, 3), np.float32), "K": np.eye(3)[None].repeat(2, 0)}
    batches = _Batches([good, dict(good, K=np.full((2, 3, 3), np.nan, np.float32)), good])
    training.check_first_batch(batches, 0)
    assert batches.position == 0
    next(batches)
    with pytest.raises(errors.DataError, match=r"step 2 holds 18 non-finite values .* in 'K' "):
        training.check_first_batch(batches, 1)
    assert batches.position == 1


# ----------------------------------------------------------------------------------------------
# 3. Checkpoints across device counts; the step that results.json scored
# ----------------------------------------------------------------------------------------------
def _one_device_env() -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace(
        "--xla_force_host_platform_device_count=8", "--xla_force_host_platform_device_count=1"
    )
    return env


@pytest.mark.slow
def test_a_checkpoint_written_on_two_devices_is_read_on_one(tmp_path):
    import jax

    # The run folder as training on 2 devices writes it: the state replicated over both.
    workdir = tmp_path / "run"
    config = config_base.load_config("configs/synthetic.py:tiny")
    nets = system.build_networks(config)
    params, stats = training.initial_variables(config, nets)
    tx, _ = training.make_optimizer(config, 32)
    state = training.create_state(params, stats, tx, jax.random.PRNGKey(0), "frozen")
    state["step"] = np.int32(4)
    mesh = jax.make_mesh((2,), ("data",), devices=jax.devices()[:2])
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    writer = checkpointing.Checkpointer(workdir / "checkpoints", async_save=False)
    writer.save(4, state, {}, meta=checkpointing.config_identity(training.identity_fields(config)))
    writer.close()
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))

    env = _one_device_env()
    image = tmp_path / "frame.png"
    assert cv2.imwrite(str(image), np.full((64, 96, 3), 128, np.uint8))
    proc = run("predict.py", f"--checkpoint={workdir}", image, f"--out={tmp_path / 'out'}", env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "could not be read" not in proc.stderr, proc.stderr
    assert json.loads((tmp_path / "out" / "predictions.json").read_text())["step"] == 4
    proc = run("evaluate.py", TINY, f"--workdir={workdir}", "--baselines=False", env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "could not be read" not in proc.stderr, proc.stderr
    scored = json.loads((workdir / "results.json").read_text())["checkpoint"]
    assert scored["step"] == 4 and scored["folder"] == str(workdir / "checkpoints"), scored


@pytest.mark.slow
def test_an_evaluation_of_an_older_step_keeps_the_newer_results_and_says_why(
    finished_run, tmp_path
):
    workdir = copy_of(finished_run, tmp_path)
    proc = run("evaluate.py", TINY, f"--workdir={workdir}", "--baselines=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    final = (workdir / "results.json").read_text()
    assert json.loads(final)["checkpoint"]["step"] == 4
    step_dir = truncate_newest_checkpoint(workdir)
    proc = run("evaluate.py", TINY, f"--workdir={workdir}", "--baselines=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = error_lines(proc)
    [fallback] = [line for line in lines if str(step_dir) in line]
    assert "it is truncated or damaged" in fallback and "using step 2" in fallback, fallback
    [kept] = [line for line in lines if "keeps the results of step 4" in line]
    assert "newer than step 2" in kept and "results.step_2.json" in kept, kept
    assert (workdir / "results.json").read_text() == final
    older = json.loads((workdir / "results.step_2.json").read_text())
    assert older["checkpoint"]["step"] == 2 and older["num_test_images"] == 8


def test_a_failed_read_says_what_the_cause_is(tmp_path):
    import jax.numpy as jnp

    directory = tmp_path / "checkpoints"
    writer = checkpointing.Checkpointer(directory, async_save=False)
    writer.save(1, {"w": jnp.ones((4, 3))}, {})
    writer.close()
    reader = checkpointing.Checkpointer(directory, read_only=True)
    with pytest.raises(
        checkpointing.CheckpointError, match="holds other networks or another optimiser"
    ):
        reader.restore({"w": jnp.ones((5, 3))})
    assert reader.restore_raw()["w"].shape == (4, 3)
    for data in (directory / "1" / "state").rglob("d/*"):  # TensorStore's data files
        data.write_bytes(data.read_bytes()[:10])
    with pytest.raises(checkpointing.CheckpointError, match="it is truncated or damaged"):
        reader.restore({"w": jnp.ones((4, 3))})


# ----------------------------------------------------------------------------------------------
# 4. The run's identity is in its checkpoints; folders that cannot hold a run
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(
    "config_json",
    [None, b"[1, 2]", b"\xff\xfe not json", "edited"],
    ids=["missing", "a list", "garbage", "edited to the new values"],
)
def test_a_resume_is_checked_against_the_checkpoint_whatever_config_json_holds(
    finished_run, tmp_path, config_json
):
    workdir = copy_of(finished_run, tmp_path)
    changed = ["--config.train.lr=0.01", "--config.loss.smooth_weight=0.5"]
    if config_json is None:
        (workdir / "config.json").unlink()
    elif config_json == "edited":
        saved = json.loads((workdir / "config.json").read_text())
        saved["train"]["lr"], saved["loss"]["smooth_weight"] = 0.01, 0.5
        (workdir / "config.json").write_text(json.dumps(saved))
    else:
        (workdir / "config.json").write_bytes(config_json)
    before = snapshot(workdir)
    proc = run(
        "train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.train.num_steps=6", *changed,
        timeout=300,
    )  # fmt: skip
    assert_one_line_error(
        proc,
        "as its checkpoint of step 4 records it",
        "loss.smooth_weight: 0.001 there, 0.5 here",
        "train.lr: 0.0002 there, 0.01 here",
        "Nothing was changed",
    )
    assert snapshot(workdir) == before


@pytest.mark.slow
def test_a_run_resumes_past_a_missing_config_json_and_a_log_with_bytes_that_are_not_utf8(
    finished_run, tmp_path
):
    workdir = copy_of(finished_run, tmp_path)
    (workdir / "config.json").unlink()
    log = workdir / "metrics.jsonl"
    log.write_bytes(log.read_bytes() + b'{"step": 3, "train/total": \xff\xfe}\n')
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.train.num_steps=6")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "config.json is missing; this config matches the run's own record" in proc.stdout
    assert json.loads((workdir / "config.json").read_text())["train"]["num_steps"] == 6
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()]
    assert steps == [2, 2, 4, 4, 6, 6], steps  # train and val records; the broken line dropped


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["missing", "garbage"])
def test_a_finished_run_writes_its_missing_or_broken_config_json_again(
    finished_run, tmp_path, damage
):
    workdir = copy_of(finished_run, tmp_path)
    recorded = json.loads((workdir / "config.json").read_text())
    if damage == "missing":
        (workdir / "config.json").unlink()
    else:
        (workdir / "config.json").write_bytes(b"\xff\xfe not json")
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "config.json is written again" in proc.stdout
    assert "already trained" in proc.stdout
    assert json.loads((workdir / "config.json").read_text()) == recorded


def _fake_run(folder: pathlib.Path) -> pathlib.Path:
    """A run folder as far as its layout goes: config.json, metrics.jsonl, checkpoints/4."""
    (folder / "checkpoints" / "4" / "state").mkdir(parents=True)
    (folder / "checkpoints" / "4" / "_CHECKPOINT_METADATA").write_text("{}")
    (folder / "config.json").write_text("{}")
    (folder / "metrics.jsonl").write_text('{"step": 4}\n')
    return folder


@pytest.mark.parametrize(
    "where, message",
    [
        ("checkpoints", "is the checkpoint folder of the run"),
        ("checkpoints/mine", "is inside {run}/checkpoints, the checkpoint folder of the run"),
        ("checkpoints/4", "is a checkpoint step folder"),
        ("orbax", "holds checkpoint step folders: it is a checkpoint folder"),
    ],
)
@pytest.mark.parametrize("script", ["train.py", "evaluate.py"])
def test_a_workdir_inside_another_runs_checkpoints_is_refused(tmp_path, script, where, message):
    other = _fake_run(tmp_path / "other")
    if where == "orbax":
        shutil.copytree(other / "checkpoints", tmp_path / "orbax")
        workdir = tmp_path / "orbax"
    else:
        workdir = other / where
    before = snapshot(tmp_path)
    proc = run(script, TINY, f"--workdir={workdir}", *SHORT, timeout=300)
    assert_one_line_error(proc, f"--workdir {workdir} ", message.format(run=other))
    assert snapshot(tmp_path) == before
    assert not (other / "checkpoints" / "mine").exists()


def test_a_checkpoints_file_dangling_link_or_empty_path_is_refused_before_anything_is_written(
    tmp_path, frame
):
    workdir = tmp_path / "run"
    workdir.mkdir()
    (workdir / "checkpoints").write_text("not a folder")
    (workdir / "metrics.jsonl").write_text('{"step": 2}\n')
    before = snapshot(workdir)
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, timeout=300)
    assert_one_line_error(proc, f"its {workdir / 'checkpoints'} is a file, not a folder")
    assert snapshot(workdir) == before
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "nowhere")
    for target in (link, link / "run"):
        proc = run("train.py", TINY, f"--workdir={target}", *SHORT, timeout=300)
        assert_one_line_error(proc, f"{link} is a link to {tmp_path / 'nowhere'}, which does not")
    assert not (tmp_path / "nowhere").exists()
    for proc, flag in (
        (run("train.py", TINY, "--workdir=", *SHORT, cwd=tmp_path, timeout=300), "--workdir"),
        (run("evaluate.py", TINY, "--workdir=", cwd=tmp_path, timeout=300), "--workdir"),
        (run("predict.py", f"--checkpoint={workdir}", frame, "--out=", cwd=tmp_path), "--out"),
    ):
        assert_one_line_error(proc, f"{flag} is empty; pass a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.png", "link", "run"]


# ----------------------------------------------------------------------------------------------
# 5. Full disks and read-only places
# ----------------------------------------------------------------------------------------------
def test_read_only_places_are_refused_at_start_naming_them(tmp_path, model_file, frame):
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        existing, new = ro / "existing", ro / "new" / "run"
        proc = run("train.py", TINY, f"--workdir={existing}", *SHORT, timeout=300)
        assert_one_line_error(proc, f"--workdir {existing}: cannot write in it (a read-only")
        proc = run("train.py", TINY, f"--workdir={new}", *SHORT, timeout=300)
        assert_one_line_error(proc, f"--workdir {new}: cannot write in {ro} (a read-only")
        proc = run("evaluate.py", TINY, f"--workdir={existing}", f"--checkpoint={model_file}")
        assert_one_line_error(proc, f"--workdir {existing}: cannot write in it (a read-only")
        proc = run("predict.py", f"--checkpoint={model_file}", TINY, frame, f"--out={new}")
        assert_one_line_error(proc, f"--out {new}: cannot write in {ro} (a read-only")
        proc = run("export.py", f"--checkpoint={model_file}", TINY, f"--out={ro / 'd.onnx'}")
        assert_one_line_error(proc, f"--out {ro / 'd.onnx'}: cannot write in {ro} (a read-only")


def test_a_read_only_frame_cache_is_refused_before_decoding(shared_data, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for png in sorted((shared_data / "kitti_raw_tiny" / DRIVE / "image_02" / "data").glob("*.png")):
        shutil.copy(png, frames / png.name)
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        proc = run(
            "train.py", VIDEO_TINY, "--config.num_devices=1", f"--config.data.root={frames}",
            "--config.data.intrinsics=721.5,721.5,609.6,172.9",
            f"--config.data.cache_dir={ro / 'cache'}", f"--workdir={tmp_path / 'run'}",
            timeout=300,
        )  # fmt: skip
        assert_one_line_error(
            proc, f"the frame cache (data.cache_dir) {ro / 'cache'}: cannot write in {ro}"
        )
    assert not (tmp_path / "run").exists()


def _partial_folders(folder: pathlib.Path) -> list[str]:
    return [p.name for p in folder.rglob("*orbax-checkpoint-tmp*")]


@pytest.mark.parametrize("async_save", [False, True])
def test_a_save_to_a_full_disk_is_one_error_and_leaves_no_partial_folder(tmp_path, async_save):
    import jax

    state = {"w": jax.random.normal(jax.random.PRNGKey(0), (300, 1000))}  # 1.2 MB, incompressible
    with tmpfs(tmp_path / "disk", "1m") as disk:
        ckpt = checkpointing.Checkpointer(disk / "checkpoints", async_save=async_save)
        with pytest.raises(errors.StorageError) as caught:
            ckpt.save(1, state, {})
            for _ in range(200):  # the training loop's check after every step
                ckpt.check()
                time.sleep(0.05)
        message = str(caught.value)
        assert message.startswith(
            f"cannot write the checkpoint of step 1 in {disk / 'checkpoints'}"
        )
        assert "no space left on the device" in message and "starts afresh" in message
        assert _partial_folders(disk) == []
        ckpt.close()


@pytest.mark.slow
def test_a_full_disk_during_an_asynchronous_save_stops_training_at_the_next_step(tmp_path):
    args = [
        TINY, "--config.num_devices=1", "--config.train.num_steps=50",
        "--config.train.checkpoint_every=16", "--config.train.log_every=1",
        "--config.train.async_checkpoints=True", "--config.eval.at_end=False",
    ]  # fmt: skip
    with tmpfs(tmp_path / "disk", "6m") as disk:  # one tiny checkpoint (3.7 MB) fits, two do not
        workdir = disk / "run"
        proc = run("train.py", f"--workdir={workdir}", *args)
        line = assert_one_line_error(
            proc, "cannot write the checkpoint of step 32 in", "no space left on the device",
            "run the same command: it resumes from step 16",
        )  # fmt: skip
        # Surfaced at the first step after the save's thread ended, not at the next save (48); the
        # 16 steps between saves leave a loaded machine's save thread seconds to end.
        last = [ln for ln in proc.stdout.splitlines() if ln.startswith("step ")][-1]
        assert int(last.split()[1].split("/")[0]) < 48, (line, last)
        assert _partial_folders(workdir) == [] and not (workdir / lock.LOCK_NAME).exists()
        moved = copy_of(workdir, tmp_path, "moved")
    proc = run(
        "train.py", f"--workdir={moved}", *args[:2], "--config.train.num_steps=18", *args[3:]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"Resumed from {moved / 'checkpoints'} at step 16." in proc.stdout


def test_predict_on_a_full_disk_says_how_many_outputs_are_complete(tmp_path, model_file):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    rng = np.random.default_rng(1)
    for i in range(12):
        image = (rng.random((64, 96, 3)) * 255).astype(np.uint8)
        assert cv2.imwrite(str(inputs / f"f{i:02d}.png"), image)
    with tmpfs(tmp_path / "disk", "128k") as disk:
        out = disk / "out"
        proc = run("predict.py", f"--checkpoint={model_file}", TINY, inputs, f"--out={out}")
        line = assert_one_line_error(
            proc, f"cannot write {out / 'f'}", "no space left on the device"
        )
        done = int(line.split("; ")[-1].split(" of 12 depth maps are complete")[0])
        assert 0 < done < 12, line
        if "predictions.json lists them" in line:
            listed = json.loads((out / "predictions.json").read_text())
            assert len(listed["files"]) == done and "incomplete" in listed
            assert all((out / f["depth"]).is_file() for f in listed["files"].values())
        else:
            assert "predictions.json could not be written either" in line, line
        assert not [p for p in out.iterdir() if ".tmp" in p.name]


# ----------------------------------------------------------------------------------------------
# 6. Hostile weight files
# ----------------------------------------------------------------------------------------------
def _write_npz_member(path: pathlib.Path, name: str, payload: bytes) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(name, payload)


def _npy_header(shape, descr="<f4") -> bytes:
    text = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}"
    text = text.ljust(117 - 10) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode()


HOSTILE = {
    "random.msgpack": ("random", "not a readable .msgpack file"),
    "random.safetensors": ("random", "not a readable .safetensors file"),
    "random.npz": ("random", "not an .npz archive"),
    "random.pth": ("random", "torch.load(weights_only=True) refused the file"),
    "objects.npz": ("objects", "holds object values, not numbers"),
    "truncated.npz": ("truncated", "the file is damaged"),
    "lying.npz": ("lying", "declares shape (1000000,) of float32 (4000000 bytes) but its member"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_weights_file_fails_in_one_line_naming_it(tmp_path, frame, name):
    kind, message = HOSTILE[name]
    path = tmp_path / name
    if kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "objects":
        np.savez(path, a=np.array([{"x": 1}], dtype=object))
    elif kind == "truncated":
        np.savez(path, a=np.arange(10000, dtype=np.float32))
        path.write_bytes(path.read_bytes()[:20000])
    else:
        _write_npz_member(path, "a.npy", _npy_header((1000000,)) + bytes(16))
    out = tmp_path / "out"
    proc = run("predict.py", f"--checkpoint={path}", TINY, frame, f"--out={out}", timeout=300)
    line = assert_one_line_error(proc, str(path), message)
    assert "allow_pickle" not in line and "pickle.load" not in line
    assert not out.exists()


def _declare(path: pathlib.Path, name: str, declared: int) -> None:
    """Rewrites the uncompressed size that the archive ``path`` declares for its member ``name``,
    in the central directory and the local header (what a lying or crafted archive does)."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(name)
    real = info.file_size.to_bytes(4, "little")
    end = data.rfind(b"PK\x05\x06")
    at = int.from_bytes(data[end + 16 : end + 20], "little")  # the central directory's start
    while data[at : at + 4] == b"PK\x01\x02":
        lengths = [int.from_bytes(data[at + i : at + i + 2], "little") for i in (28, 30, 32)]
        if data[at + 46 : at + 46 + lengths[0]].decode() == name:
            assert bytes(data[at + 24 : at + 28]) == real
            data[at + 24 : at + 28] = declared.to_bytes(4, "little")
            local = info.header_offset + 22  # zero when a data descriptor follows (torch's)
            if bytes(data[local : local + 4]) == real:
                data[local : local + 4] = declared.to_bytes(4, "little")
            path.write_bytes(bytes(data))
            return
        at += 46 + sum(lengths)
    raise AssertionError(f"no member {name} in {path}")


def _declared_bomb(path: pathlib.Path, declared: int) -> None:
    """An .npz of 1 kB whose member declares ``declared`` bytes."""
    _write_npz_member(path, "w.npy", _npy_header((256,)) + bytes(1024))
    _declare(path, "w.npy", declared)


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[str, pathlib.Path]:
    base = tmp_path_factory.mktemp("bombs")
    declared = base / "declared.npz"
    _declared_bomb(declared, 4_000_000_000)
    inflating = base / "inflating.npz"  # 96 MiB of zeros in about 100 kB: a real one, inflating
    with zipfile.ZipFile(inflating, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("w.npy", "w") as member:
            member.write(_npy_header((96 * 2**18,)))
            for _ in range(96):
                member.write(bytes(2**20))
    assert inflating.stat().st_size < 1_000_000
    return {"declared": declared, "inflating": inflating}


@pytest.mark.parametrize("kind, message", [("declared", "declares 3.73 GiB"), ("inflating", "x)")])
def test_a_zip_bomb_is_refused_in_under_a_second_with_little_memory(bombs, kind, message):
    tracemalloc.start()
    began = time.perf_counter()
    try:
        with pytest.raises(convert.ConversionError, match="refused without decompressing") as e:
            weights.read(bombs[kind])
        seconds = time.perf_counter() - began
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert message in str(e.value)
    assert seconds < 1.0 and peak < 16 * 2**20, (seconds, peak)


def test_a_zip_bomb_through_predict_is_one_line(bombs, frame, tmp_path):
    proc = run("predict.py", f"--checkpoint={bombs['declared']}", TINY, frame, f"--out={tmp_path}")
    assert_one_line_error(proc, str(bombs["declared"]), "refused without decompressing")


def test_a_torch_archive_is_checked_before_torch_reads_it(tmp_path):
    torch = pytest.importorskip("torch")
    path = tmp_path / "weights.pth"
    torch.save({"w": torch.zeros(256)}, path)
    with zipfile.ZipFile(path) as archive:
        biggest = max(archive.infolist(), key=lambda i: i.file_size).filename
    _declare(path, biggest, 4_000_000_000)
    with pytest.raises(
        convert.ConversionError, match=r"refused without decompressing: .* declares"
    ):
        weights.read(path)


# ----------------------------------------------------------------------------------------------
# 7. The smaller ones
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [-3, 0])
def test_predict_batch_size_must_be_at_least_one(tmp_path, model_file, frame, size):
    proc = run(
        "predict.py", f"--checkpoint={model_file}", TINY, frame, f"--out={tmp_path / 'out'}",
        f"--batch_size={size}",
    )  # fmt: skip
    assert_one_line_error(proc, f"--batch_size={size}: must be at least 1")
    assert not (tmp_path / "out").exists()


def test_a_metrics_log_with_bytes_that_are_not_utf8_loses_only_that_line(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_bytes(b'{"step": 2, "a": 1}\n{"step": 3, "b": \xff}\n{"step": 4, "a": 2}\n')
    assert logs.drop_records_after(log, 4) == 1
    assert log.read_text().splitlines() == ['{"step": 2, "a": 1}', '{"step": 4, "a": 2}']


def test_a_finished_run_returns_the_evaluation_its_results_json_holds(tmp_path, capsys):
    """A re-run of a finished run (nothing to train) gives its recorded results as ``"eval"``, as a
    run that just evaluated does (bench/ablation.py scores runs whose record it lost by them)."""
    config = config_base.load_config("configs/synthetic.py:tiny")
    config.eval.at_end = True
    recorded = {"depth": {"model (median scaling)": {"abs_rel": 0.25}}, "checkpoint": {"step": 4}}
    (tmp_path / "results.json").write_text(json.dumps(recorded))
    finished = {"finished_before": True, "step": 4, "stopped_by": None}
    result = experiment._evaluate_at_end(config, tmp_path, dict(finished))
    assert result["eval"] == recorded
    assert "Its evaluation is in" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("results", [b"garbage \xff", b"[1, 2]", '{"checkpoint": {"step": 2}}'])
def test_a_finished_run_whose_results_json_is_not_its_evaluation_evaluates_again(
    finished_run, tmp_path, results
):
    workdir = copy_of(finished_run, tmp_path)
    path = workdir / "results.json"
    path.write_bytes(results if isinstance(results, bytes) else results.encode())
    proc = run("train.py", TINY, f"--workdir={workdir}", *SHORT, "--config.eval.at_end=True")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "already trained" in proc.stdout and ": evaluating the final checkpoint" in proc.stdout
    assert json.loads(path.read_text())["checkpoint"]["step"] == 4


@pytest.mark.slow
def test_skip_unreadable_names_a_bad_frame_once(kitti_copy, tmp_path):
    bad = kitti_copy / DRIVE / "image_02" / "data" / "0000000003.png"
    bad.write_bytes(bad.read_bytes()[:2000])
    proc = run(
        "train.py", KITTI_TINY, f"--config.data.root={kitti_copy}", f"--workdir={tmp_path / 'run'}",
        "--config.num_devices=1", "--config.data.skip_unreadable=True", "--config.eval.at_end=True",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = error_lines(proc)
    # One warning per unreadable sample's first sight, at most one per replaced position, and the
    # progress lines of the evaluation: not a traceback, not a record dumped per read.
    assert len(lines) <= 12, "\n".join(lines)
    assert sum("skipping unreadable" in line for line in lines) <= 3, "\n".join(lines)
    assert all("array(" not in line for line in lines), "\n".join(lines)


def test_network_kwargs_given_as_json_lists_build_hashable_modules():
    config = config_base.load_config("configs/synthetic.py:tiny")
    config.model.feature_kwargs = {"width": 16, "decoder_channels": [4, 8, 16, 32, 64]}
    nets = system.build_networks(config)
    assert nets.feature.decoder_channels == (4, 8, 16, 32, 64)
    hash(nets)  # jit keys on the networks: an unhashable attribute failed here
    params, _ = system.variable_shapes(nets, config.data)
    assert params["feature"]["encoder"]["conv1"]["kernel"].shape[-1] == 16


def test_storage_errors_name_the_path_and_what_to_do(tmp_path):
    import errno

    with pytest.raises(errors.StorageError, match=r"cannot write x\.npy: no space left .* free"):
        with files.storage_errors("x.npy"):
            raise OSError(errno.ENOSPC, "No space left on device", "x.npy")
    with pytest.raises(errors.StorageError, match="read-only file system; pass a folder on a"):
        with files.storage_errors():
            raise OSError(errno.EROFS, "Read-only file system", "y.json")
    with pytest.raises(FileNotFoundError):  # not a matter of the place: passed on as it is
        with files.storage_errors("z"):
            raise FileNotFoundError(errno.ENOENT, "No such file", "z")
