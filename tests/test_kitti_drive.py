"""The real-drive job (configs/kitti_drive.py): its OXTS trajectory, the row prior, the pose
baselines, and the whole command at test size on the shared drive 2011_09_26_drive_0005."""

from __future__ import annotations

import datetime
import json
import subprocess
import sys

import numpy as np
import pytest

from fmdepth_jax.data import kitti
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.evaluation import drive_poses
from suite_env import ROOT, missing, subprocess_env

DRIVE = "2011_09_26/2011_09_26_drive_0005_sync"


@pytest.fixture(scope="module")
def drive(shared_data):
    root = shared_data / "kitti_raw_0005"
    if not root.is_dir():
        missing(f"{root} is absent", "add the drive to the real-data folder")
    return root


def _integrated_speed_distance(drive_dir, frames) -> float:
    """Distance travelled between the frames from the OXTS ground speeds (vf, vl, vu) over the
    camera timestamps (trapezoid rule): independent of the positions and angles the trajectory uses."""
    stamps = (drive_dir / "image_02" / "timestamps.txt").read_text().split("\n")
    times = [datetime.datetime.fromisoformat(stamps[f].strip()[:26]).timestamp() for f in frames]
    speeds = [
        np.linalg.norm(kitti.read_oxts_packet(drive_dir / "oxts" / "data" / f"{f:010d}.txt")[8:11])
        for f in frames
    ]
    return float(np.trapezoid(speeds, times))


def _haversine_m(lat1, lon1, lat2, lon2) -> float:
    """Great-circle distance on the sphere of KITTI's Earth radius."""
    lat1, lon1, lat2, lon2 = map(np.radians, (lat1, lon1, lat2, lon2))
    h = (
        np.sin((lat2 - lat1) / 2) ** 2
        + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    )
    return float(2 * kitti.EARTH_RADIUS * np.arcsin(np.sqrt(h)))


def test_oxts_trajectory_against_the_speeds_and_the_great_circle(drive):
    drive_dir = drive / DRIVE
    calib = kitti.load_raw_calibration(drive / "2011_09_26")
    frames = list(range(124))
    poses = drive_poses.drive_camera_poses(drive_dir, calib, frames)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    # The drive is never static: 0.26-0.71 m a frame at 10 Hz (PROVENANCE).
    assert 0.2 < steps.min() and steps.max() < 0.8
    # The unit's integrated speeds say 52.7 m; its positions 51.1 m: they agree to about 3 %.
    speed_distance = _integrated_speed_distance(drive_dir, frames)
    assert abs(steps.sum() - speed_distance) < 0.05 * speed_distance, (steps.sum(), speed_distance)
    # The camera is rigidly mounted: its centre keeps one distance from the IMU's, the length of
    # the calibrated IMU -> camera translation.
    packets = np.stack(
        [kitti.read_oxts_packet(drive_dir / "oxts" / "data" / f"{f:010d}.txt") for f in frames]
    )
    imu = kitti.oxts_to_poses(packets[:, :6])
    lever = np.linalg.norm(np.linalg.inv(kitti.T_cam_imu(calib, 2))[:3, 3])
    np.testing.assert_allclose(
        np.linalg.norm(poses[:, :3, 3] - imu[:, :3, 3], axis=1), lever, rtol=1e-9
    )
    # Mercator with the first packet's scale against the great circle, start to end (horizontal).
    start_to_end = np.linalg.norm((imu[-1, :3, 3] - imu[0, :3, 3])[:2])
    great_circle = _haversine_m(packets[0, 0], packets[0, 1], packets[-1, 0], packets[-1, 1])
    assert abs(start_to_end - great_circle) < 1e-3 * great_circle, (start_to_end, great_circle)
    # The camera looks along +z: the car drives forwards, so the last camera centre lies ahead of
    # the first camera.
    first_to_last = np.linalg.inv(poses[0]) @ poses[-1]
    assert first_to_last[2, 3] > 0.8 * np.linalg.norm(first_to_last[:3, 3])


def test_row_prior_by_hand():
    gts = np.zeros((2, 4, 3))
    gts[0, 1] = [10.0, 0.0, 12.0]
    gts[1, 1] = [14.0, 90.0, 0.0]  # 90 m is past the 80 m cap: not counted
    gts[0, 3] = [5.0, 6.0, 7.0]
    gts[1, 3] = [8.0, 0.0, 0.0]
    prior = depth_eval.row_prior(gts, max_depth=80.0)
    # Row 1: median of 10, 12, 14 = 12. Row 3: median of 5, 6, 7, 8 = 6.5. Rows 0 and 2 take the
    # nearest row with data (row 0 -> 1; row 2 is as near to 1 as to 3: the first, row 1).
    np.testing.assert_allclose(prior[:, 0], [12.0, 12.0, 12.0, 6.5])
    assert prior.shape == (4, 3) and np.all(prior == prior[:, :1])


