"""Writing files so that a crash leaves the old content or the new one, never a part of it; the
checks that a path can be a run folder and can be written; and full disks, read-only places and
missing permissions as one-line errors that name the path."""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import tempfile
from collections.abc import Iterator

import cv2

from fmdepth_jax.runtime import errors

#: errno values that mean "this place cannot take the write", not "a bug".
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_READ_ONLY = (errno.EROFS,)
_FORBIDDEN = (errno.EACCES, errno.EPERM)
STORAGE_ERRNOS = _FULL + _READ_ONLY + _FORBIDDEN


@contextlib.contextmanager
def replaced_when_done(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yields a temporary path beside ``path``; when the block ends without an error, the
    temporary file is renamed over ``path`` (atomic on POSIX), otherwise it is removed.

    The temporary name keeps the suffix (``.x.tmp.npy``), so writers that pick a format by the
    suffix (OpenCV, numpy) still do. A full disk or a read-only place raises
    ``errors.StorageError`` naming ``path``.
    """
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        with storage_errors(path):
            yield tmp
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):  # a read-only place has no temporary file to remove
            if tmp.exists():
                tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """``path.write_text(text)``, atomically."""
    with replaced_when_done(path) as tmp:
        tmp.write_text(text)


def write_image(path: str | os.PathLike, bgr) -> None:
    """``cv2.imwrite(path, bgr)``, atomically, and with the cause of a failure: OpenCV only returns
    False, so the image is encoded in memory and the bytes are written by Python (a full disk
    or a read-only place raises ``StorageError`` naming ``path``)."""
    path = pathlib.Path(path)
    ok, encoded = cv2.imencode(path.suffix, bgr)
    if not ok:
        raise ValueError(f"OpenCV cannot encode an image of shape {bgr.shape} as {path.suffix}")
    with replaced_when_done(path) as tmp:
        tmp.write_bytes(encoded.tobytes())


# ----------------------------------------------------------------------------------------------
# Writes that fail for reasons of the place, in words
# ----------------------------------------------------------------------------------------------
def is_storage_error(error: BaseException) -> bool:
    """An OSError of a full disk or quota, a read-only file system or missing permissions."""
    return isinstance(error, OSError) and error.errno in STORAGE_ERRNOS


def reason_and_advice(code: int | None) -> tuple[str, str]:
    """``(what happened, what to do)`` in words for an errno of ``STORAGE_ERRNOS``."""
    if code in _FULL:
        return "no space left on the device", "free space there or pass a folder on another disk"
    if code in _READ_ONLY:
        return "a read-only file system", "pass a folder on a writable disk"
    return "permission denied", "fix its permissions or pass a folder you can write to"


def storage_error(path: str | os.PathLike, error: OSError, after: str = "") -> errors.StorageError:
    """``StorageError("cannot write PATH: REASON; ADVICE[; after]")`` for ``error``."""
    reason, advice = reason_and_advice(error.errno)
    tail = f"; {after}" if after else ""
    return errors.StorageError(f"cannot write {path}: {reason}; {advice}{tail}", error.errno)


@contextlib.contextmanager
def storage_errors(path: str | os.PathLike | None = None, after: str = "") -> Iterator[None]:
    """Turns a full disk, read-only place or (when ``path`` is given: the block writes it) missing
    permission inside the block into one ``StorageError`` naming ``path`` (default: the file the
    OSError names); other errors pass. Without ``path`` a permission error passes as it is: the
    block may have been reading (PermissionError already prints as one line naming the file)."""
    try:
        yield
    except errors.UserError:
        raise
    except OSError as error:
        if not is_storage_error(error) or (path is None and error.errno in _FORBIDDEN):
            raise
        where = path if path is not None else (error.filename or "a file")
        raise storage_error(where, error, after) from error


# ----------------------------------------------------------------------------------------------
# Checks at start-up
# ----------------------------------------------------------------------------------------------
def check_run_folder(path: str | os.PathLike, flag: str) -> None:
    """Raises a UserError when ``path`` cannot be a run folder: it is empty, it or one of its
    parents is a link to nothing, or it (or the nearest of its parents that exists) is a file."""
    if not str(path).strip():
        raise errors.UsageError(
            f"{flag} is empty; pass a folder (it is created when missing): an empty path would "
            f"write into the current directory"
        )
    path = pathlib.Path(path)
    for candidate in (path, *path.parents):
        if candidate.is_symlink() and not candidate.exists():
            raise errors.UsageError(
                f"{flag} {path}: {candidate} is a link to {os.readlink(candidate)}, which does "
                f"not exist; create its target or pass another folder"
            )
        if candidate.exists():
            if not candidate.is_dir():
                raise errors.UsageError(
                    f"{flag} {path}: {candidate} is a file, not a folder; pass a folder "
                    f"(it is created when missing)"
                )
            return


def _is_step_folder(folder: pathlib.Path) -> bool:
    """An orbax step folder (``<n>/`` holding orbax's metadata or a ``state`` item)."""
    return (
        folder.name.isdigit()
        and folder.is_dir()
        and ((folder / "_CHECKPOINT_METADATA").exists() or (folder / "state").is_dir())
    )


def _is_run_folder(folder: pathlib.Path) -> bool:
    return (folder / "config.json").is_file() or (folder / "metrics.jsonl").is_file()


def check_own_run_folder(path: str | os.PathLike, flag: str = "--workdir") -> None:
    """Raises a UsageError when ``path`` (a folder a run writes into) is, or is inside, the
    checkpoint folder of a run, or when its ``checkpoints`` is not a folder: checkpoints and a run's
    files in one folder would be read as each other."""
    path = pathlib.Path(path).absolute()
    checkpoints = path / "checkpoints"
    if (checkpoints.exists() or checkpoints.is_symlink()) and not checkpoints.is_dir():
        raise errors.UsageError(
            f"{flag} {path}: its {checkpoints} is a file, not a folder, and a run keeps its "
            f"checkpoints there; move that file away or pass another {flag}"
        )
    for folder in (path, *path.parents):
        where = "is" if folder == path else f"is inside {folder},"
        if folder.name == "checkpoints" and _is_run_folder(folder.parent):
            raise errors.UsageError(
                f"{flag} {path} {where} the checkpoint folder of the run {folder.parent}; pass a "
                f"folder of its own (e.g. one beside {folder.parent})"
            )
        if _is_step_folder(folder):
            raise errors.UsageError(
                f"{flag} {path} {where} a checkpoint step folder; pass a folder of its own"
            )
    if path.is_dir() and any(_is_step_folder(child) for child in path.iterdir()):
        raise errors.UsageError(
            f"{flag} {path} holds checkpoint step folders: it is a checkpoint folder, not a run "
            f"folder; pass the run folder above it, or a folder of its own"
        )


def nearest_existing_folder(path: str | os.PathLike) -> pathlib.Path:
    """``path`` when it is a folder, else the nearest of its parents that exists."""
    path = pathlib.Path(path).absolute()
    for candidate in (path, *path.parents):
        if candidate.is_dir():
            return candidate
    return pathlib.Path(path.anchor or "/")


def check_writable(path: str | os.PathLike, flag: str, *, is_file: bool = False) -> None:
    """Raises a StorageError naming ``flag`` and ``path`` when the folder ``path`` (``is_file``:
    the folder of the file ``path``; while it does not exist, the nearest parent it would be
    created in) cannot take a new file: read-only, full, or without write permission. A byte is
    written, so a full disk is seen too (permission bits alone would not show a read-only mount,
    and the superuser ignores them)."""
    folder = nearest_existing_folder(pathlib.Path(path).absolute().parent if is_file else path)
    try:
        handle, probe = tempfile.mkstemp(prefix=".fmdepth-write-check-", dir=folder)
    except OSError as error:
        if not is_storage_error(error):
            raise
        raise _not_writable(path, folder, flag, error) from error
    try:
        try:
            os.write(handle, b"\0")
            os.fsync(handle)
        finally:
            os.close(handle)
    except OSError as error:
        if not is_storage_error(error):
            raise
        raise _not_writable(path, folder, flag, error) from error
    finally:
        with contextlib.suppress(OSError):
            os.unlink(probe)


def _not_writable(
    path: str | os.PathLike, folder: pathlib.Path, flag: str, error: OSError
) -> errors.StorageError:
    reason, advice = reason_and_advice(error.errno)
    where = "it" if pathlib.Path(path).absolute() == folder else folder
    return errors.StorageError(
        f"{flag} {path}: cannot write in {where} ({reason}); {advice}", error.errno
    )
