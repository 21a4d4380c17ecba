"""PoseNet on a KITTI raw drive against its OXTS trajectory (the 5-frame ATE of Zhou et al.).

The ground truth is the left colour camera's trajectory from the drive's OXTS packets, in the
KITTI devkit's convention: Mercator position with the scale cos(lat0) of the drive's first packet,
IMU -> Velodyne -> camera 0 -> rectified camera 2 through the date's calibration
(``kitti.T_cam_imu``). The scored window runs from the first to one past the last frame of the test
split's lines of that drive (so every scored frame starts or ends a pair). Each 5-frame snippet is
scored after aligning its start and fitting one scale (``odometry.snippet_ate``), beside a
constant-velocity baseline: every step is the window's mean ground-truth step.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np

from fmdepth_jax.data import kitti
from fmdepth_jax.data.kitti.sources import _find_image
from fmdepth_jax.evaluation import odometry, odometry_run

SNIPPET_LENGTH = 5


def drive_camera_poses(
    drive_dir: str | pathlib.Path,
    calib: kitti.KittiCalibration,
    frames: Sequence[int],
    *,
    cam: int = 2,
) -> np.ndarray:
    """Camera ``cam`` -> world poses [N,4,4] float64 of ``frames`` of a raw drive, from its OXTS.

    World is the IMU frame of frame ``frames[0]``; the Mercator scale comes from the drive's packet 0
    (as the devkit does), or from the first listed frame when packet 0 is absent.
    """
    drive = pathlib.Path(drive_dir)
    frames = [int(f) for f in frames]
    if not frames:
        raise ValueError("drive_camera_poses: no frames given")
    packets = np.stack(
        [kitti.read_oxts_packet(drive / "oxts" / "data" / f"{f:010d}.txt")[:6] for f in frames]
    )
    first = drive / "oxts" / "data" / f"{0:010d}.txt"
    lat0 = kitti.read_oxts_packet(first)[0] if first.is_file() else packets[0, 0]
    T_world_imu = kitti.oxts_to_poses(packets, lat0)
    return T_world_imu @ np.linalg.inv(kitti.T_cam_imu(calib, cam))


def constant_velocity_transforms(gt_poses: np.ndarray) -> np.ndarray:
    """Target -> next transforms [N-1,4,4] that repeat the mean ground-truth step of ``gt_poses``.

    The mean step is the mean translation and mean axis-angle rotation of the N-1 steps (each step
    maps camera-i points into camera i+1), so a straight, steady drive is predicted exactly.
    """
    gt = odometry.to_homogeneous(gt_poses)
    steps = np.linalg.inv(gt[1:]) @ gt[:-1]  # camera i -> camera i+1
    mean_t = steps[:, :3, 3].mean(axis=0)
    mean_r = np.mean([_log_rotation(R) for R in steps[:, :3, :3]], axis=0)
    step = np.eye(4)
    step[:3, :3] = _exp_rotation(mean_r)
    step[:3, 3] = mean_t
    return np.repeat(step[None], gt.shape[0] - 1, axis=0)


def _log_rotation(R: np.ndarray) -> np.ndarray:
    """[3,3] rotation -> axis-angle [3] (angles below pi)."""
    cos = np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (
        2.0 * np.sin(angle)
    )
    return axis * angle


def _exp_rotation(v: np.ndarray) -> np.ndarray:
    """Axis-angle [3] -> rotation [3,3] (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def snippet_errors(
    target_to_next: np.ndarray, gt_poses: np.ndarray, length: int = SNIPPET_LENGTH
) -> dict:
    """The ATE of every ``length``-frame snippet: mean, std and per snippet (metres).

    Zhou et al.'s expression (sqrt of the summed squared errors over the snippet, divided by its
    length), which the published tables use: ``odometry.snippet_ate(monodepth2_normalisation=True)``.
    """
    gt = odometry.to_homogeneous(gt_poses)
    pred = odometry.trajectory_from_target_to_next(
        np.asarray(target_to_next, np.float64), initial=gt[0]
    )
    ate = odometry.snippet_ate(
        odometry.snippets_from_trajectory(pred, length),
        odometry.snippets_from_trajectory(gt, length),
        monodepth2_normalisation=True,
    )
    return {
        "ate_mean": ate["ate_mean"],
        "ate_std": ate["ate_std"],
        "num_snippets": int(len(ate["per_snippet"])),
    }


def scored_windows(source: kitti.KittiRawSource) -> dict[str, list[int]]:
    """{drive folder: frames first..last+1} of the test split's lines, per drive; the last frame's
    successor is dropped when the drive does not have it."""
    frames: dict[str, list[int]] = {}
    for entry in source.entries:
        frames.setdefault(entry.folder, []).append(entry.frame)
    windows = {}
    for folder, listed in frames.items():
        images = source.data_root / folder / "image_02" / "data"
        last = max(listed) + 1
        if not any((images / f"{last:010d}.{ext}").is_file() for ext in ("png", "jpg")):
            last -= 1
        windows[folder] = list(range(min(listed), last + 1))
    return windows


def evaluate_drive_poses(
    config, nets, params: dict, batch_stats: dict, source: kitti.KittiRawSource
) -> dict:
    """PoseNet's 5-frame ATE on each drive of the test split, beside the constant-velocity baseline.

    Returns {drive folder: {"frames": [first, last], "path_length_m", "model": {ate_mean, ate_std,
    num_snippets}, "constant velocity": {...}}}.
    """
    results = {}
    for folder, frames in scored_windows(source).items():
        if len(frames) < SNIPPET_LENGTH:
            raise ValueError(
                f"pose evaluation of {folder}: the scored window {frames[0]}..{frames[-1]} has "
                f"fewer than {SNIPPET_LENGTH} frames"
            )
        date = folder.split("/")[0]
        drive = source.data_root / folder
        gt = drive_camera_poses(drive, source.calibration(date), frames)
        paths = [_find_image(drive / "image_02" / "data" / f"{f:010d}", "auto")[0] for f in frames]
        images = odometry_run.read_sequence_frames(
            paths, config.data.pose_height, config.data.pose_width
        )
        T = odometry_run.predict_sequence_poses(
            nets, params, batch_stats, images, batch_size=config.eval.batch_size
        )
        results[folder] = {
            "frames": [frames[0], frames[-1]],
            "path_length_m": float(odometry.trajectory_distances(gt)[-1]),
            "model": snippet_errors(T, gt),
            "constant velocity": snippet_errors(constant_velocity_transforms(gt), gt),
        }
    return results


def format_drive_pose_table(results: dict) -> str:
    """Rows drive | frames | length | model ATE | constant-velocity ATE (metres, mean ± std)."""
    header = (
        f"{'drive':>28} {'frames':>9} {'length m':>9} {'model ATE m':>17} {'constant velocity':>17}"
    )
    lines = [header, "-" * len(header)]
    for folder, r in results.items():
        cells = [
            f"{r[k]['ate_mean']:.4f} ± {r[k]['ate_std']:.4f}"
            for k in ("model", "constant velocity")
        ]
        span = f"{r['frames'][0]}-{r['frames'][1]}"
        lines.append(
            f"{folder.split('/')[-1]:>28} {span:>9} {r['path_length_m']:>9.2f} {cells[0]:>17} {cells[1]:>17}"
        )
    return "\n".join(lines)
