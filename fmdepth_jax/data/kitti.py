"""KITTI raw and odometry readers: splits, calibration, OXTS poses, Velodyne ground truth, sources.

Host-side numpy + OpenCV only (no jax), so it runs inside grain worker processes.

Conventions (docs/method.md §2, §8.1):
- Transforms are 4x4 float64 (float32 in sample dicts); ``T_a_b`` maps points of frame ``b`` into
  frame ``a`` (X_a = T_a_b X_b). A *target->source* transform maps target-camera points into the
  source camera, as ``fmdepth_jax.geometry.warp`` expects.
- Rectified KITTI cameras share one rotation (that of rectified camera 0); camera ``k`` differs from
  it by the translation ``K^-1 P_rect_0k[:, 3]``.
- Intrinsics: pixel ``K = P_rect[:3, :3]``; normalised ``K_norm`` has row 0 divided by the image
  width and row 1 by the height (so it applies at any resize of that image).
- Cameras: raw ``l`` -> ``image_02`` (camera 2), ``r`` -> ``image_03`` (camera 3); odometry colour
  ``image_2``/``image_3`` (cameras 2/3), grayscale ``image_0``/``image_1`` (cameras 0/1).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import pathlib
import sys
import zipfile
from collections.abc import Iterable, Mapping, Sequence

import cv2
import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K, NOMINAL_STEREO_BASELINE
from fmdepth_jax.runtime import errors

_log = logging.getLogger(__name__)

PathLike = str | os.PathLike

EARTH_RADIUS = 6378137.0  # metres, the value of the KITTI devkit's Mercator projection

RAW_SIDE_TO_CAMERA = {"l": 2, "r": 3}
_OTHER_SIDE = {"l": "r", "r": "l"}


#: The two ground truths of the KITTI depth evaluation, by the name ``eval.ground_truth`` uses
#: ('velodyne' is 'eigen' here), with the files that hold each (relative to the drive folder, in
#: the order looked for) and what to do when a frame has none. Never one in place of the other.
GROUND_TRUTHS = {
    "eigen": {
        "name": "Velodyne ground truth (Eigen protocol)",
        "files": (
            ("velodyne_points/data", "bin"),
            ("proj_depth/velodyne/image_0{cam}", "npz"),
            ("proj_depth/velodyne/image_0{cam}", "png"),
        ),
        "otherwise": "Keep the Velodyne scans of the test drives (docs/data.md); the depth benchmark's "
        "improved maps are eval.ground_truth='improved' with the eigen_benchmark split.",
    },
    "improved": {
        "name": "improved ground truth (KITTI depth benchmark)",
        "files": (("proj_depth/groundtruth/image_0{cam}", "png"),),
        "otherwise": "Copy the depth benchmark's groundtruth maps into the drive folders (docs/data.md) "
        "and use the eigen_benchmark split (652 frames that have them), or evaluate against "
        "the Velodyne scans with eval.ground_truth='velodyne'.",
    },
}


class KittiDataError(errors.DataError):
    """A KITTI file exists but its content cannot be used (parse error, missing key, bad decode)."""


# ----------------------------------------------------------------------------------------------
# Split files
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SplitEntry:
    """One line of a split file.

    folder: ``date/drive`` (raw, e.g. ``2011_09_26/2011_09_26_drive_0002_sync``) or the two-digit
      sequence (odometry, e.g. ``09``); frame: frame number; side: ``l`` or ``r``;
      source / line: where it came from (file name or ``<lines>``, 1-based line number).
    """

    folder: str
    frame: int
    side: str
    source: str = "<lines>"
    line: int = 0

    def text(self, kind: str = "raw") -> str:
        """The canonical split line (raw frames unpadded, odometry sequences as integers)."""
        folder = str(int(self.folder)) if kind == "odom" else self.folder
        return f"{folder} {self.frame} {self.side}"


def _parse_split_line(text: str, kind: str, source: str, lineno: int) -> SplitEntry:
    tokens = text.split()
    expected = "'date/drive frame side'" if kind == "raw" else "'sequence frame side'"

    def fail(why: str) -> KittiDataError:
        return KittiDataError(
            f"{source}, line {lineno}: {why} in {text.strip()!r}; expected {expected} "
            "with side l or r (fix or remove that line)"
        )

    if len(tokens) != 3:
        raise fail(f"found {len(tokens)} fields instead of 3")
    folder, frame, side = tokens
    if not frame.isdigit():
        raise fail(f"frame {frame!r} is not a non-negative integer")
    if side not in RAW_SIDE_TO_CAMERA:
        raise fail(f"side {side!r} is not l or r")
    if kind == "raw":
        parts = folder.strip("/").split("/")
        if len(parts) != 2 or not all(parts):
            raise fail(f"folder {folder!r} is not of the form date/drive")
        folder = "/".join(parts)
    else:
        if not folder.isdigit():
            raise fail(f"sequence {folder!r} is not an integer")
        folder = f"{int(folder):02d}"
    return SplitEntry(folder, int(frame), side, source, lineno)


def read_split(split: PathLike | Iterable[str], kind: str = "raw") -> list[SplitEntry]:
    """Parse a split: a file path or an iterable of lines (``kind`` 'raw' or 'odom').

    Blank lines and lines starting with '#' are skipped. A line that doesn't parse raises
    KittiDataError naming the file (or ``<lines>``) and the 1-based line number.
    """
    if kind not in ("raw", "odom"):
        raise ValueError(f"split kind must be 'raw' or 'odom', got {kind!r}")
    if isinstance(split, (str, os.PathLike)):
        path = pathlib.Path(split)
        if not path.is_file():
            raise FileNotFoundError(
                f"split file {path} does not exist (see docs/data.md for the split files)"
            )
        source, lines = str(path), path.read_text().splitlines()
    else:
        source, lines = "<lines>", list(split)
    entries = []
    for lineno, text in enumerate(lines, start=1):
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        entries.append(_parse_split_line(text, kind, source, lineno))
    return entries


# ----------------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------------


def read_calib_file(path: PathLike) -> dict[str, np.ndarray]:
    """``key: numbers`` lines -> {key: float64 vector}; lines whose values aren't numbers (calib_time)
    are dropped. Raises FileNotFoundError naming the file when it is absent."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    out = {}
    for line in path.read_text().splitlines():
        key, sep, values = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()], np.float64)
        except ValueError:
            continue  # e.g. 'calib_time: 09-Jan-2012 13:57:47'
    return out


