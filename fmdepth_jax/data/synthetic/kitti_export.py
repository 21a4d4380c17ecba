"""Synthetic drives written as a folder in the KITTI raw layout (``export_kitti_layout``): images,
calibration, OXTS packets, projected depth and split files, readable by the KITTI sources."""

from __future__ import annotations

import math
import os
import pathlib
from typing import Any

import cv2
import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K
from fmdepth_jax.data.synthetic.source import world_seed
from fmdepth_jax.data.synthetic.street import FAR_DEPTH_M, STEREO_BASELINE_M
from fmdepth_jax.data.synthetic.world import SyntheticWorld, _to_uint8


def _timestamp(date: str, frame: int) -> str:
    """A KITTI-style timestamp line at 10 Hz: ``yyyy-mm-dd hh:mm:ss.nnnnnnnnn``."""
    seconds, tenth = divmod(int(frame), 10)
    minutes, sec = divmod(seconds, 60)
    hours, minute = divmod(minutes, 60)
    day = date.replace("_", "-")
    return f"{day} {hours:02d}:{minute:02d}:{sec:02d}.{tenth * 100_000_000:09d}\n"


def _fmt(values) -> str:
    return " ".join(f"{float(v):e}" for v in np.ravel(values))


def _cam_to_cam_text(K: np.ndarray, height: int, width: int) -> str:
    """calib_cam_to_cam.txt text: cameras 00/02 at the origin, 01/03 0.54 m to their right,
    no distortion, identity rectification."""
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam in range(4):
        tx = -STEREO_BASELINE_M if cam in (1, 3) else 0.0
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = K[0, 0] * tx  # as in KITTI: P_rect = K [I | t], t = -camera centre
        lines += [
            f"S_{cam:02d}: {_fmt([width, height])}",
            f"K_{cam:02d}: {_fmt(K)}",
            f"D_{cam:02d}: {_fmt(np.zeros(5))}",
            f"R_{cam:02d}: {_fmt(np.eye(3))}",
            f"T_{cam:02d}: {_fmt([tx, 0.0, 0.0])}",
            f"S_rect_{cam:02d}: {_fmt([width, height])}",
            f"R_rect_{cam:02d}: {_fmt(np.eye(3))}",
            f"P_rect_{cam:02d}: {_fmt(P)}",
        ]
    return "\n".join(lines) + "\n"


# Velodyne axes (x forward, y left, z up) to camera axes (x right, y down, z forward), no offset:
# then a Velodyne point's forward coordinate equals its camera-z depth.
_VELO_TO_CAM_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

# OXTS packets: the IMU coincides with the Velodyne (identity calib_imu_to_velo), and the OXTS
# world is east-north-up with the drive heading east, i.e. the world axes are the Velodyne axes
# of an unrotated camera. Positions go through the KITTI devkit's Mercator projection (scale
# cos(lat0), lat0 = the first packet's latitude) around an arbitrary reference point.
_EARTH_RADIUS_M = 6378137.0
_OXTS_LAT0, _OXTS_LON0, _OXTS_ALT0 = 49.0, 8.4, 110.0
_OXTS_FIELDS = (
    "lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl wu "
    "pos_accuracy vel_accuracy navstat numsats posmode velmode orimode"
).split()


def _oxts_packets(world: SyntheticWorld) -> np.ndarray:
    """[N,30] OXTS packets of the left camera's drive (only the pose fields are simulated)."""
    T_imu_to_cam = np.eye(4)
    T_imu_to_cam[:3, :3] = _VELO_TO_CAM_R
    A = np.eye(4)  # our world (x right, y down, z forward) -> east-north-up
    A[:3, :3] = _VELO_TO_CAM_R.T
    poses = [A @ world.camera_to_world(f, "l") @ T_imu_to_cam for f in range(world.num_frames)]
    scale = math.cos(math.radians(_OXTS_LAT0))
    north0 = math.log(math.tan(math.radians(90.0 + _OXTS_LAT0) / 2))
    mercator0 = np.array(
        [
            scale * _EARTH_RADIUS_M * math.radians(_OXTS_LON0),
            scale * _EARTH_RADIUS_M * north0,
            _OXTS_ALT0,
        ]
    )
    packets = np.zeros((len(poses), len(_OXTS_FIELDS)))
    for i, T in enumerate(poses):
        # Positions relative to the first frame, so that the first packet sits at lat0 exactly.
        tx, ty, alt = T[:3, 3] - poses[0][:3, 3] + mercator0
        R = T[:3, :3]  # = Rz(yaw) Ry(pitch) Rx(roll)
        packets[i, :6] = (
            math.degrees(2.0 * math.atan(math.exp(ty / (scale * _EARTH_RADIUS_M)))) - 90.0,
            math.degrees(tx / (scale * _EARTH_RADIUS_M)),
            alt,
            math.atan2(R[2, 1], R[2, 2]),
            -math.asin(max(-1.0, min(1.0, R[2, 0]))),
            math.atan2(R[1, 0], R[0, 0]),
        )
    return packets


