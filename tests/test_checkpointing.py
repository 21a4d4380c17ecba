"""Checkpoints: atomic saves survive SIGKILL, restore errors name the folder, best/latest kept."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.train import checkpointing

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_sigkill_during_save_leaves_previous_checkpoint(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [
            sys.executable,
            str(REPO / "tests" / "helpers" / "save_then_hang.py"),
            str(tmp_path / "ckpt"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    # Kill the moment step 2's temporary folder appears: the writer then still has 512 MB to write
    # before the commit (a rename), so the kill lands mid-save even on an idle machine.
    partial, deadline = None, time.time() + 300
    while time.time() < deadline and proc.poll() is None and partial is None:
        partial = next((tmp_path / "ckpt").glob("2.*"), None)
        time.sleep(0.001)
    proc.send_signal(signal.SIGKILL)
    out = proc.communicate(timeout=60)[0]
    assert partial is not None, f"step 2 never started saving:\n{out[-3000:]}"
    ckpt = checkpointing.Checkpointer(tmp_path / "ckpt", async_save=False)
    assert ckpt.latest_step() == 1
    template = {"step": jnp.asarray(0), "params": {"w": jnp.zeros((128, 1024, 1024), jnp.float32)}}
    state, data_state, meta = ckpt.restore(template)
    assert int(state["step"]) == 1 and data_state == {"position": 1} and meta["step"] == 1
    np.testing.assert_array_equal(np.asarray(state["params"]["w"][:2, :2, :2]), 1.0)


def test_keeps_latest_and_best(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path, keep=2, keep_best=1, async_save=False)
    losses = {1: 0.9, 2: 0.1, 3: 0.5, 4: 0.7, 5: 0.8}
    for step, loss in losses.items():
        ckpt.save(step, {"x": jnp.asarray(float(step))}, {}, val_loss=loss)
    ckpt.wait()
    assert sorted(ckpt.all_steps()) == [2, 4, 5]  # the best (2) and the last two


def test_missing_and_corrupted_checkpoints_name_the_folder(tmp_path):
    ckpt = checkpointing.Checkpointer(tmp_path / "none", async_save=False)
    with pytest.raises(checkpointing.CheckpointError, match="no checkpoint found"):
        ckpt.restore({"x": jnp.zeros(())})
    ckpt = checkpointing.Checkpointer(tmp_path / "bad", async_save=False)
    ckpt.save(3, {"x": jnp.arange(4.0)}, {})
    ckpt.wait()
    for path in (tmp_path / "bad" / "3" / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"not a checkpoint")
    with pytest.raises(checkpointing.CheckpointError, match=str(tmp_path / "bad" / "3")):
        ckpt.restore({"x": jnp.zeros(4)})