def _require(calib: Mapping[str, np.ndarray], key: str, path: PathLike, size: int) -> np.ndarray:
    """calib[key] with ``size`` numbers, else KittiDataError naming the file and the key."""
    if key not in calib:
        raise KittiDataError(
            f"calibration file {path} has no key {key!r} (found {sorted(calib)}); "
            "use the unmodified KITTI calibration file"
        )
    value = calib[key]
    if value.size != size:
        raise KittiDataError(
            f"calibration file {path}: key {key!r} has {value.size} numbers, expected {size}"
        )
    if not np.isfinite(value).all():
        raise KittiDataError(
            f"calibration file {path}: key {key!r} holds a value that is not a finite number "
            f"({' '.join(f'{v:g}' for v in value)}); use the unmodified KITTI calibration file"
        )
    return value


def _projection(calib: Mapping[str, np.ndarray], key: str, path: PathLike) -> np.ndarray:
    """calib[key] as a [3,4] projection whose pixel intrinsics can be inverted (fx, fy > 0), else
    KittiDataError naming the file and the key: depth and the stereo offset divide by them."""
    P = _require(calib, key, path, 12).reshape(3, 4)
    if not (P[0, 0] > 0 and P[1, 1] > 0 and P[2, 2] != 0):
        raise KittiDataError(
            f"calibration file {path}: key {key!r} has fx={P[0, 0]:g}, fy={P[1, 1]:g}, "
            f"P[2,2]={P[2, 2]:g}; a camera's focal lengths are positive and P[2,2] is 1: use "
            f"the unmodified KITTI calibration file"
        )
    return P


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[3,3] rotation (or any 3x3), [3] translation -> [4,4] homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = np.reshape(R, (3, 3))
    T[:3, 3] = np.reshape(t, 3)
    return T


@dataclasses.dataclass(frozen=True)
class KittiCalibration:
    """Calibration of one KITTI raw date (or one object-format frame).

    P_rect: camera index 0..3 -> [3,4] rectified projection (float64).
    R_rect_00: [3,3] rectifying rotation of camera 0.
    T_cam0_velo: [4,4] Velodyne -> unrectified camera 0.
    T_velo_imu: [4,4] IMU/GPS -> Velodyne, or None when the file/key was absent.
    image_sizes: camera -> (width, height) from S_rect_0k; empty for the object format.
    source: the file(s) it came from, for error messages.
    """

    P_rect: Mapping[int, np.ndarray]
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray
    T_velo_imu: np.ndarray | None
    image_sizes: Mapping[int, tuple[int, int]]
    source: str


def load_raw_calibration(calib_dir: PathLike) -> KittiCalibration:
    """Read ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt`` and (optional)
    ``calib_imu_to_velo.txt`` of a KITTI raw date folder (e.g. ``<root>/2011_09_26``)."""
    calib_dir = pathlib.Path(calib_dir)
    c2c_path = calib_dir / "calib_cam_to_cam.txt"
    v2c_path = calib_dir / "calib_velo_to_cam.txt"
    i2v_path = calib_dir / "calib_imu_to_velo.txt"
    c2c = read_calib_file(c2c_path)
    v2c = read_calib_file(v2c_path)
    P_rect, sizes = {}, {}
    for cam in range(4):
        P_rect[cam] = _projection(c2c, f"P_rect_0{cam}", c2c_path)
        w, h = _require(c2c, f"S_rect_0{cam}", c2c_path, 2)
        if not (w >= 1 and h >= 1):  # the intrinsics are normalised by this size
            raise KittiDataError(
                f"calibration file {c2c_path}: key 'S_rect_0{cam}' gives an image size of "
                f"{w:g}x{h:g}; use the unmodified KITTI calibration file"
            )
        sizes[cam] = (int(round(w)), int(round(h)))
    R_rect = _require(c2c, "R_rect_00", c2c_path, 9).reshape(3, 3)
    T_cam0_velo = _rigid(_require(v2c, "R", v2c_path, 9), _require(v2c, "T", v2c_path, 3))
    T_velo_imu = None
    if i2v_path.is_file():
        i2v = read_calib_file(i2v_path)
        T_velo_imu = _rigid(_require(i2v, "R", i2v_path, 9), _require(i2v, "T", i2v_path, 3))
    return KittiCalibration(P_rect, R_rect, T_cam0_velo, T_velo_imu, sizes, str(calib_dir))


def load_object_calibration(path: PathLike) -> KittiCalibration:
    """Read an object-benchmark-format ``calib/NNNNNN.txt`` (P0..P3, R0_rect, Tr_velo_to_cam and
    optional Tr_imu_to_velo). It carries no image size: pass the image shape where one is needed."""
    calib = read_calib_file(path)
    P_rect = {cam: _projection(calib, f"P{cam}", path) for cam in range(4)}
    R_rect = _require(calib, "R0_rect", path, 9).reshape(3, 3)
    T_cam0_velo = np.vstack(
        [_require(calib, "Tr_velo_to_cam", path, 12).reshape(3, 4), [0, 0, 0, 1]]
    )
    T_velo_imu = None
    if "Tr_imu_to_velo" in calib:
        T_velo_imu = np.vstack(
            [_require(calib, "Tr_imu_to_velo", path, 12).reshape(3, 4), [0, 0, 0, 1]]
        )
    return KittiCalibration(P_rect, R_rect, T_cam0_velo, T_velo_imu, {}, str(path))


def load_calibration(calib: PathLike | KittiCalibration) -> KittiCalibration:
    """A raw date folder, an object-format calib file, or an already-loaded KittiCalibration."""
    if isinstance(calib, KittiCalibration):
        return calib
    path = pathlib.Path(calib)
    if path.is_dir():
        return load_raw_calibration(path)
    if path.is_file():
        return load_object_calibration(path)
    raise FileNotFoundError(
        f"calibration {path} is neither a KITTI raw date folder (with calib_cam_to_cam.txt) nor an "
        "object-format calib file"
    )