def _write_oxts(world: SyntheticWorld, drive_dir: pathlib.Path, date: str) -> None:
    """``oxts/data/*.txt`` (30 numbers a line), ``oxts/timestamps.txt``, ``oxts/dataformat.txt``."""
    data = drive_dir / "oxts" / "data"
    data.mkdir(parents=True, exist_ok=True)
    for f, packet in enumerate(_oxts_packets(world)):
        values = [f"{v:.15g}" for v in packet[:25]] + [str(int(v)) for v in packet[25:]]
        (data / f"{f:010d}.txt").write_text(" ".join(values) + "\n")
    (drive_dir / "oxts" / "timestamps.txt").write_text(
        "".join(_timestamp(date, f) for f in range(world.num_frames))
    )
    (drive_dir / "oxts" / "dataformat.txt").write_text(
        "synthetic OXTS packets: lat, lon (deg), alt (m), roll, pitch, yaw (rad) describe the "
        "simulated drive; all other fields are not simulated and written as 0\n"
        + "".join(f"{name}\n" for name in _OXTS_FIELDS)
    )


def export_kitti_layout(
    out_dir: str | os.PathLike,
    *,
    num_train_drives: int = 2,
    num_test_drives: int = 1,
    frames_per_drive: int = 20,
    height: int = 192,
    width: int = 640,
    seed: int = 0,
    date: str = "2000_01_01",
    far_depth: float = FAR_DEPTH_M,
) -> dict[str, Any]:
    """Write synthetic drives as a folder in the KITTI raw layout (readable like kitti_raw_tiny).

    Layout under ``out_dir``:
      ``<date>/calib_cam_to_cam.txt`` (K, P_rect_00..03, R_rect, S_rect ...; camera 03 is 0.54 m
      right of 02, so (P_rect_02[0,3] - P_rect_03[0,3]) / fx = 0.54), ``calib_velo_to_cam.txt``
      (an axis permutation, T = 0: a point's Velodyne x is its camera depth) and
      ``calib_imu_to_velo.txt`` (identity);
      ``<date>/<date>_drive_XXXX_sync/image_0{2,3}/data/0000000000.png`` (RGB) with
      ``timestamps.txt`` (10 Hz); ground-truth depth of both cameras as
      ``proj_depth/groundtruth/image_0{2,3}/*.png`` (uint16, depth * 256, 0 = invalid, as the
      KITTI depth benchmark) and ``proj_depth/velodyne/image_0{2,3}/*.npz`` (key
      ``velodyne_depth``, float32 metres, 0 = invalid, as kitti_raw_tiny); the sky and
      everything at ``far_depth`` is written as 0 ("no return");
      ``poses/<date>_drive_XXXX_sync.txt``: left-camera (02) poses in the KITTI odometry format
      (12 numbers a line, camera-i points -> camera-0 points of the drive);
      ``splits/synthetic/{train,test}_files.txt``: ``date/drive frame side`` lines (frames that
      have both neighbours; train lists both cameras, test the left one, like the Eigen split).
    Train drives are numbered from 0001 and use train worlds, test drives from 0101 with test
    worlds (``world_seed(split, i, seed)``). ``oxts/`` packets carry the left camera's
    trajectory (lat/lon/alt/roll/pitch/yaw through the devkit's Mercator convention; the other
    24 fields are 0). No Velodyne scans are written.

    Returns: dict with ``root`` (Path), ``train_files``/``test_files`` (Paths) and ``drives``
    (list of (split, drive folder Path, world seed)).
    """
    if frames_per_drive < 3:
        raise ValueError(
            f"export_kitti_layout: frames_per_drive must be >= 3 (a target needs two "
            f"neighbours), got {frames_per_drive}."
        )
    root = pathlib.Path(out_dir)
    date_dir = root / date
    date_dir.mkdir(parents=True, exist_ok=True)
    K = KITTI_NORMALIZED_K.astype(np.float64) * np.array([[width], [height], [1.0]])
    stamp = "calib_time: 01-Jan-2000 00:00:00\n"
    (date_dir / "calib_cam_to_cam.txt").write_text(_cam_to_cam_text(K, height, width))
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"{stamp}R: {_fmt(_VELO_TO_CAM_R)}\nT: {_fmt(np.zeros(3))}\n"
        f"delta_f: {_fmt(np.zeros(2))}\ndelta_c: {_fmt(np.zeros(2))}\n"
    )
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"{stamp}R: {_fmt(np.eye(3))}\nT: {_fmt(np.zeros(3))}\n"
    )
    split_dir = root / "splits" / "synthetic"
    split_dir.mkdir(parents=True, exist_ok=True)
    (root / "poses").mkdir(exist_ok=True)

    lines: dict[str, list[str]] = {"train": [], "test": []}
    drives = []
    plan = [("train", i, 1 + i) for i in range(num_train_drives)]
    plan += [("test", i, 101 + i) for i in range(num_test_drives)]
    for split, index, number in plan:
        wseed = world_seed(split, index, seed)
        world = SyntheticWorld(wseed, frames_per_drive, far_depth)
        drive = f"{date}_drive_{number:04d}_sync"
        _write_drive(world, date_dir / drive, date, height, width)
        _write_oxts(world, date_dir / drive, date)
        poses = [world.relative_pose((f, "l"), (0, "l"))[:3] for f in range(frames_per_drive)]
        (root / "poses" / f"{drive}.txt").write_text("".join(_fmt(p) + "\n" for p in poses))
        drives.append((split, date_dir / drive, wseed))
        sides = ("l", "r") if split == "train" else ("l",)
        targets = range(1, frames_per_drive - 1)
        lines[split] += [f"{date}/{drive} {f} {side}" for f in targets for side in sides]

    paths = {}
    for split in ("train", "test"):
        path = split_dir / f"{split}_files.txt"
        path.write_text("".join(line + "\n" for line in lines[split]))
        paths[f"{split}_files"] = path
    return dict(root=root, drives=drives, **paths)


