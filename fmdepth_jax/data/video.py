"""Your own footage: a video, a folder of frames, or a folder of such sequences as a source.

``data.root`` (``configs/video.py``) names one of:
  * a video file (any container OpenCV decodes: .mp4, .avi, .mov, .mkv, ...): one sequence;
  * a folder that holds frames (.png / .jpg / .jpeg, ordered by name with numbers compared as
    numbers, so ``f2.png`` comes before ``f10.png``): one sequence;
  * a folder of such folders and videos, searched recursively: every video and every folder that
    directly holds frames is one sequence, named by its path below the root.

Sequences are never bridged: a target's neighbours (``frame_ids`` x ``data.frame_stride``) come from
its own sequence, and a frame that cannot be used (unreadable, of another size) splits its sequence
in two, so no window spans it. Each sequence is decoded once, cut (``data.crop``), fitted to the
network size (``data.fit``: "crop" resizes to cover and centre-crops, "pad" resizes to fit inside and
pads with black, "stretch" resizes without keeping the aspect ratio) and kept as uint8 frames in a
cache folder (``data.cache_dir``, else ``$FMDEPTH_CACHE``, else ``~/.cache/fmdepth_jax``), keyed by
the files' names, sizes and times and by the geometry; a second run, the validation split and the
evaluation read the cache. Intrinsics follow every cut and resize (simple scaling of the pixel
grid, the convention of the KITTI sources: ``c' = s c``).

Intrinsics, first found wins (``sequence_intrinsics``): ``data.intrinsics`` ("fx,fy,cx,cy" in pixels of
the original frames, or normalised by their width and height when all four are below 4; or the path
of a file), then ``intrinsics.txt`` or ``calib.txt`` in the sequence's folder or any folder above it
up to the root (a 3x3 matrix, a 3x4 projection matrix, or KITTI lines such as ``P_rect_02: ...``,
``P0: ...`` or ``K: ...``), then ``data.fov_deg`` (the horizontal field of view, principal point at
the centre: a guess, and a warning says so).

Targets are dropped, and counted in the start-up report, when a neighbour falls outside the
sequence, when the camera is static (the mean absolute grey-level difference to a temporal neighbour
is below ``data.static_threshold``: depth cannot be learnt from a camera that does not move, and
duplicated frames teach the network that every pixel is at infinity), or when the stereo partner of
a stereo config is missing. The last ``data.val_fraction`` of each sequence's frames (or the whole
sequences named in ``data.val_sequences``) is the validation and test split; no training window
reaches into it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import re
import shutil
import socket
import time
import warnings
from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from fmdepth_jax import config_base
from fmdepth_jax.runtime import errors, files, logs

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
INTRINSICS_FILES = ("intrinsics.txt", "calib.txt")
FITS = ("crop", "pad", "stretch")
# Labelled matrices of a calibration file, in the order they are preferred (KITTI raw's rectified
# left colour camera, then the odometry benchmark's first camera).
_CALIB_KEYS = ("K", "P_rect_02", "P2", "P_rect_00", "P0")
# Bumped when the cache layout or the preparation changes, so old caches are not read.
_CACHE_VERSION = 1
# Frame files a source keeps mapped at once (per process; each holds a file descriptor).
_MAX_OPEN = 64
# Frames per progress line of a long preparation.
_PROGRESS_EVERY = 200


# ----------------------------------------------------------------------------------------------
# Finding sequences
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SequenceInput:
    """One sequence of the root: a video file, or a folder's frames in order."""

    name: str  # path below the root (the root's own name when the root itself is the sequence)
    kind: str  # "video" | "frames"
    path: pathlib.Path  # the video file or the folder
    frames: tuple[pathlib.Path, ...] = ()  # "frames": the image files in order


def natural_key(name: str) -> tuple:
    """Sort key comparing runs of digits as numbers: f2 < f10."""
    return tuple(int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name))


def _images_in(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
        key=lambda p: natural_key(p.name),
    )


