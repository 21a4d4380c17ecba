"""KITTI's file formats: split lines, calibration files, OXTS packets, odometry poses, images.

Readers return numpy arrays in the conventions of ``fmdepth_jax.data.kitti``; a file that exists
but cannot be used raises ``KittiDataError`` naming it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from fmdepth_jax.config_base import NOMINAL_STEREO_BASELINE
from fmdepth_jax.runtime import errors

PathLike = str | os.PathLike

EARTH_RADIUS = 6378137.0  # metres, the value of the KITTI devkit's Mercator projection

RAW_SIDE_TO_CAMERA = {"l": 2, "r": 3}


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
# Images
# ----------------------------------------------------------------------------------------------


JPEG_SUFFIXES = (".jpg", ".jpeg")


def read_rgb(path: PathLike, *, half_size_jpeg: bool = False) -> np.ndarray:
    """Decode an 8-bit image file -> uint8 [H,W,3] RGB (grayscale replicated to 3 channels).

    ``half_size_jpeg``: a JPEG is decoded at half its size, [ceil(H/2),ceil(W/2),3], by libjpeg's
    scaled inverse DCT (``cv2.IMREAD_REDUCED_COLOR_2``: about half the CPU of a full decode, and
    pixels that differ from area-averaging the full decode; docs/performance.md measures by how
    much). Other formats are decoded at their full size whatever it says.

    Raises FileNotFoundError for a missing file and KittiDataError when OpenCV cannot decode it
    (cv2.imread returns None for truncated or corrupt files)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"image {path} does not exist (check data_root, the split and image_ext; see docs/data.md)"
        )
    half = half_size_jpeg and path.suffix.lower() in JPEG_SUFFIXES
    image = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_2 if half else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise KittiDataError(
            f"image {path} cannot be decoded (truncated or corrupt file); re-download or re-extract it"
        )
    if image.dtype != np.uint8:
        raise KittiDataError(f"image {path} has dtype {image.dtype}, expected an 8-bit image")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    # cvtColor reorders the channels (and drops alpha) about 20x faster than numpy's copy through a
    # reversed stride, which cost almost as much as decoding a KITTI JPEG.
    code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(image, code)
