"""Multi-process data parallelism: two processes x two CPU devices equal one process x four."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np
import pytest

from suite_env import subprocess_env

WORKER = pathlib.Path(__file__).resolve().parent / "helpers" / "one_step_worker.py"


def _run(args, timeout=900):
    env = subprocess_env()
    env.pop("XLA_FLAGS", None)  # the worker sets its own device count and optimisation level
    return subprocess.Popen(
        [sys.executable, str(WORKER), *map(str, args)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path):
    portpicker = pytest.importorskip("portpicker")
    port = portpicker.pick_unused_port()
    single = _run([tmp_path / "single.npz", 1, 0, port, 4])
    out_single, _ = single.communicate(timeout=900)
    assert single.returncode == 0, out_single[-3000:]
    workers = [_run([tmp_path / "multi.npz", 2, i, port, 2]) for i in range(2)]
    outs = [w.communicate(timeout=900)[0] for w in workers]
    report = "\n".join(
        f"--- process {i} (exit {w.returncode}) ---\n{out[-2500:]}"
        for i, (w, out) in enumerate(zip(workers, outs))
    )
    assert all(w.returncode == 0 for w in workers), report
    a = np.load(tmp_path / "single.npz")
    b = np.load(tmp_path / "multi.npz")
    assert int(a["__devices"]) == int(b["__devices"]) == 4
    assert sorted(a.files) == sorted(b.files)
    np.testing.assert_allclose(a["__loss"], b["__loss"], rtol=1e-5)
    np.testing.assert_allclose(a["__grad_norm"], b["__grad_norm"], rtol=1e-4)
    assert float(a["__grad_norm"]) > 0  # a step that moved nothing would make the comparison empty
    # Adam's first step is about lr * sign(g): an element whose gradient is at rounding level may
    # flip sign between reduction orders and move by up to 2 lr; every other element must agree.
    lr = float(a["__lr"])
    keys = [k for k in a.files if not k.startswith("__")]
    diffs = np.concatenate([np.abs(a[k] - b[k]).ravel() for k in keys])
    assert diffs.max() <= 2.5 * lr, diffs.max()
    assert np.mean(diffs < 1e-6) > 0.99