def find_sequences(
    root: str | os.PathLike, exclude: Sequence[str | os.PathLike] = ()
) -> list[SequenceInput]:
    """The sequences of ``root`` (module docstring), in name order, leaving out the folders of
    ``exclude`` (the stereo partner's frames, ground-truth maps) where they lie inside it. Raises
    ``DataError`` when the root does not exist, is a file of another kind, or holds neither frames
    nor videos."""
    root = pathlib.Path(root)
    skip = {pathlib.Path(p).resolve() for p in exclude if str(p)}
    if not root.exists():
        raise errors.DataError(
            f"data.root {root} does not exist; pass a video file, a folder of frames or "
            f"a folder of such folders and videos"
        )
    if root.is_file():
        if root.suffix.lower() not in VIDEO_EXTENSIONS:
            raise errors.DataError(
                f"data.root {root} is a {root.suffix or 'extension-less'} file; a file root "
                f"must be a video ({', '.join(VIDEO_EXTENSIONS)})"
            )
        return [SequenceInput(root.name, "video", root)]
    sequences = []
    for folder, subfolders, names in os.walk(root):
        subfolders[:] = sorted(
            (d for d in subfolders if (pathlib.Path(folder) / d).resolve() not in skip),
            key=natural_key,
        )
        folder = pathlib.Path(folder)
        if folder.resolve() in skip:
            continue
        rel = folder.relative_to(root).as_posix()
        images = _images_in(folder)
        if images:
            sequences.append(
                SequenceInput(root.name if rel == "." else rel, "frames", folder, tuple(images))
            )
        for name in sorted(names, key=natural_key):
            if pathlib.Path(name).suffix.lower() in VIDEO_EXTENSIONS:
                path = folder / name
                sequences.append(SequenceInput(path.relative_to(root).as_posix(), "video", path))
    if not sequences:
        raise errors.DataError(
            f"data.root {root} holds no frames ({', '.join(IMAGE_EXTENSIONS)}) and no videos "
            f"({', '.join(VIDEO_EXTENSIONS)}), in it or any folder below it"
        )
    return sorted(sequences, key=lambda s: natural_key(s.name))


def read_frames(seq: SequenceInput) -> Iterator[tuple[str, np.ndarray | None, str]]:
    """(frame name, RGB uint8 [H,W,3] or None, why unreadable) of every frame of a sequence.

    Video frames are named by their index (``000000``, ...). A video that cannot be opened, or has no
    readable first frame, raises ``DataError`` naming the file; a video whose decoding stops well
    before the frame count its container states reports the rest as one unreadable entry.
    """
    if seq.kind == "frames":
        for path in seq.frames:
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                yield path.stem, None, f"{path} cannot be decoded"
            else:
                yield path.stem, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), ""
        return
    capture = cv2.VideoCapture(str(seq.path))
    if not capture.isOpened():
        raise errors.DataError(
            f"cannot open video {seq.path}: OpenCV has no decoder for it or it is not a "
            f"video; convert it (e.g. to H.264 MP4) or extract its frames into a folder"
        )
    try:
        stated = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            yield f"{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), ""
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise errors.DataError(
            f"video {seq.path} has no readable frame (truncated or an unsupported codec)"
        )
    if (
        stated > index + 1
    ):  # containers round their frame count; more than one missing is a decoding stop
        yield (
            f"{index:06d}",
            None,
            (
                f"{seq.path}: decoding stopped at frame {index} of the {stated} its "
                f"container states (truncated file?)"
            ),
        )


# ----------------------------------------------------------------------------------------------
# Geometry: original frames -> network frames, and their intrinsics
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FrameGeometry:
    """How an original frame [H0,W0] becomes a network frame [H,W].

    Cut ``crop`` = (top, bottom, left, right) pixels, resize the rest to ``resized_hw``, then take
    the [H,W] window at ``offset`` = (oy, ox) of it (negative: pad by -oy, -ox pixels). A pixel
    coordinate u of the original frame maps to ``(u - left) * sx - ox`` (and v likewise).
    """

    source_hw: tuple[int, int]
    crop: tuple[int, int, int, int]
    resized_hw: tuple[int, int]
    offset: tuple[int, int]
    out_hw: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """(sy, sx): resized size over the cut size."""
        top, bottom, left, right = self.crop
        cut_h, cut_w = self.source_hw[0] - top - bottom, self.source_hw[1] - left - right
        return self.resized_hw[0] / cut_h, self.resized_hw[1] / cut_w


