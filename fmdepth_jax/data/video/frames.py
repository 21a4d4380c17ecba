"""Reading own footage: the sequences of ``data.root`` (videos, folders of frames), their frames,
and their preparation: each decoded once, cut and fitted, into a cache of network-sized frames."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import re
import shutil
import socket
import time
from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from fmdepth_jax.data.video.geometry import apply_geometry, plan_geometry
from fmdepth_jax.runtime import errors, files, logs

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")


# Bumped when the cache layout or the preparation changes, so old caches are not read.
_CACHE_VERSION = 1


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