def read_odometry_calib(path: PathLike) -> dict[int, np.ndarray]:
    """KITTI odometry ``sequences/NN/calib.txt`` -> {camera 0..3: [3,4] P matrix}."""
    calib = read_calib_file(path)
    return {cam: _projection(calib, f"P{cam}", path) for cam in range(4)}


def intrinsics_from_projection(P: np.ndarray) -> np.ndarray:
    """[3,4] rectified projection -> [3,3] pixel intrinsics."""
    return np.asarray(P, np.float64)[:3, :3].copy()


def normalize_intrinsics(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """[3,3] pixel K -> normalised K (row 0 / width, row 1 / height), float64."""
    K = np.array(K, np.float64)
    K[0] /= width
    K[1] /= height
    return K


def camera_offset(P: np.ndarray) -> np.ndarray:
    """[3] translation from rectified camera 0 to the camera of ``P = K [I | t]``: t = K^-1 P[:, 3]."""
    P = np.asarray(P, np.float64)
    return np.linalg.solve(P[:3, :3], P[:, 3])


def T_cam_from_rect0(P: np.ndarray) -> np.ndarray:
    """[4,4] rectified camera 0 -> rectified camera of P (a pure translation)."""
    return _rigid(np.eye(3), camera_offset(P))


def stereo_baseline(P_left: np.ndarray, P_right: np.ndarray) -> float:
    """True stereo baseline in metres, (P_left[0,3] - P_right[0,3]) / fx (0.5327 m for 2011_09_26)."""
    return float((P_left[0, 3] - P_right[0, 3]) / P_left[0, 0])


def true_stereo_transform(P_target: np.ndarray, P_partner: np.ndarray) -> np.ndarray:
    """[4,4] target camera -> stereo partner camera from the rectified projections.

    For a left target the partner is ~0.54 m to its right, so T[0,3] ~ -0.54 (side_sign -1), matching
    the sign convention of docs/method.md §2.5 with the true instead of the nominal baseline.
    """
    return _rigid(np.eye(3), camera_offset(P_partner) - camera_offset(P_target))


def nominal_stereo_transform(
    side_sign: float, flip_sign: float = 1.0, baseline: float = NOMINAL_STEREO_BASELINE
) -> np.ndarray:
    """[4,4] training stereo transform (docs/method.md §2.5): T[0,3] = side * flip * baseline."""
    T = np.eye(4)
    T[0, 3] = side_sign * flip_sign * baseline
    return T


# ----------------------------------------------------------------------------------------------
# OXTS (GPS/IMU) -> poses
# ----------------------------------------------------------------------------------------------


def read_oxts_packet(path: PathLike) -> np.ndarray:
    """One ``oxts/data/NNNNNNNNNN.txt`` -> float64 [>=6] (lat, lon, alt, roll, pitch, yaw, ...)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OXTS packet {path} does not exist")
    try:
        values = np.array([float(v) for v in path.read_text().split()], np.float64)
    except ValueError as err:
        raise KittiDataError(f"OXTS packet {path} does not parse as numbers: {err}") from None
    if values.size < 6:
        raise KittiDataError(
            f"OXTS packet {path} has {values.size} numbers, expected at least 6 (lat lon alt roll pitch yaw)"
        )
    return values


def oxts_to_poses(packets: np.ndarray, lat0: float | None = None) -> np.ndarray:
    """OXTS packets [N,>=6] -> IMU poses [N,4,4] (IMU -> world), world = the first packet's IMU frame.

    KITTI devkit convention: Mercator position with scale s = cos(lat0) (lat0 defaults to the first
    packet; the devkit uses the first packet of the drive), x = s R lon, y = s R ln tan((90+lat)/2),
    z = altitude; rotation Rz(yaw) Ry(pitch) Rx(roll).
    """
    packets = np.asarray(packets, np.float64)
    lat, lon, alt, roll, pitch, yaw = (packets[:, i] for i in range(6))
    scale = math.cos(math.radians(packets[0, 0] if lat0 is None else lat0))
    tx = scale * EARTH_RADIUS * np.radians(lon)
    ty = scale * EARTH_RADIUS * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    t = np.stack([tx, ty, alt], axis=-1)
    c, s = np.cos, np.sin
    one, zero = np.ones_like(roll), np.zeros_like(roll)
    Rx = np.stack([one, zero, zero, zero, c(roll), -s(roll), zero, s(roll), c(roll)], -1).reshape(
        -1, 3, 3
    )
    Ry = np.stack(
        [c(pitch), zero, s(pitch), zero, one, zero, -s(pitch), zero, c(pitch)], -1
    ).reshape(-1, 3, 3)
    Rz = np.stack([c(yaw), -s(yaw), zero, s(yaw), c(yaw), zero, zero, zero, one], -1).reshape(
        -1, 3, 3
    )
    poses = np.tile(np.eye(4), (len(packets), 1, 1))
    poses[:, :3, :3] = Rz @ Ry @ Rx
    poses[:, :3, 3] = t
    return np.linalg.inv(poses[0]) @ poses


def T_cam_imu(calib: KittiCalibration, cam: int = 2) -> np.ndarray:
    """[4,4] IMU -> rectified camera ``cam``: T_cam_rect0 · R_rect_00 · T_cam0_velo · T_velo_imu."""
    if calib.T_velo_imu is None:
        raise KittiDataError(
            f"calibration {calib.source} has no IMU->Velodyne transform (calib_imu_to_velo.txt / "
            "Tr_imu_to_velo); it is needed to turn OXTS packets into camera poses"
        )
    R_rect = _rigid(calib.R_rect_00, np.zeros(3))
    return T_cam_from_rect0(calib.P_rect[cam]) @ R_rect @ calib.T_cam0_velo @ calib.T_velo_imu


def relative_transforms(T_world_target: np.ndarray, T_world_sources: np.ndarray) -> np.ndarray:
    """Camera poses (camera -> world) [4,4] and [S,4,4] -> target->source transforms [S,4,4]."""
    return np.linalg.inv(T_world_sources) @ T_world_target


def oxts_relative_transforms(
    packets: np.ndarray, T_cam_imu_: np.ndarray, lat0: float | None = None
) -> np.ndarray:
    """packets [1+S,>=6] (target first, then sources) -> target->source transforms [S,4,4] in the
    camera frame given by T_cam_imu_ (IMU -> camera)."""
    T_world_imu = oxts_to_poses(packets, lat0)
    T_world_cam = T_world_imu @ np.linalg.inv(T_cam_imu_)
    return relative_transforms(T_world_cam[0], T_world_cam[1:])


# ----------------------------------------------------------------------------------------------
# Odometry poses
# ----------------------------------------------------------------------------------------------


def read_odometry_poses(path: PathLike) -> np.ndarray:
    """KITTI odometry ``poses/NN.txt`` (12 numbers a line: camera-0 of frame i -> camera-0 of frame 0)
    -> float64 [N,4,4]; a bad line raises KittiDataError naming file and line."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"odometry pose file {path} does not exist")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 12:
            raise KittiDataError(
                f"{path}, line {lineno}: expected 12 numbers (a 3x4 pose), got {line.strip()!r}"
            )
        rows.append(values)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, np.float64).reshape(-1, 3, 4)
    return poses


