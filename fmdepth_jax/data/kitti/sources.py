"""The KITTI sources (docs/design.md §4.1): ``KittiRawSource`` (raw drives, with depth and OXTS
poses) and ``KittiOdometrySource`` (odometry sequences, with ground-truth poses)."""

from __future__ import annotations

import logging
import os
import pathlib
from collections.abc import Iterable, Sequence

import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K
from fmdepth_jax.data.kitti.formats import (
    JPEG_SUFFIXES,
    RAW_SIDE_TO_CAMERA,
    KittiCalibration,
    KittiDataError,
    PathLike,
    SplitEntry,
    T_cam_from_rect0,
    T_cam_imu,
    intrinsics_from_projection,
    load_raw_calibration,
    normalize_intrinsics,
    oxts_relative_transforms,
    read_odometry_calib,
    read_odometry_poses,
    read_oxts_packet,
    read_rgb,
    read_split,
    relative_transforms,
    true_stereo_transform,
)
from fmdepth_jax.data.kitti.ground_truth import (
    GROUND_TRUTHS,
    generate_depth_map,
    read_projected_depth,
)

_log = logging.getLogger(__name__)


_OTHER_SIDE = {"l": "r", "r": "l"}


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


def _stack_images(paths: Sequence[str], *, half_size_jpeg: bool = False) -> np.ndarray:
    images = [read_rgb(p, half_size_jpeg=half_size_jpeg) for p in paths]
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

    def load(self, record: dict, **options) -> dict | None:
        """record -> sample dict (see the data contract), or None when skip_unreadable and a file of
        the sample is missing or unreadable (the pipeline filters None; see docs/data.md).
        ``options`` go to the source's ``_load`` (``KittiRawSource``: ``shrink_to``)."""
        try:
            return self._load(record, **options)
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
    ``load(record, shrink_to=(h, w))``: the frames will be shrunk to at most (h, w); when that is
    at most half the calibrated size, JPEG frames come decoded at half size (every other key of the
    sample stays at the native size).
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

    #: ``load(record, shrink_to=(h, w))`` may decode JPEGs at half size (``_decode``).
    decodes_reduced = True

    def _decode(self, record: dict, shrink_to: tuple[int, int] | None) -> tuple[np.ndarray, tuple]:
        """-> (uint8 [F,h,w,3] frames, native (height, width)).

        With ``shrink_to`` (the largest size the frames will be resized to) at most half the
        calibrated image size on both sides, and every frame a JPEG, they are decoded at half size:
        the resize that follows stays a shrink, and the native size (for the intrinsics and the
        depth) is the calibration's. Frames whose half-size decode is not half that size (a
        calibration that does not fit them) are decoded again in full, as are PNGs.
        """
        paths = record["image_paths"]
        size = record.get("calib_size")
        if (
            shrink_to is not None
            and size is not None
            and all(str(p).lower().endswith(JPEG_SUFFIXES) for p in paths)
        ):
            width, height = size
            if 2 * shrink_to[0] <= height and 2 * shrink_to[1] <= width:
                try:
                    images = _stack_images(paths, half_size_jpeg=True)
                except KittiDataError:  # frames of two sizes: the full decode says which
                    images = None
                if images is not None and images.shape[1:3] == (-(-height // 2), -(-width // 2)):
                    return images, (height, width)
        images = _stack_images(paths)
        return images, images.shape[1:3]

    def _load(self, record: dict, shrink_to: tuple[int, int] | None = None) -> dict:
        images, (height, width) = self._decode(record, shrink_to)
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
