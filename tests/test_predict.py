"""predict.py: a 2-step tiny run, then depth for PNGs and a video through the command line; the
written depth equals the model's own prediction x 36 (the tiny config is stereo-trained)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.deploy import predict
from suite_env import load_script, subprocess_env

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG_FILE = ROOT / "configs" / "synthetic.py"


def tiny_config():
    config = load_script("synthetic_config", CONFIG_FILE).get_config("tiny")
    config.eval.at_end = False
    config.train.num_steps = 2
    config.train.val_batches = 0  # no validation compile: this test is about predict.py
    return config


def _write_png(path: pathlib.Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _frames(height: int, width: int, count: int, seed: int) -> np.ndarray:
    """Smooth colourful frames (uint8 [count,H,W,3]) that survive video compression."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    out = []
    for k in range(count):
        phase = seed + 0.7 * k
        rgb = np.stack(
            [np.sin(xx / 9.0 + phase), np.cos(yy / 7.0 - phase), np.sin((xx + yy) / 13.0)], -1
        )
        out.append(((rgb * 0.5 + 0.5) * 255).astype(np.uint8))
    return np.stack(out)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("predict")
    workdir = base / "run"
    config = tiny_config()
    # train.py runs training.train(config, workdir) with these overrides (those of tiny_config).
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            f"--config={CONFIG_FILE}:tiny",
            f"--workdir={workdir}",
            "--config.eval.at_end=False",
            "--config.train.num_steps=2",
            "--config.train.val_batches=0",
            "--config.num_devices=1",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (workdir / "config.json").is_file()
    inputs = base / "inputs"
    inputs.mkdir()
    _write_png(inputs / "a.png", _frames(50, 150, 1, 0)[0])  # other sizes than the model's 64x96
    _write_png(inputs / "b.png", _frames(128, 192, 1, 1)[0])
    video = inputs / "clip.avi"
    frames = _frames(48, 80, 3, 2)
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (80, 48))
    assert writer.isOpened()
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return dict(config=config, workdir=workdir, inputs=inputs, video=video, base=base)


@pytest.mark.slow
def test_command_line_writes_depth_and_pictures(run):
    out = run["base"] / "out"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "predict.py"),
            f"--checkpoint={run['workdir']}",
            str(run["inputs"] / "a.png"),
            str(run["inputs"] / "b.png"),
            str(run["video"]),
            f"--out={out}",
            "--batch_size=2",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "metres" in proc.stderr and "36 x predicted depth" in proc.stderr
    assert "5/5 frames" in proc.stderr  # progress line
    config = run["config"]
    h, w = config.data.height, config.data.width
    names = ["a", "b", "clip_000000", "clip_000001", "clip_000002"]
    summary = json.loads((out / "predictions.json").read_text())
    assert sorted(summary["files"]) == sorted(names)
    assert summary["stereo"] is True and summary["scale"] == 36.0
    for name in names:
        depth = np.load(out / f"{name}.npy")
        assert depth.shape == (h, w) and depth.dtype == np.float32 and np.all(depth > 0)
        picture = cv2.imread(str(out / f"{name}_disp.png"))
        assert picture.shape == (h, w, 3)
    # The video's movie: its 3 frames above their disparity, the bottom half the PNGs' pictures.
    assert summary["videos"] == {str(run["video"]): "clip_disp.mp4"}
    movie = cv2.VideoCapture(str(out / "clip_disp.mp4"))
    assert int(movie.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    ok, frame = movie.read()
    assert ok and frame.shape == (2 * h, w, 3)
    first = cv2.imread(str(out / "clip_000000_disp.png")).astype(np.float32)
    assert (
        np.abs(frame[h:].astype(np.float32) - first).mean() < 12
    )  # MPEG-4's loss, not another picture

    # Independent expectation: restore the checkpoint here, resize as the pipeline does, predict.
    from fmdepth_jax import system
    from fmdepth_jax.data import pipeline
    from fmdepth_jax.train import checkpointing

    raw = checkpointing.Checkpointer(run["workdir"] / "checkpoints", async_save=False).restore_raw()
    nets = system.build_networks(config)
    image = cv2.cvtColor(cv2.imread(str(run["inputs"] / "b.png")), cv2.COLOR_BGR2RGB)
    resized = pipeline.resize_frames(image[None], h, w).astype(np.float32) / 255.0
    expected = np.asarray(
        system.predict_depth(nets, raw["params"], raw["batch_stats"], jnp.asarray(resized))
    )[0]
    np.testing.assert_allclose(np.load(out / "b.npy"), 36.0 * expected, rtol=1e-4)


@pytest.mark.slow
def test_native_size_and_config_override(run):
    out = run["base"] / "native"
    config = run["config"]
    summary = predict.predict_files(
        run["workdir"] / "checkpoints",
        [str(run["inputs"] / "a.png")],
        out,
        config=config,
        native_size=True,
        progress=False,
    )
    assert summary["resolution"] == "native input size"
    assert np.load(out / "a.npy").shape == (50, 150)


def test_config_json_round_trip(tmp_path):
    config = tiny_config()
    (tmp_path / "config.json").write_text(config.to_json_best_effort(indent=2))
    loaded = predict.config_from_json(tmp_path / "config.json")
    assert loaded.data.frame_ids == (0, -1, 1, "s")
    assert loaded.model.depth_kwargs.stage_sizes == tuple(config.model.depth_kwargs.stage_sizes)
    assert loaded.data.height == config.data.height and loaded.loss.automask is None


def test_clear_errors_for_missing_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.png does not exist"):
        predict.expand_inputs([str(tmp_path / "nothing.png")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="contains no"):
        predict.expand_inputs([str(tmp_path / "empty")])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="unknown file type"):
        predict.expand_inputs([str(tmp_path / "notes.txt")])
    with pytest.raises(ValueError, match="no inputs"):
        predict.expand_inputs([])
    with pytest.raises(ValueError, match="missing_run: no such file or folder"):
        predict.load_model(tmp_path / "missing_run")
    with pytest.raises(ValueError, match="no checkpoints/, no numbered step folders"):
        predict.load_model(tmp_path)
    # Folders are searched recursively and sorted; step folders are recognised.
    (tmp_path / "imgs" / "sub").mkdir(parents=True)
    _write_png(tmp_path / "imgs" / "sub" / "z.png", _frames(8, 8, 1, 0)[0])
    _write_png(tmp_path / "imgs" / "y.jpg", _frames(8, 8, 1, 0)[0])
    assert [p.name for _, p in predict.expand_inputs([str(tmp_path / "imgs")])] == [
        "z.png",
        "y.jpg",
    ]


def test_command_line_error_is_a_message_not_a_traceback(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "predict.py"),
            f"--checkpoint={tmp_path}",
            str(tmp_path / "missing.png"),
            f"--out={tmp_path / 'out'}",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=300,
    )
    assert proc.returncode != 0
    assert "missing.png does not exist" in proc.stderr
    assert "Traceback" not in proc.stderr