# ----------------------------------------------------------------------------------------------
# Velodyne ground truth (Eigen benchmark, docs/method.md §8.1)
# ----------------------------------------------------------------------------------------------


def read_velodyne(path: PathLike) -> np.ndarray:
    """``velodyne_points/data/NNNNNNNNNN.bin`` -> float32 [N,4] (x forward, y left, z up, reflectance)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Velodyne scan {path} does not exist")
    points = np.fromfile(path, dtype=np.float32)
    if points.size % 4:
        raise KittiDataError(
            f"Velodyne scan {path} holds {points.size} floats, not a multiple of 4 (truncated file?)"
        )
    return points.reshape(-1, 4)


def generate_depth_map(
    calib_dir: PathLike | KittiCalibration,
    velo_path: PathLike,
    cam: int = 2,
    *,
    image_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sparse ground-truth depth [H,W] float32 (metres, 0 = no point) from one Velodyne scan.

    The Eigen-benchmark recipe (docs/method.md §8.1, as Monodepth2 computes it): keep points with
    x >= 0, project with P_rect_0cam · R_rect_00 · T_velo->cam, depth = the point's Velodyne forward
    coordinate x (not camera z), pixel = (round(u) - 1, round(v) - 1), keep pixels inside the
    image, and where several points land on one pixel keep the nearest.

    calib_dir: a raw date folder, an object-format calib file, or a KittiCalibration.
    image_shape: (H, W); defaults to S_rect_0cam of raw calibration (required for the object format,
      e.g. ``cv2.imread(image).shape[:2]``).
    """
    calib = load_calibration(calib_dir)
    if image_shape is None:
        if cam not in calib.image_sizes:
            raise ValueError(
                f"calibration {calib.source} has no image size (object format): pass image_shape=(H, W) "
                "of the camera's image"
            )
        width, height = calib.image_sizes[cam]
    else:
        height, width = (int(s) for s in image_shape)
    velo = read_velodyne(velo_path).astype(np.float64)
    velo = velo[velo[:, 0] >= 0]
    points = np.concatenate([velo[:, :3], np.ones((len(velo), 1))], axis=1)  # reflectance -> 1
    R_rect = _rigid(calib.R_rect_00, np.zeros(3))
    P_velo_to_image = calib.P_rect[cam] @ R_rect @ calib.T_cam0_velo  # [3,4]
    uvw = points @ P_velo_to_image.T
    # np.round (half to even) and the -1 reproduce the reference's MATLAB-era pixel convention;
    # a point on the camera plane (w = 0) gives inf/nan and fails the inside test below.
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(uvw[:, 0] / uvw[:, 2]) - 1
        v = np.round(uvw[:, 1] / uvw[:, 2]) - 1
    depth = velo[:, 0]
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    flat = np.full(height * width, np.inf)
    np.minimum.at(flat, (v[inside] * width + u[inside]).astype(np.int64), depth[inside])
    flat[~np.isfinite(flat)] = 0.0
    return np.maximum(flat, 0.0).reshape(height, width).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Eigen ground-truth export / import
# ----------------------------------------------------------------------------------------------


def raw_velodyne_path(data_root: PathLike, entry: SplitEntry) -> pathlib.Path:
    return (
        pathlib.Path(data_root)
        / entry.folder
        / "velodyne_points"
        / "data"
        / f"{entry.frame:010d}.bin"
    )


def export_eigen_gt(
    data_root: PathLike,
    split_file: PathLike | Iterable[str],
    out_path: PathLike,
    *,
    progress: bool = True,
) -> pathlib.Path:
    """Write the Velodyne ground truth of a raw split to a plain float32 ``.npz``.

    Keys: ``depths`` [N,H,W] when all maps share one size, else ``gt_0000`` .. ``gt_{N-1:04d}``
    ([H_i,W_i] each), plus ``split_lines`` (a unicode string array, the canonical split lines).
    No object arrays, so it loads with allow_pickle=False. Camera 2 for side 'l', 3 for 'r'.
    Returns the path written (written to a temporary name first, then renamed).
    """
    data_root = pathlib.Path(data_root)
    entries = read_split(split_file, "raw")
    out_path = pathlib.Path(out_path)
    calibs: dict[str, KittiCalibration] = {}
    depths = []
    for i, entry in enumerate(entries):
        date = entry.folder.split("/")[0]
        if date not in calibs:
            calibs[date] = load_raw_calibration(data_root / date)
        depths.append(
            generate_depth_map(
                calibs[date], raw_velodyne_path(data_root, entry), RAW_SIDE_TO_CAMERA[entry.side]
            )
        )
        if progress:
            print(
                f"\rexport_eigen_gt: {i + 1}/{len(entries)} {entry.text()}",
                end="",
                file=sys.stderr,
                flush=True,
            )
    if progress:
        print(file=sys.stderr)
    arrays: dict[str, np.ndarray] = {
        "split_lines": np.array([e.text() for e in entries], dtype=np.str_)
    }
    if depths and len({d.shape for d in depths}) == 1:
        arrays["depths"] = np.stack(depths)
    else:
        arrays.update({f"gt_{i:04d}": d for i, d in enumerate(depths)})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, out_path)
    return out_path