def _write_drive(
    world: SyntheticWorld, drive_dir: pathlib.Path, date: str, height: int, width: int
) -> None:
    """Images, timestamps and ground-truth depth of both cameras of one drive."""
    stamps = "".join(_timestamp(date, f) for f in range(world.num_frames))
    for cam, side in (("image_02", "l"), ("image_03", "r")):
        img_dir = drive_dir / cam / "data"
        gt_dir = drive_dir / "proj_depth" / "groundtruth" / cam
        npz_dir = drive_dir / "proj_depth" / "velodyne" / cam
        for folder in (img_dir, gt_dir, npz_dir):
            folder.mkdir(parents=True, exist_ok=True)
        (drive_dir / cam / "timestamps.txt").write_text(stamps)
        for f in range(world.num_frames):
            r = world.render(f, side, height, width)
            name = f"{f:010d}"
            depth = np.where(r["depth"] < world.far_depth, r["depth"], 0.0).astype(np.float32)
            bgr = cv2.cvtColor(_to_uint8(r["image"]), cv2.COLOR_RGB2BGR)
            depth_png = np.round(depth * 256.0).clip(0, 65535).astype(np.uint16)
            for path, image in (
                (img_dir / f"{name}.png", bgr),
                (gt_dir / f"{name}.png", depth_png),
            ):
                if not cv2.imwrite(str(path), image):
                    raise OSError(
                        f"export_kitti_layout: could not write {path}; check the folder "
                        f"is writable and has space."
                    )
            np.savez_compressed(npz_dir / f"{name}.npz", velodyne_depth=depth)