def plan_geometry(
    source_hw: tuple[int, int], crop: Sequence[int], out_hw: tuple[int, int], fit: str = "crop"
) -> FrameGeometry:
    """The ``FrameGeometry`` of ``fit`` ("crop" | "pad" | "stretch") for frames of ``source_hw``."""
    if fit not in FITS:
        raise errors.ConfigError(f"data.fit={fit!r}: must be one of {', '.join(FITS)}")
    top, bottom, left, right = (int(c) for c in crop)
    cut_h, cut_w = source_hw[0] - top - bottom, source_hw[1] - left - right
    if cut_h < 8 or cut_w < 8:
        raise errors.ConfigError(
            f"data.crop={tuple(crop)} (top, bottom, left, right) leaves {cut_h}x{cut_w} of "
            f"{source_hw[0]}x{source_hw[1]} frames; cut less"
        )
    height, width = out_hw
    if fit == "stretch":
        return FrameGeometry(
            tuple(source_hw), (top, bottom, left, right), (height, width), (0, 0), (height, width)
        )
    scale = (max if fit == "crop" else min)(height / cut_h, width / cut_w)
    # The side that decides the scale matches the output exactly; the other rounds to a whole pixel.
    resized = (
        height if math.isclose(scale, height / cut_h) else max(1, round(cut_h * scale)),
        width if math.isclose(scale, width / cut_w) else max(1, round(cut_w * scale)),
    )
    if fit == "crop":
        resized = (max(resized[0], height), max(resized[1], width))
    else:
        resized = (min(resized[0], height), min(resized[1], width))
    offset = ((resized[0] - height) // 2, (resized[1] - width) // 2)
    if fit == "pad":
        offset = (-((height - resized[0]) // 2), -((width - resized[1]) // 2))
    return FrameGeometry(
        tuple(source_hw), (top, bottom, left, right), resized, offset, (height, width)
    )


def apply_geometry(
    image: np.ndarray, geometry: FrameGeometry, *, nearest: bool = False
) -> np.ndarray:
    """An original frame [H0,W0,...] -> [H,W,...] (area/bilinear for images, nearest for depth maps)."""
    top, bottom, left, right = geometry.crop
    h0, w0 = geometry.source_hw
    cut = image[top : h0 - bottom, left : w0 - right]
    rh, rw = geometry.resized_hw
    if nearest:
        flag = cv2.INTER_NEAREST_EXACT
    else:
        flag = cv2.INTER_AREA if rh <= cut.shape[0] and rw <= cut.shape[1] else cv2.INTER_LINEAR
    resized = cv2.resize(cut, (rw, rh), interpolation=flag) if cut.shape[:2] != (rh, rw) else cut
    oy, ox = geometry.offset
    height, width = geometry.out_hw
    if oy >= 0 and ox >= 0:
        return np.ascontiguousarray(resized[oy : oy + height, ox : ox + width])
    out = np.zeros((height, width, *resized.shape[2:]), resized.dtype)
    out[-oy : -oy + rh, -ox : -ox + rw] = resized
    return out


def restore_geometry(depth: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """A network-frame depth map [H,W] -> [H0,W0] of the original frame, 0 where the network saw
    nothing (cut, cropped away, or padding); resized through disparity, bilinear."""
    top, _, left, _ = geometry.crop
    sy, sx = geometry.scale
    oy, ox = geometry.offset
    (height, width), (rh, rw) = geometry.out_hw, geometry.resized_hw
    r0, r1 = max(0, -oy), min(height, rh - oy)
    c0, c1 = max(0, -ox), min(width, rw - ox)
    y0, y1 = round(top + (r0 + oy) / sy), round(top + (r1 + oy) / sy)
    x0, x1 = round(left + (c0 + ox) / sx), round(left + (c1 + ox) / sx)
    disparity = 1.0 / np.maximum(np.asarray(depth[r0:r1, c0:c1], np.float32), 1e-12)
    disparity = cv2.resize(disparity, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    out = np.zeros(geometry.source_hw, np.float32)
    out[y0:y1, x0:x1] = 1.0 / np.maximum(disparity, 1e-12)
    return out


def transform_intrinsics(K: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """Pixel intrinsics [3,3] of the original frames -> those of the network frames."""
    top, _, left, _ = geometry.crop
    sy, sx = geometry.scale
    oy, ox = geometry.offset
    K = np.array(K, np.float64, copy=True)
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] - left) * sx - ox
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] - top) * sy - oy
    return K


# ----------------------------------------------------------------------------------------------
# Intrinsics
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# Preparation: decode once into a cache of network-sized frames
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PreparedSequence:
    """A sequence decoded and fitted to [H,W]: ``frames_file`` holds uint8 [N,H,W,3] (raw)."""

    name: str
    folder: pathlib.Path  # cache folder: frames.u8, meta.json
    names: list[str]  # frame names of the N kept frames, in order
    segments: np.ndarray  # int32 [N]: a new segment starts after every dropped frame
    source_hw: tuple[int, int]
    out_hw: tuple[int, int]
    dropped: dict[str, list[str]]  # reason -> "name: why" of the frames not kept

    @property
    def frames_file(self) -> pathlib.Path:
        return self.folder / "frames.u8"

    def __len__(self) -> int:
        return len(self.names)


def default_cache_dir() -> pathlib.Path:
    if os.environ.get("FMDEPTH_CACHE"):
        return pathlib.Path(os.environ["FMDEPTH_CACHE"])
    return (
        pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")
        / "fmdepth_jax"
    )


def _fingerprint(seq: SequenceInput) -> list:
    files = [seq.path] if seq.kind == "video" else list(seq.frames)
    out = []
    for f in files:
        st = f.stat()
        out.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    return out


def sequence_cache_key(
    seq: SequenceInput, out_hw: tuple[int, int], crop: Sequence[int], fit: str
) -> str:
    """Hex key of a sequence's files (names, sizes, times) and the geometry that prepares it."""
    payload = json.dumps(
        [_CACHE_VERSION, seq.kind, _fingerprint(seq), list(out_hw), [int(c) for c in crop], fit]
    )
    return hashlib.sha1(payload.encode()).hexdigest()[:20]


def _read_prepared(folder: pathlib.Path) -> PreparedSequence | None:
    meta_file = folder / "meta.json"
    if not meta_file.is_file():
        return None
    try:
        meta = json.loads(meta_file.read_text())
        n, (h, w) = len(meta["names"]), meta["out_hw"]
        if (folder / "frames.u8").stat().st_size != n * h * w * 3:
            return None
    except (OSError, ValueError, KeyError, TypeError):  # damaged: prepared again
        return None
    return PreparedSequence(
        meta["name"],
        folder,
        meta["names"],
        np.asarray(meta["segments"], np.int32),
        tuple(meta["source_hw"]),
        (h, w),
        meta["dropped"],
    )


def prepare_sequence(
    seq: SequenceInput,
    out_hw: tuple[int, int],
    *,
    crop: Sequence[int] = (0, 0, 0, 0),
    fit: str = "crop",
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> PreparedSequence:
    """Decodes a sequence once into ``cache_dir/<key>/`` (reused when the key matches).

    The first readable frame sets the sequence's size; later frames of another size and unreadable
    frames are dropped, named in ``dropped`` and end a segment. The cache folder appears only when
    complete (written beside, then renamed), so an interrupted preparation is redone, never read.
    """
    cache_dir = pathlib.Path(cache_dir) if cache_dir else default_cache_dir()
    key = sequence_cache_key(seq, out_hw, crop, fit)
    folder = cache_dir / key
    prepared = _read_prepared(folder) if folder.is_dir() else None
    if prepared is not None:
        return prepared
    # Checked before minutes of decoding, and again at the first write that fails.
    files.check_writable(cache_dir, "the frame cache (data.cache_dir)")
    cache_dir.mkdir(parents=True, exist_ok=True)
    # Named by host and process: the processes of a multi-host run may share the cache folder.
    partial = cache_dir / f"{key}.partial-{socket.gethostname()}-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    names: list[str] = []
    segments: list[int] = []
    dropped: dict[str, list[str]] = {"unreadable": [], "other size": []}
    geometry, segment, start = None, 0, time.time()
    stated = len(seq.frames) if seq.kind == "frames" else _stated_frame_count(seq.path)
    try:
        with open(partial / "frames.u8", "wb") as out:
            for count, (name, rgb, why) in enumerate(read_frames(seq), 1):
                if rgb is None:
                    dropped["unreadable"].append(f"{name}: {why}")
                    segment += 1
                elif geometry is not None and rgb.shape[:2] != geometry.source_hw:
                    dropped["other size"].append(
                        f"{name}: {rgb.shape[0]}x{rgb.shape[1]}, the sequence is "
                        f"{geometry.source_hw[0]}x{geometry.source_hw[1]} (height x width)"
                    )
                    segment += 1
                else:
                    if geometry is None:
                        geometry = plan_geometry(rgb.shape[:2], crop, out_hw, fit)
                    out.write(
                        np.ascontiguousarray(apply_geometry(rgb, geometry), np.uint8).tobytes()
                    )
                    names.append(name)
                    segments.append(segment)
                if progress and stated > _PROGRESS_EVERY and count % _PROGRESS_EVERY == 0:
                    logs.print_progress(
                        f"decoding {seq.name}", count, max(stated, count), start, "frames"
                    )
        if geometry is None:
            first = (dropped["unreadable"] or ["no frames"])[0]
            raise errors.DataError(
                f"sequence {seq.path} has no readable frame (the first: {first}); remove it "
                f"from data.root or fix it"
            )
        meta = {
            "name": seq.name,
            "path": str(seq.path),
            "names": names,
            "segments": segments,
            "source_hw": list(geometry.source_hw),
            "out_hw": list(out_hw),
            "dropped": dropped,
        }
        (partial / "meta.json").write_text(json.dumps(meta))
        if (
            folder.is_dir() and _read_prepared(folder) is None
        ):  # a damaged copy (a crash while copying)
            shutil.rmtree(folder, ignore_errors=True)
        try:
            partial.rename(folder)
        except OSError:  # another process finished the same sequence first: use its copy
            shutil.rmtree(partial, ignore_errors=True)
    except BaseException as error:
        shutil.rmtree(partial, ignore_errors=True)
        if files.is_storage_error(error):
            raise files.storage_error(
                cache_dir, error, "set data.cache_dir (or FMDEPTH_CACHE) to a folder with room"
            ) from error
        raise
    prepared = _read_prepared(folder)
    if prepared is None:
        raise errors.DataError(f"the frame cache {folder} is incomplete; delete it and run again")
    return prepared


def _stated_frame_count(path: pathlib.Path) -> int:
    capture = cv2.VideoCapture(str(path))
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    finally:
        capture.release()


def open_frames(prepared: PreparedSequence) -> np.ndarray:
    """uint8 [N,H,W,3] memory map of a prepared sequence's frames (read-only)."""
    h, w = prepared.out_hw
    if len(prepared) == 0:
        return np.zeros((0, h, w, 3), np.uint8)
    return np.memmap(prepared.frames_file, np.uint8, mode="r", shape=(len(prepared), h, w, 3))


def frame_differences(frames: np.ndarray, pairs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Mean absolute grey-level difference in [0,1] of each (i, j) of ``pairs`` [P,2], at a quarter
    of the resolution (fast, and blind to sensor noise that a static camera still shows)."""
    out = np.empty(len(pairs), np.float32)
    step = 4 if min(frames.shape[1:3]) >= 32 else 1
    weights = np.array([0.299, 0.587, 0.114], np.float32)
    for s in range(0, len(pairs), chunk):
        p = pairs[s : s + chunk]
        a = np.asarray(frames[p[:, 0], ::step, ::step], np.float32) @ weights
        b = np.asarray(frames[p[:, 1], ::step, ::step], np.float32) @ weights
        out[s : s + chunk] = np.abs(a - b).mean(axis=(1, 2)) / 255.0
    return out


# ----------------------------------------------------------------------------------------------
# The source
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Sequence:
    """What the source keeps of one prepared sequence (pickled into grain workers: no arrays open)."""

    prepared: PreparedSequence
    K_norm: np.ndarray  # [3,3] intrinsics normalised by the network frames' width and height
    intrinsics_from: str
    right: PreparedSequence | None  # the stereo partner's frames (same names), when stereo
    right_index: dict[str, int] | None
    input: SequenceInput
    root: pathlib.Path

    def gt_folder(self, gt_root: str) -> pathlib.Path:
        """Where its ground-truth maps are: ``gt_root`` itself for the root's own sequence, else
        the sequence's path below it (a video's without its suffix)."""
        if self.input.path == self.root:
            return pathlib.Path(gt_root)
        name = pathlib.Path(self.input.name)
        return pathlib.Path(gt_root) / (
            name.with_suffix("") if self.input.kind == "video" else name
        )


class VideoSource:
    """Random-access source (the data contract of ``fmdepth_jax.data``) over prepared sequences.

    ``targets`` lists (sequence number, frame position) of the split's usable targets;
    ``report`` counts what was dropped and why.
    """

    def __init__(
        self,
        sequences: list[_Sequence],
        targets: list[tuple[int, int]],
        *,
        frame_ids: Sequence,
        stride: int,
        split: str,
        report: dict,
        geometry: dict[int, FrameGeometry],
        gt_root: str = "",
    ):
        self.sequences = sequences
        self.targets = targets
        self.frame_ids = tuple(frame_ids)
        self.stride = int(stride)
        self.split = split
        self.report = report
        self.geometry = geometry
        self.gt_root = str(gt_root)  # "": no depth_gt in the samples
        self.skip_unreadable = False
        self._open: dict[int, np.ndarray] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = {}
        return state

    def __len__(self) -> int:
        return len(self.targets)

    def _frames(self, key: int, right: bool = False) -> np.ndarray:
        """uint8 [N,H,W,3] of a sequence (its stereo partner with ``right``), opened once per process."""
        slot = key * 2 + int(right)
        if slot not in self._open:
            seq = self.sequences[key]
            if len(self._open) >= _MAX_OPEN:  # each map holds a file descriptor: close the oldest
                self._open.pop(next(iter(self._open)))
            self._open[slot] = open_frames(seq.right if right else seq.prepared)
        return self._open[slot]

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        key, pos = self.targets[index]
        seq = self.sequences[key]
        name = seq.prepared.names[pos]
        return {
            "index": index,
            "sequence": key,
            "position": pos,
            "line": f"{seq.prepared.name} frame {name}",
            "name": name,
        }

    def load(self, record: dict) -> dict:
        key, pos = record["sequence"], record["position"]
        seq = self.sequences[key]
        frames = self._frames(key)
        images = []
        for f in self.frame_ids:
            if f == "s":
                images.append(self._frames(key, right=True)[seq.right_index[record["name"]]])
            else:
                images.append(frames[pos + int(f) * self.stride])
        sample = {
            "images": np.stack(images),
            "K_norm": seq.K_norm.astype(np.float32),
            "side_sign": np.float32(-1.0),
            "index": np.int64(record["index"]),
        }
        if self.gt_root:
            sample["depth_gt"] = self._ground_truth(key, record["name"])
        return sample

    def _ground_truth(self, key: int, name: str) -> np.ndarray:
        """[H,W] metres (0 = invalid) of a target, through the sequence's crop and fit."""
        seq = self.sequences[key]
        path = find_ground_truth(seq.gt_folder(self.gt_root), name)
        depth = read_ground_truth(path)
        geometry = self.geometry[key]
        if depth.shape != geometry.source_hw:
            raise errors.DataError(
                f"ground truth {path} is {depth.shape[0]}x{depth.shape[1]}; its frame is "
                f"{geometry.source_hw[0]}x{geometry.source_hw[1]} (height x width; maps must be at "
                f"the frames' original size)"
            )
        return apply_geometry(depth, geometry, nearest=True).astype(np.float32)


def find_ground_truth(folder: pathlib.Path, name: str) -> pathlib.Path:
    for ext in (".npy", ".png"):
        if (folder / f"{name}{ext}").is_file():
            return folder / f"{name}{ext}"
    raise errors.DataError(
        f"no ground-truth depth for frame {name}: looked for {folder / (name + '.npy')} and "
        f"{folder / (name + '.png')} (eval.gt_root: .npy in metres or 16-bit png of metres x 256)"
    )


def read_ground_truth(path: pathlib.Path) -> np.ndarray:
    """[H,W] float32 metres of a ``.npy`` (metres) or a 16-bit ``.png`` (metres x 256, KITTI's)."""
    if path.suffix == ".npy":
        depth = np.load(path)
        if depth.ndim != 2:
            raise errors.DataError(
                f"ground truth {path} has shape {depth.shape}; expected [H,W] metres"
            )
        return np.asarray(depth, np.float32)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        what = "unreadable" if raw is None else f"{raw.dtype} {raw.shape}"
        raise errors.DataError(
            f"ground truth {path} is {what}; a png must be 16-bit single-channel, metres x 256"
        )
    return raw.astype(np.float32) / 256.0


def _temporal(frame_ids: Sequence) -> list[int]:
    return [int(f) for f in frame_ids if f != "s" and f != 0]


def window_length(frame_ids: Sequence, stride: int) -> int:
    """Frames of a sequence that one target's window spans: (-1, 0, 1) at stride 2 spans 5."""
    offsets = [0, *_temporal(frame_ids)]
    return (max(offsets) - min(offsets)) * int(stride) + 1


def split_targets(
    prepared: PreparedSequence,
    *,
    frame_ids: Sequence,
    stride: int,
    val_fraction: float,
    held_out: bool,
    frames: np.ndarray,
    static_threshold: float,
    has_partner: np.ndarray | None,
) -> tuple[dict[str, list[int]], dict[str, int], int]:
    """({"train": positions, "val": positions}, dropped counts, held-out frames) of one sequence.

    A target's window (its temporal neighbours ``f * stride``) must lie in one segment and one part;
    the last ``val_fraction`` of the frames (all of them when ``held_out``) is the validation part.
    """
    n = len(prepared)
    offsets = [f * stride for f in _temporal(frame_ids)]
    lo, hi = -min([0, *offsets]), max([0, *offsets])
    val_start = 0 if held_out else n - int(math.ceil(val_fraction * n)) if val_fraction > 0 else n
    part = np.where(np.arange(n) >= val_start, 1, 0)
    counts = {"window": 0, "static": 0, "no stereo partner": 0}
    candidates = []
    for t in range(n):
        if t - lo < 0 or t + hi >= n:
            counts["window"] += 1
            continue
        window = [t + o for o in offsets]
        if any(prepared.segments[w] != prepared.segments[t] or part[w] != part[t] for w in window):
            counts["window"] += 1
            continue
        if has_partner is not None and not has_partner[t]:
            counts["no stereo partner"] += 1
            continue
        candidates.append(t)
    if offsets and candidates and static_threshold > 0:
        pairs = np.array([(t, t + o) for t in candidates for o in offsets], np.int64)
        diffs = frame_differences(frames, pairs).reshape(len(candidates), len(offsets)).min(axis=1)
        moving = diffs >= static_threshold
        counts["static"] = int(np.count_nonzero(~moving))
        candidates = [t for t, keep in zip(candidates, moving) if keep]
    out = {
        "train": [t for t in candidates if part[t] == 0],
        "val": [t for t in candidates if part[t] == 1],
    }
    return out, counts, n - val_start


class NoHeldOutTargets(FileNotFoundError):
    """The footage has no usable validation / test target: training runs without validation, and
    ``train.py`` skips its final evaluation (``experiment``)."""


# Prepared sources per process, so that train, validation and evaluation decode and report once.
_SOURCES: dict[str, dict] = {}


def make_video_source(data, split: str, *, gt_root: str = "", progress: bool = True) -> VideoSource:
    """The ``split`` ("train" | "val" | "test"; test is the validation part) of ``data.root``.

    Prints the start-up report (sequences, usable targets, resolution, intrinsics, what was
    dropped and why) the first time a process builds a source of this data block.
    """
    frame_ids = tuple(data.frame_ids)
    stride = int(data.frame_stride)
    stereo = "s" in frame_ids
    if gt_root and pathlib.Path(data.root).is_dir():
        inside = pathlib.Path(gt_root).resolve()
        if (
            inside == pathlib.Path(data.root).resolve()
            or pathlib.Path(data.root).resolve() in inside.parents
        ):
            raise errors.ConfigError(
                f"eval.gt_root={gt_root} lies inside data.root={data.root}: training reads "
                f"every image below data.root as frames; move the depth maps elsewhere"
            )
    key = json.dumps(
        [
            str(data.root),
            data.height,
            data.width,
            list(data.crop),
            data.fit,
            list(frame_ids),
            stride,
            data.val_fraction,
            list(data.val_sequences),
            data.static_threshold,
            str(data.intrinsics),
            data.fov_deg,
            data.stereo_root,
            str(data.cache_dir),
        ]
    )
    if key not in _SOURCES:
        _SOURCES[key] = _build(data, frame_ids, stride, stereo, progress)
        print(format_report(_SOURCES[key]["report"]), flush=True)
    built = _SOURCES[key]
    part = "train" if split == "train" else "val"
    targets = built["targets"][part]
    if not targets:
        r = built["report"]
        if part == "val" and not r["val_frames"]:
            raise NoHeldOutTargets(
                f"data.root {data.root} has no validation part: data.val_fraction=0 and no "
                f"data.val_sequences"
            )
        if part == "val":  # training goes on without validation; an evaluation says so in one line
            raise NoHeldOutTargets(
                f"data.root {data.root}: the held-out part ({r['val_frames']} frames) has no usable target "
                f"({_dropped_text(r)}); a target needs {r['window']} moving frames of one part: raise "
                f"data.val_fraction, or hold out whole sequences with data.val_sequences"
            )
        raise errors.DataError(
            f"data.root {data.root}: no usable training targets of {r['frames']} frames in "
            f"{len(r['sequences'])} sequence(s) ({_dropped_text(r)}); lower data.frame_stride, "
            f"data.static_threshold or data.val_fraction, or add footage"
        )
    return VideoSource(
        built["sequences"],
        targets,
        frame_ids=frame_ids,
        stride=stride,
        split=split,
        report=built["report"],
        geometry=built["geometry"],
        gt_root=gt_root,
    )


def _build(data, frame_ids, stride, stereo, progress) -> dict:
    root = pathlib.Path(data.root)
    if not str(data.root):
        raise errors.ConfigError(
            "data.name='video' needs --config.data.root=<a video, a folder of frames, or a "
            "folder of them>"
        )
    out_hw = (int(data.height), int(data.width))
    inputs = find_sequences(root, exclude=(data.stereo_root,))
    if stereo:
        if not str(data.stereo_root):
            raise errors.ConfigError(
                "frame_ids has 's' (stereo) but data.stereo_root is empty: point it at the "
                "right camera's frames (same folder layout and names)"
            )
        stereo_root = pathlib.Path(data.stereo_root)
    held = set(data.val_sequences)
    unknown = held - {s.name for s in inputs}
    if unknown:
        raise errors.ConfigError(
            f"data.val_sequences names {sorted(unknown)}, not sequences of {root}; they are: "
            f"{', '.join(s.name for s in inputs)}"
        )
    sequences, geometry = [], {}
    targets = {"train": [], "val": []}
    report = {
        "root": str(root),
        "out_hw": out_hw,
        "fit": data.fit,
        "crop": tuple(data.crop),
        "stride": stride,
        "window": window_length(frame_ids, stride),
        "sequences": [],
        "frames": 0,
        "val_frames": 0,
        "dropped_frames": {"unreadable": 0, "other size": 0},
        "dropped_targets": {"window": 0, "static": 0, "no stereo partner": 0},
        "short_sequences": [],
        "first_dropped": {},
    }
    for seq in inputs:
        prepared = prepare_sequence(
            seq,
            out_hw,
            crop=tuple(data.crop),
            fit=data.fit,
            cache_dir=str(data.cache_dir) or None,
            progress=progress,
        )
        for reason, names in prepared.dropped.items():
            report["dropped_frames"][reason] += len(names)
            if names:
                report["first_dropped"].setdefault(reason, f"{seq.name}, frame {names[0]}")
        geo = plan_geometry(prepared.source_hw, tuple(data.crop), out_hw, data.fit)
        K, how = sequence_intrinsics(
            seq, root, prepared.source_hw, setting=str(data.intrinsics), fov_deg=float(data.fov_deg)
        )
        check_intrinsics(K, prepared.source_hw, f"sequence {seq.name} (intrinsics from {how})")
        if how.startswith("data.fov_deg"):
            warnings.warn(
                f"sequence {seq.name}: intrinsics from {how}; depth and pose will be off by what the "
                f"guess is off. Measure them (README 'Train on your own video').",
                stacklevel=2,
            )
        K_net = transform_intrinsics(K, geo)
        K_norm = K_net.copy()
        K_norm[0] /= out_hw[1]
        K_norm[1] /= out_hw[0]
        right, right_index, has_partner = None, None, None
        if stereo:
            right_input = _partner_sequence(seq, root, stereo_root)
            right = prepare_sequence(
                right_input,
                out_hw,
                crop=tuple(data.crop),
                fit=data.fit,
                cache_dir=str(data.cache_dir) or None,
                progress=progress,
            )
            if right.source_hw != prepared.source_hw:
                raise errors.DataError(
                    f"the stereo partner {right_input.path} has frames of "
                    f"{right.source_hw[0]}x{right.source_hw[1]}, its left sequence "
                    f"{prepared.source_hw[0]}x{prepared.source_hw[1]} (height x width)"
                )
            right_index = {n: i for i, n in enumerate(right.names)}
            has_partner = np.array([n in right_index for n in prepared.names])
        key = len(sequences)
        sequences.append(_Sequence(prepared, K_norm, how, right, right_index, seq, root))
        geometry[key] = geo
        frames = open_frames(prepared)
        parts, counts, held_out_frames = split_targets(
            prepared,
            frame_ids=frame_ids,
            stride=stride,
            val_fraction=float(data.val_fraction),
            held_out=seq.name in held,
            frames=frames,
            static_threshold=float(data.static_threshold),
            has_partner=has_partner,
        )
        for reason, count in counts.items():
            report["dropped_targets"][reason] += count
        if len(prepared) < report["window"]:
            report["short_sequences"].append(f"{seq.name} ({len(prepared)} frames)")
        for part in ("train", "val"):
            targets[part].extend((key, t) for t in parts[part])
        report["frames"] += len(prepared)
        report["val_frames"] += held_out_frames
        report["sequences"].append(
            {
                "name": seq.name,
                "kind": seq.kind,
                "frames": len(prepared),
                "source_hw": prepared.source_hw,
                "intrinsics_from": how,
                "K": [
                    round(float(K_net[0, 0]), 2),
                    round(float(K_net[1, 1]), 2),
                    round(float(K_net[0, 2]), 2),
                    round(float(K_net[1, 2]), 2),
                ],
                "train": len(parts["train"]),
                "val": len(parts["val"]),
            }
        )
    if not targets["train"] and not targets["val"]:
        raise errors.DataError(
            f"data.root {root}: none of its {report['frames']} frames can be a target "
            f"({_dropped_text(report)}); a target needs {report['window']} frames of one "
            f"sequence (frame_ids {tuple(frame_ids)} at data.frame_stride={stride})"
        )
    return {"sequences": sequences, "targets": targets, "report": report, "geometry": geometry}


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


def _partner_sequence(
    seq: SequenceInput, root: pathlib.Path, stereo_root: pathlib.Path
) -> SequenceInput:
    """The right camera's sequence of a left one: the same path below data.stereo_root."""
    own = seq.path == root  # the root is the sequence: its partner is data.stereo_root itself
    if seq.kind == "video":
        path = stereo_root if own else stereo_root / seq.name
        if not path.is_file():
            raise errors.DataError(
                f"no stereo partner for {seq.path}: {path} does not exist (data.stereo_root "
                f"mirrors data.root's layout)"
            )
        return SequenceInput(seq.name, "video", path)
    folder = stereo_root if own else stereo_root / seq.name
    if not folder.is_dir():
        raise errors.DataError(
            f"no stereo partner for {seq.path}: {folder} does not exist (data.stereo_root "
            f"mirrors data.root's layout, with the same frame names)"
        )
    by_stem = {p.stem: p for p in _images_in(folder)}
    frames = tuple(by_stem[p.stem] for p in seq.frames if p.stem in by_stem)
    return SequenceInput(seq.name, "frames", folder, frames)


def _dropped_text(report: dict) -> str:
    f, t = report["dropped_frames"], report["dropped_targets"]
    parts = [
        f"{f['unreadable']} unreadable frames",
        f"{f['other size']} frames of another size",
        f"{t['static']} static targets (camera not moving)",
        f"{t['window']} targets whose window leaves the sequence or its part",
    ]
    if t["no stereo partner"]:
        parts.append(f"{t['no stereo partner']} targets without a stereo partner")
    if report["short_sequences"]:
        parts.append(
            f"{len(report['short_sequences'])} sequences shorter than the {report['window']}-frame "
            f"window: {', '.join(report['short_sequences'][:3])}"
        )
    return "; ".join(parts)


def format_report(report: dict) -> str:
    """The start-up report of a video source: one line per sequence, then what was dropped."""
    h, w = report["out_hw"]
    train = sum(s["train"] for s in report["sequences"])
    val = sum(s["val"] for s in report["sequences"])
    lines = [
        f"video data {report['root']}: {len(report['sequences'])} sequence(s), {report['frames']} frames, "
        f"{train} training and {val} validation targets at {h}x{w} (sizes are height x width; fit "
        f"{report['fit']}, crop {report['crop']} top/bottom/left/right, frame stride {report['stride']})"
    ]
    for s in report["sequences"][:20]:
        fx, fy, cx, cy = s["K"]
        lines.append(
            f"  {s['name']} ({s['kind']}, {s['source_hw'][0]}x{s['source_hw'][1]}): {s['frames']} frames, "
            f"{s['train']} train / {s['val']} val targets; fx {fx} fy {fy} cx {cx} cy {cy} at {h}x{w} "
            f"from {s['intrinsics_from']}"
        )
    if len(report["sequences"]) > 20:
        lines.append(f"  ... and {len(report['sequences']) - 20} more sequences")
    lines.append(f"  dropped: {_dropped_text(report)}")
    for reason, where in report["first_dropped"].items():
        lines.append(f"  first {reason} frame: {where}")
    return "\n".join(lines)