def test_low_texture_mask_by_hand():
    # Left half: a horizontal ramp of 0.004 per pixel (grey); right half: a vertical ramp of 0.03
    # per pixel. The Sobel/8 magnitude of a ramp is its slope, so with the 0.01 threshold the left
    # half is low-texture and the right half is not; the seam reaches 5 pixels each way (Sobel's 1, the 9-wide window's 4).
    h, w = 20, 40
    image = np.zeros((h, w, 3), np.float32)
    image[:, : w // 2] = (0.004 * np.arange(w // 2))[None, :, None]
    image[:, w // 2 :] = (0.03 * np.arange(h))[:, None, None] * np.ones((1, w // 2, 1))
    mask = depth_eval.low_texture_mask(image[None], threshold=0.01)[0]
    assert mask.shape == (h, w)
    assert mask[:, : w // 2 - 5].all()
    assert not mask[1:-1, w // 2 + 5 :].any()
    # Nearest resizing to a ground-truth shape keeps the halves.
    native = depth_eval.low_texture_mask(image[None], (40, 80), threshold=0.01)[0]
    assert native[:, :30].all() and not native[2:-2, 48:].any()
    # A threshold below the left slope marks nothing there.
    assert not depth_eval.low_texture_mask(image[None], threshold=0.003)[0][
        1:-1, 2 : w // 2 - 4
    ].any()


def test_constant_velocity_is_exact_on_a_steady_drive_and_ate_ignores_scale():
    # A car turning at a constant rate and speed: every step is the same, so the constant-velocity
    # baseline reproduces it and its ATE is zero; a prediction at a third of the scale is fitted.
    step = np.eye(4)
    angle = 0.05
    step[:3, :3] = [
        [np.cos(angle), 0, np.sin(angle)],
        [0, 1, 0],
        [-np.sin(angle), 0, np.cos(angle)],
    ]
    step[:3, 3] = [0.02, 0.0, -0.8]  # camera i -> camera i+1 (points move back as the car moves on)
    poses = [np.eye(4)]
    for _ in range(9):
        poses.append(poses[-1] @ np.linalg.inv(step))
    poses = np.stack(poses)
    cv = drive_poses.constant_velocity_transforms(poses)
    np.testing.assert_allclose(cv, np.repeat(step[None], 9, axis=0), atol=1e-12)
    assert drive_poses.snippet_errors(cv, poses)["ate_mean"] < 1e-9
    third = cv.copy()
    third[:, :3, 3] /= 3
    assert drive_poses.snippet_errors(third, poses)["ate_mean"] < 1e-9
    # A prediction that only slides sideways: each snippet's error by hand, Zhou et al.'s
    # expression sqrt(sum of squared errors) / 5 after the least-squares scale.
    sideways = np.repeat(np.eye(4)[None], 9, axis=0)
    sideways[:, 0, 3] = 0.01
    p = np.outer(np.arange(5), [-0.01, 0.0, 0.0])  # camera centres in each snippet's first camera
    by_hand = []
    for start in range(6):
        g = (np.linalg.inv(poses[start]) @ poses[start : start + 5])[:, :3, 3]
        s = np.sum(g * p) / np.sum(p * p)
        by_hand.append(np.sqrt(np.sum((s * p - g) ** 2)) / 5)
    r = drive_poses.snippet_errors(sideways, poses)
    assert r["num_snippets"] == 6
    np.testing.assert_allclose(
        [r["ate_mean"], r["ate_std"]], [np.mean(by_hand), np.std(by_hand)], rtol=1e-9
    )
    assert r["ate_mean"] > 0.1


def test_scored_window_of_the_shared_drive(drive):
    source = kitti.KittiRawSource(
        drive, drive / "splits" / "val_files.txt", frame_ids=(0,), depth="none"
    )
    windows = drive_poses.scored_windows(source)
    assert windows == {DRIVE: list(range(96, 124))}


@pytest.mark.slow
def test_the_drive_job_at_test_size(drive, tmp_path):
    workdir = tmp_path / "run"
    env = subprocess_env(FMDEPTH_SHARED_DATA=str(drive.parent))
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "--config=configs/kitti_drive.py:tiny",
            "--config.num_devices=1",
            f"--workdir={workdir}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "14 images" in out and "Velodyne scan: 14" in out
    for row in (
        "model (median scaling)",
        "constant depth (median scaling)",
        "row prior (median scaling)",
        "stereo scale",
        "constant velocity",
    ):
        assert row in out, row
    results = json.loads((workdir / "results.json").read_text())
    model, rows = (
        results["depth"]["model (median scaling)"],
        results["depth"]["row prior (median scaling)"],
    )
    assert 0 < model["abs_rel"] and 0 < rows["abs_rel"] < 0.5
    poses = results["drive_poses"][DRIVE]
    assert poses["frames"] == [96, 123]
    window_speeds = _integrated_speed_distance(drive / DRIVE, range(96, 124))
    assert abs(poses["path_length_m"] - window_speeds) < 0.05 * window_speeds
    assert poses["constant velocity"]["num_snippets"] == 24
    assert (workdir / "depth_examples.png").is_file()
    # evaluate.py reads the networks back from the checkpoint (PoseNet included) and scores the same.
    again = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            "--config=configs/kitti_drive.py:tiny",
            "--config.num_devices=1",
            f"--workdir={tmp_path / 'eval'}",
            f"--checkpoint={workdir}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    reread = json.loads((tmp_path / "eval" / "results.json").read_text())
    for key in ("model (median scaling)", "row prior (median scaling)"):
        assert reread["depth"][key]["abs_rel"] == pytest.approx(
            results["depth"][key]["abs_rel"], rel=1e-4
        )
    assert reread["drive_poses"][DRIVE]["model"]["ate_mean"] == pytest.approx(
        poses["model"]["ate_mean"], rel=1e-4
    )
