"""The intrinsics of a sequence: ``data.intrinsics``, an ``intrinsics.txt`` / ``calib.txt`` beside
its frames, or a guess from ``data.fov_deg``; and the check that they can be a camera's."""

from __future__ import annotations

import math
import os
import pathlib

import numpy as np

from fmdepth_jax import config_base
from fmdepth_jax.data.video.frames import SequenceInput
from fmdepth_jax.runtime import errors

INTRINSICS_FILES = ("intrinsics.txt", "calib.txt")


# Labelled matrices of a calibration file, in the order they are preferred (KITTI raw's rectified
# left colour camera, then the odometry benchmark's first camera).
_CALIB_KEYS = ("K", "P_rect_02", "P2", "P_rect_00", "P0")


def intrinsics_matrix(
    fx: float, fy: float, cx: float, cy: float, source_hw: tuple[int, int]
) -> np.ndarray:
    """[3,3] pixel intrinsics; values all below 4 are read as normalised by width / height."""
    if max(abs(fx), abs(fy), abs(cx), abs(cy)) < 4:
        fx, cx = fx * source_hw[1], cx * source_hw[1]
        fy, cy = fy * source_hw[0], cy * source_hw[0]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_intrinsics_file(path: str | os.PathLike) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a 3x3 matrix, a 3x4 projection matrix, or labelled KITTI lines
    (``K:``, ``P_rect_02:``, ``P2:``, ``P_rect_00:``, ``P0:``, the first of them present)."""
    path = pathlib.Path(path)
    text = path.read_text()
    labelled: dict[str, list[float]] = {}
    bare: list[float] = []
    try:
        for line in text.splitlines():
            line = line.split("#")[0].strip()
            if not line:
                continue
            key, sep, rest = line.partition(":")
            if sep and not _is_number(key):
                values = rest.replace(",", " ").split()
                if values and all(_is_number(v) for v in values):
                    labelled[key.strip()] = [float(v) for v in values]
            else:
                bare.extend(float(v) for v in line.replace(",", " ").split())
    except ValueError as error:
        raise errors.DataError(
            f"intrinsics file {path}: {error}; write a 3x3 or 3x4 matrix, or KITTI lines "
            f"'P_rect_02: 12 numbers'"
        ) from error
    values = next((labelled[k] for k in _CALIB_KEYS if k in labelled), None) if labelled else bare
    if values is None or len(values) not in (9, 12):
        found = f"keys {sorted(labelled)}" if labelled else f"{len(bare)} numbers"
        raise errors.DataError(
            f"intrinsics file {path}: expected a 3x3 matrix (9 numbers), a 3x4 projection "
            f"matrix (12) or one of the lines {', '.join(k + ':' for k in _CALIB_KEYS)}; found "
            f"{found}"
        )
    M = np.asarray(values, np.float64).reshape(3, len(values) // 3)
    if not np.isfinite(M).all():
        raise errors.DataError(
            f"intrinsics file {path}: it holds a value that is not a finite number (NaN or "
            f"infinity); write the camera's fx, fy, cx, cy in pixels"
        )
    return float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2])


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def find_intrinsics_file(seq: SequenceInput, root: pathlib.Path) -> pathlib.Path | None:
    """``intrinsics.txt`` / ``calib.txt`` in the sequence's folder (a video's: the one holding it)
    or a folder above it, up to and including the root."""
    folder = seq.path if seq.kind == "frames" else seq.path.parent
    stop = root if root.is_dir() else root.parent
    while True:
        for name in INTRINSICS_FILES:
            if (folder / name).is_file():
                return folder / name
        if folder == stop or folder.parent == folder or stop not in folder.parents:
            return None
        folder = folder.parent


def sequence_intrinsics(
    seq: SequenceInput,
    root: pathlib.Path,
    source_hw: tuple[int, int],
    *,
    setting: str = "",
    fov_deg: float = 0.0,
) -> tuple[np.ndarray, str]:
    """(pixel intrinsics [3,3] of the original frames, where they came from) for one sequence."""
    given = config_base.parse_intrinsics_setting(setting)
    if isinstance(given, tuple):
        how = "normalised" if max(map(abs, given)) < 4 else "pixels"
        return intrinsics_matrix(*given, source_hw), f"data.intrinsics ({how})"
    path = given if given is not None else find_intrinsics_file(seq, root)
    if path is not None:
        return intrinsics_matrix(*read_intrinsics_file(path), source_hw), str(path)
    if fov_deg and 0 < fov_deg < 180:
        fx = source_hw[1] / 2 / math.tan(math.radians(fov_deg) / 2)
        return (
            intrinsics_matrix(fx, fx, source_hw[1] / 2, source_hw[0] / 2, source_hw),
            f"data.fov_deg={fov_deg:g} (a guess: square pixels, principal point at the centre)",
        )
    raise errors.ConfigError(
        f"no intrinsics for sequence {seq.name!r} of {root}: give one of --config.data.intrinsics=fx,fy,cx,cy "
        f"(pixels of the original frames, or normalised when all are below 4), a file {' or '.join(INTRINSICS_FILES)} "
        f"beside the frames (3x3 or 3x4 matrix, KITTI 'P_rect_02:' lines accepted), or "
        f"--config.data.fov_deg=<horizontal field of view> (a guess); README 'Train on your own video' says how "
        f"to measure them"
    )


def check_intrinsics(K: np.ndarray, source_hw: tuple[int, int], where: str) -> None:
    """A ``ConfigError`` for intrinsics no pinhole camera of these frames has: a principal point off
    the frame, or a focal length under 5 % of the width (a field of view over 170°; normalised
    values of 4 or more are read as pixels and land here)."""
    h, w = source_hw
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    finite = bool(np.isfinite([fx, fy, cx, cy]).all())
    if not finite or not (0 <= cx <= w and 0 <= cy <= h) or fx < 0.05 * w or fy < 0.05 * h:
        raise errors.ConfigError(
            f"{where}: fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g} cannot be a camera of {h}x{w} (height x width) "
            f"frames: the principal point must lie in the frame and the focal lengths above 5 % of its size. "
            f"Give pixels of the original frames, or values normalised by width / height (all below 4)"
        )