def load_gt_depths(
    path: PathLike, num_expected: int | None = None, allow_pickle: bool = False
) -> list[np.ndarray]:
    """Read ground-truth depth maps -> list of float32 [H_i,W_i].

    Formats: ours (``depths`` or ``gt_NNNN`` keys, from export_eigen_gt) and Monodepth2's
    ``gt_depths.npz`` (key ``data``, an object array: needs allow_pickle=True, only for trusted files).
    num_expected: the split's length; a different count raises ValueError naming the file and both.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"ground-truth file {path} does not exist (write it with export_eigen_gt)"
        )
    try:
        archive = np.load(path, allow_pickle=allow_pickle)
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise KittiDataError(f"ground-truth file {path} is not a readable .npz: {err}") from None
    with archive:
        keys = list(archive.keys())
        try:
            if "depths" in keys:
                depths = list(archive["depths"])
            elif any(k.startswith("gt_") for k in keys):
                depths = [
                    archive[k]
                    for k in sorted(
                        (k for k in keys if k.startswith("gt_")), key=lambda k: int(k[3:])
                    )
                ]
            elif "data" in keys:
                depths = list(archive["data"])
            else:
                raise KittiDataError(
                    f"ground-truth file {path} has keys {keys}, expected 'depths', 'gt_NNNN' or 'data'"
                )
        except ValueError as err:
            if "allow_pickle" not in str(err):
                raise
            raise KittiDataError(
                f"ground-truth file {path} stores an object array (the Monodepth2 gt_depths.npz format); "
                "pass allow_pickle=True to load it if you trust the file, or re-export it with export_eigen_gt"
            ) from None
    depths = [np.asarray(d, np.float32) for d in depths]
    if num_expected is not None and len(depths) != num_expected:
        raise ValueError(
            f"ground-truth file {path} holds {len(depths)} depth maps but the split has {num_expected} "
            "lines; export it again from the same split file"
        )
    return depths


def read_gt_split_lines(path: PathLike) -> list[str] | None:
    """The split lines recorded by export_eigen_gt, or None for files without them (Monodepth2's)."""
    with np.load(path, allow_pickle=False) as archive:
        return [str(s) for s in archive["split_lines"]] if "split_lines" in archive else None


# ----------------------------------------------------------------------------------------------
# Image / depth decoding
# ----------------------------------------------------------------------------------------------


def read_rgb(path: PathLike) -> np.ndarray:
    """Decode an 8-bit image file -> uint8 [H,W,3] RGB (grayscale replicated to 3 channels).

    Raises FileNotFoundError for a missing file and KittiDataError when OpenCV cannot decode it
    (cv2.imread returns None for truncated or corrupt files)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"image {path} does not exist (check data_root, the split and image_ext; see docs/data.md)"
        )
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise KittiDataError(
            f"image {path} cannot be decoded (truncated or corrupt file); re-download or re-extract it"
        )
    if image.dtype != np.uint8:
        raise KittiDataError(f"image {path} has dtype {image.dtype}, expected an 8-bit image")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image[:, :, ::-1])


def read_projected_depth(path: PathLike) -> np.ndarray:
    """A projected depth map -> float32 [H,W] metres, 0 = invalid.

    ``.npz`` with key ``velodyne_depth`` / ``depth`` (or a single array), or a KITTI depth-benchmark
    16-bit ``.png`` (value / 256)."""
    path = pathlib.Path(path)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as archive:
                keys = list(archive.keys())
                key = next(
                    (k for k in ("velodyne_depth", "depth") if k in keys),
                    keys[0] if len(keys) == 1 else None,
                )
                if key is None:
                    raise KittiDataError(
                        f"depth file {path} has keys {keys}, expected 'velodyne_depth' or 'depth'"
                    )
                depth = archive[key]
        except (ValueError, OSError, zipfile.BadZipFile) as err:
            raise KittiDataError(f"depth file {path} cannot be read: {err}") from None
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
        if raw is None:
            raise KittiDataError(
                f"depth image {path} cannot be decoded (truncated or corrupt file)"
            )
        depth = raw.astype(np.float32) / 256.0
    if depth.ndim != 2:
        raise KittiDataError(f"depth file {path} holds shape {depth.shape}, expected [H,W]")
    return depth.astype(np.float32)


def _find_image(stem: pathlib.Path, image_ext: str) -> tuple[pathlib.Path, bool]:
    """stem without extension -> (path, exists). image_ext 'png', 'jpg' or 'auto' (png, then jpg)."""
    exts = ("png", "jpg") if image_ext == "auto" else (image_ext.lstrip("."),)
    for ext in exts:
        path = stem.with_name(f"{stem.name}.{ext}")
        if path.is_file():
            return path, True
    return stem.with_name(f"{stem.name}.{exts[0]}"), False


def _check_frame_ids(frame_ids: Sequence) -> tuple:
    frame_ids = tuple(frame_ids)
    if not frame_ids or frame_ids[0] != 0:
        raise ValueError(f"frame_ids must start with 0 (the target), got {frame_ids}")
    for f in frame_ids[1:]:
        if not (
            f == "s" or (isinstance(f, (int, np.integer)) and not isinstance(f, bool) and f != 0)
        ):
            raise ValueError(
                f"frame_ids entries after 0 must be non-zero ints or 's', got {f!r} in {frame_ids}"
            )
    if len(set(frame_ids)) != len(frame_ids):
        raise ValueError(f"frame_ids has repeats: {frame_ids}")
    return frame_ids


def _stack_images(paths: Sequence[str]) -> np.ndarray:
    images = [read_rgb(p) for p in paths]
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise KittiDataError(
            f"images of one sample differ in size: {[(p, im.shape) for p, im in zip(paths, images)]}"
        )
    return np.stack(images)


_REPORTED_UNREADABLE: set[str] = set()


class _SkippingSource:
    """Shared load-error handling: with skip_unreadable, load() logs and returns None instead.
    Subclasses define ``_load(record) -> sample``."""

    skip_unreadable: bool

    def _init_skipping(self, skip_unreadable: bool) -> None:
        self.skip_unreadable = skip_unreadable
        self.num_skipped = 0  # per process: each grain worker counts its own
        self.last_skip_message: str | None = None

    def load(self, record: dict) -> dict | None:
        """record -> sample dict (see the data contract), or None when skip_unreadable and a file of
        the sample is missing or unreadable (the pipeline filters None; see docs/data.md)."""
        try:
            return self._load(record)
        except (KittiDataError, OSError) as err:
            if not self.skip_unreadable:
                raise
            self.num_skipped += 1
            self.last_skip_message = f"sample {record['index']} ({record['line']}): {err}"
            if str(err) not in _REPORTED_UNREADABLE:  # each file once per process, not per read
                _REPORTED_UNREADABLE.add(str(err))
                _log.warning(
                    "skipping unreadable %s [%d skipped so far]",
                    self.last_skip_message,
                    self.num_skipped,
                )
            return None


def _k_norm(record: dict, width: int, height: int, intrinsics: str) -> np.ndarray:
    if intrinsics == "monodepth2":
        return KITTI_NORMALIZED_K.copy()
    size = record["calib_size"] or (width, height)
    return normalize_intrinsics(record["K"], *size).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# KITTI raw source
# ----------------------------------------------------------------------------------------------


class KittiRawSource(_SkippingSource):
    """Random-access KITTI raw source (data contract of fmdepth_jax/data).

    data_root: the KITTI raw root (holds ``2011_09_26/`` ... with calibration files and drives).
    split: a split file (``date/drive frame side``) or its lines.
    frame_ids: target 0, temporal offsets, 's' for the stereo partner; a temporal neighbour whose
      image doesn't exist falls back to the centre frame (identity pose).
    image_ext: 'png', 'jpg' or 'auto' (png if present, else jpg; per file).
    intrinsics: 'calibration' (true K of that date, normalised by S_rect) or 'monodepth2'
      (the 0.58/1.92/0.5/0.5 constants).
    depth: 'auto' (projected ``proj_depth/velodyne/image_0k/*.npz``, then ``proj_depth/groundtruth``
      or ``proj_depth/velodyne`` 16-bit png, then the Velodyne scan through generate_depth_map),
      'projected' (files only), 'velodyne' (scan only), 'none', or one ground truth pinned for
      evaluation (``GROUND_TRUTHS``; a frame without it is an error naming what was looked for):
      'eigen' (the Velodyne scan, else a projection of it in ``proj_depth/velodyne``) or 'improved'
      (the depth benchmark's ``proj_depth/groundtruth`` maps). Projected files hold camera-z depth;
      the scan gives the Eigen-benchmark forward-x depth.
    poses: add ``poses_gt`` (target->source for frame_ids[1:], OXTS for temporal frames, the true
      stereo transform for 's') when the OXTS packets and IMU calibration exist.
    skip_unreadable: load() returns None for samples with missing/unreadable files and counts them
      in ``num_skipped`` (per process) instead of raising.
    """

    def __init__(
        self,
        data_root: PathLike,
        split: PathLike | Iterable[str],
        frame_ids=(0, -1, 1, "s"),
        image_ext: str = "auto",
        *,
        intrinsics: str = "calibration",
        depth: str = "auto",
        poses: bool = True,
        skip_unreadable: bool = False,
    ):
        if image_ext not in ("auto", "png", "jpg"):
            raise ValueError(f"image_ext must be 'auto', 'png' or 'jpg', got {image_ext!r}")
        if intrinsics not in ("calibration", "monodepth2"):
            raise ValueError(
                f"intrinsics must be 'calibration' or 'monodepth2', got {intrinsics!r}"
            )
        if depth not in ("auto", "projected", "velodyne", "none", *GROUND_TRUTHS):
            raise ValueError(
                f"depth must be 'auto', 'projected', 'velodyne', 'none', 'eigen' or 'improved', "
                f"got {depth!r}"
            )
        self.data_root = pathlib.Path(data_root)
        if not self.data_root.is_dir():
            raise FileNotFoundError(
                f"KITTI raw root {self.data_root} does not exist (see docs/data.md)"
            )
        self.entries = read_split(split, "raw")
        self.frame_ids = _check_frame_ids(frame_ids)
        self.image_ext, self.intrinsics, self.depth, self.poses = (
            image_ext,
            intrinsics,
            depth,
            poses,
        )
        self._calibs: dict[str, KittiCalibration] = {}
        self._lat0: dict[str, float] = {}
        self._init_skipping(skip_unreadable)

    def __len__(self) -> int:
        return len(self.entries)

    def calibration(self, date: str) -> KittiCalibration:
        """The (cached) calibration of one date folder."""
        if date not in self._calibs:
            self._calibs[date] = load_raw_calibration(self.data_root / date)
        return self._calibs[date]

    def _image_stem(self, entry: SplitEntry, frame: int, side: str) -> pathlib.Path:
        cam = RAW_SIDE_TO_CAMERA[side]
        return self.data_root / entry.folder / f"image_0{cam}" / "data" / f"{frame:010d}"

    def _depth_source(
        self, drive: pathlib.Path, entry: SplitEntry, cam: int
    ) -> tuple[str | None, str | None]:
        if self.depth == "none":
            return None, None
        if self.depth in GROUND_TRUTHS:
            candidates = [
                drive / sub.format(cam=cam) / f"{entry.frame:010d}.{ext}"
                for sub, ext in GROUND_TRUTHS[self.depth]["files"]
            ]
            for path in candidates:
                if path.is_file():
                    return ("velodyne" if path.suffix == ".bin" else "projected"), str(path)
            raise KittiDataError(
                f"no {GROUND_TRUTHS[self.depth]['name']} for {entry.text()}: looked for "
                f"{' and '.join(str(p) for p in candidates)}. {GROUND_TRUTHS[self.depth]['otherwise']}"
            )
        if self.depth in ("auto", "projected"):
            for sub, ext in (("velodyne", "npz"), ("groundtruth", "png"), ("velodyne", "png")):
                path = drive / "proj_depth" / sub / f"image_0{cam}" / f"{entry.frame:010d}.{ext}"
                if path.is_file():
                    return "projected", str(path)
        if self.depth in ("auto", "velodyne"):
            path = drive / "velodyne_points" / "data" / f"{entry.frame:010d}.bin"
            if path.is_file():
                return "velodyne", str(path)
        return None, None

    def __getitem__(self, index: int) -> dict:
        """-> record: paths, frame numbers after fallback, calibration-derived K and stereo T (cheap)."""
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        entry = self.entries[index]
        date = entry.folder.split("/")[0]
        calib = self.calibration(date)
        cam = RAW_SIDE_TO_CAMERA[entry.side]
        drive = self.data_root / entry.folder
        target, _ = _find_image(self._image_stem(entry, entry.frame, entry.side), self.image_ext)
        paths, frames = [], []
        for f in self.frame_ids:
            if f == "s":
                path, _ = _find_image(
                    self._image_stem(entry, entry.frame, _OTHER_SIDE[entry.side]), self.image_ext
                )
                frame = entry.frame
            elif f == 0:
                path, frame = target, entry.frame
            else:
                path, exists = _find_image(
                    self._image_stem(entry, entry.frame + f, entry.side), self.image_ext
                )
                frame = entry.frame + f
                if not exists:  # a missing neighbour is the centre frame (docs/method.md §6)
                    path, frame = target, entry.frame
            paths.append(str(path))
            frames.append(frame)
        depth_kind, depth_path = self._depth_source(drive, entry, cam)
        partner = RAW_SIDE_TO_CAMERA[_OTHER_SIDE[entry.side]]
        return {
            "index": index,
            "line": entry.text(),
            "drive_dir": str(drive),
            "date": date,
            "side": entry.side,
            "camera": cam,
            "image_paths": paths,
            "frames": frames,
            "K": intrinsics_from_projection(calib.P_rect[cam]),
            "calib_size": calib.image_sizes[cam],
            "stereo_T": true_stereo_transform(calib.P_rect[cam], calib.P_rect[partner]),
            "depth_kind": depth_kind,
            "depth_path": depth_path,
        }

    def _oxts_path(self, drive: pathlib.Path, frame: int) -> pathlib.Path:
        return drive / "oxts" / "data" / f"{frame:010d}.txt"

    def _poses(self, record: dict) -> np.ndarray | None:
        """target->source [F-1,4,4] or None when OXTS packets or the IMU calibration are absent."""
        calib = self.calibration(record["date"])
        drive = pathlib.Path(record["drive_dir"])
        temporal = [fr for f, fr in zip(self.frame_ids[1:], record["frames"][1:]) if f != "s"]
        rel = {}
        if temporal:
            needed = [record["frames"][0], *temporal]
            if calib.T_velo_imu is None or not all(
                self._oxts_path(drive, fr).is_file() for fr in needed
            ):
                return None
            packets = np.stack([read_oxts_packet(self._oxts_path(drive, fr))[:6] for fr in needed])
            key = record["drive_dir"]
            if (
                key not in self._lat0
            ):  # the devkit's Mercator scale comes from the drive's first packet
                first = self._oxts_path(drive, 0)
                self._lat0[key] = read_oxts_packet(first)[0] if first.is_file() else packets[0, 0]
            T = oxts_relative_transforms(
                packets, T_cam_imu(calib, record["camera"]), self._lat0[key]
            )
            rel = dict(zip(temporal, T))
        out = []
        for f, fr in zip(self.frame_ids[1:], record["frames"][1:]):
            out.append(record["stereo_T"] if f == "s" else rel[fr])
        return np.stack(out).astype(np.float32)

    def _load(self, record: dict) -> dict:
        images = _stack_images(record["image_paths"])
        height, width = images.shape[1:3]
        sample = {
            "images": images,
            "K_norm": _k_norm(record, width, height, self.intrinsics),
            "side_sign": np.float32(-1.0 if record["side"] == "l" else 1.0),
            "index": np.int64(record["index"]),
        }
        if record["depth_kind"] == "projected":
            sample["depth_gt"] = read_projected_depth(record["depth_path"])
        elif record["depth_kind"] == "velodyne":
            sample["depth_gt"] = generate_depth_map(
                self.calibration(record["date"]),
                record["depth_path"],
                record["camera"],
                image_shape=(height, width),
            )
        if "depth_gt" in sample and sample["depth_gt"].shape != (height, width):
            raise KittiDataError(
                f"depth {record['depth_path']} has shape {sample['depth_gt'].shape}, image is {(height, width)}"
            )
        if self.poses and len(self.frame_ids) > 1:
            poses = self._poses(record)
            if poses is not None:
                sample["poses_gt"] = poses
        return sample


# ----------------------------------------------------------------------------------------------
# KITTI odometry source
# ----------------------------------------------------------------------------------------------


class KittiOdometrySource(_SkippingSource):
    """Random-access KITTI odometry source.

    data_root: the odometry root holding ``sequences/NN/`` (or the ``NN/`` folders directly).
    split: a split file / lines (``seq frame side``), or a sequence of ints = every frame of those
      sequences (left camera).
    cameras: 'color' (image_2/image_3), 'gray' (image_0/image_1, replicated to 3 channels) or 'auto'
      (color when the sequence has image_2).
    poses_dir: folder of ``NN.txt`` ground-truth poses (default ``data_root/poses``); poses_gt are
      added when the file exists, as target->source transforms in the target camera's frame.
    The other options are as for KittiRawSource (no depth for odometry).
    """

    def __init__(
        self,
        data_root: PathLike,
        split: PathLike | Iterable[str] | Sequence[int],
        frame_ids=(0, -1, 1),
        image_ext: str = "auto",
        *,
        cameras: str = "auto",
        poses_dir: PathLike | None = None,
        intrinsics: str = "calibration",
        skip_unreadable: bool = False,
    ):
        if cameras not in ("auto", "color", "gray"):
            raise ValueError(f"cameras must be 'auto', 'color' or 'gray', got {cameras!r}")
        if intrinsics not in ("calibration", "monodepth2"):
            raise ValueError(
                f"intrinsics must be 'calibration' or 'monodepth2', got {intrinsics!r}"
            )
        if image_ext not in ("auto", "png", "jpg"):
            raise ValueError(f"image_ext must be 'auto', 'png' or 'jpg', got {image_ext!r}")
        self.data_root = pathlib.Path(data_root)
        if not self.data_root.is_dir():
            raise FileNotFoundError(
                f"KITTI odometry root {self.data_root} does not exist (see docs/data.md)"
            )
        self.frame_ids = _check_frame_ids(frame_ids)
        self.image_ext, self.cameras, self.intrinsics = image_ext, cameras, intrinsics
        self.poses_dir = (
            pathlib.Path(poses_dir) if poses_dir is not None else self.data_root / "poses"
        )
        self._calibs: dict[str, dict[int, np.ndarray]] = {}
        self._poses_cache: dict[str, np.ndarray | None] = {}
        if not isinstance(split, (str, os.PathLike)):
            split = list(split)
        if isinstance(split, list) and split and not isinstance(split[0], str):
            self.entries = [
                e for seq in split for e in self._all_frames(int(seq))
            ]  # whole sequences
        else:
            self.entries = read_split(split, "odom")
        self._init_skipping(skip_unreadable)

    def sequence_dir(self, seq: str) -> pathlib.Path:
        nested = self.data_root / "sequences" / seq
        return nested if nested.is_dir() else self.data_root / seq

    def _cameras(self, seq: str, side: str) -> tuple[int, int]:
        """(target camera, stereo partner camera) for one side of a sequence."""
        color = self.cameras == "color" or (
            self.cameras == "auto" and (self.sequence_dir(seq) / "image_2").is_dir()
        )
        left, right = (2, 3) if color else (0, 1)
        return (left, right) if side == "l" else (right, left)

    def _all_frames(self, seq: int) -> list[SplitEntry]:
        name = f"{seq:02d}"
        cam = self._cameras(name, "l")[0]
        folder = self.sequence_dir(name) / f"image_{cam}"
        if not folder.is_dir():
            raise FileNotFoundError(f"odometry image folder {folder} does not exist")
        frames = sorted(int(p.stem) for p in folder.iterdir() if p.stem.isdigit())
        return [SplitEntry(name, f, "l", str(folder), 0) for f in frames]

    def __len__(self) -> int:
        return len(self.entries)

    def calibration(self, seq: str) -> dict[int, np.ndarray]:
        if seq not in self._calibs:
            self._calibs[seq] = read_odometry_calib(self.sequence_dir(seq) / "calib.txt")
        return self._calibs[seq]

    def ground_truth_poses(self, seq: str) -> np.ndarray | None:
        """[N,4,4] camera-0 -> world poses of one sequence, or None without a pose file."""
        if seq not in self._poses_cache:
            path = self.poses_dir / f"{seq}.txt"
            self._poses_cache[seq] = read_odometry_poses(path) if path.is_file() else None
        return self._poses_cache[seq]

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        entry = self.entries[index]
        cam, partner = self._cameras(entry.folder, entry.side)
        P = self.calibration(entry.folder)
        seq_dir = self.sequence_dir(entry.folder)

        def stem(frame, c):
            return seq_dir / f"image_{c}" / f"{frame:06d}"

        target, _ = _find_image(stem(entry.frame, cam), self.image_ext)
        paths, frames = [], []
        for f in self.frame_ids:
            if f == "s":
                path, _ = _find_image(stem(entry.frame, partner), self.image_ext)
                frame = entry.frame
            elif f == 0:
                path, frame = target, entry.frame
            else:
                path, exists = _find_image(stem(entry.frame + f, cam), self.image_ext)
                frame = entry.frame + f
                if not exists:
                    path, frame = target, entry.frame
            paths.append(str(path))
            frames.append(frame)
        return {
            "index": index,
            "line": entry.text("odom"),
            "sequence": entry.folder,
            "side": entry.side,
            "camera": cam,
            "image_paths": paths,
            "frames": frames,
            "K": intrinsics_from_projection(P[cam]),
            "calib_size": None,  # calib.txt has no image size: normalised by the decoded image
            "stereo_T": true_stereo_transform(P[cam], P[partner]),
        }

    def _poses(self, record: dict) -> np.ndarray | None:
        gt = self.ground_truth_poses(record["sequence"])
        temporal = [fr for f, fr in zip(self.frame_ids[1:], record["frames"][1:]) if f != "s"]
        if temporal and (gt is None or max(record["frames"]) >= len(gt)):
            return None
        # Ground truth is for camera 0; the rectified camera k is camera 0 shifted by S = T_k_0.
        S = T_cam_from_rect0(self.calibration(record["sequence"])[record["camera"]])
        out = []
        for f, fr in zip(self.frame_ids[1:], record["frames"][1:]):
            if f == "s":
                out.append(record["stereo_T"])
            else:
                T0 = relative_transforms(gt[record["frames"][0]], gt[fr][None])[0]
                out.append(S @ T0 @ np.linalg.inv(S))
        return np.stack(out).astype(np.float32)

    def _load(self, record: dict) -> dict:
        images = _stack_images(record["image_paths"])
        height, width = images.shape[1:3]
        sample = {
            "images": images,
            "K_norm": _k_norm(record, width, height, self.intrinsics),
            "side_sign": np.float32(-1.0 if record["side"] == "l" else 1.0),
            "index": np.int64(record["index"]),
        }
        if len(self.frame_ids) > 1:
            poses = self._poses(record)
            if poses is not None:
                sample["poses_gt"] = poses
        return sample
