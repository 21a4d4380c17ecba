"""Writing files so that a crash leaves the old content or the new one, never a part of it; and
the check that a run folder can be one."""

from __future__ import annotations

import contextlib
import os
import pathlib
from collections.abc import Iterator


@contextlib.contextmanager
def replaced_when_done(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yields a temporary path beside ``path``; when the block ends without an error, the
    temporary file is renamed over ``path`` (atomic on POSIX), otherwise it is removed.

    The temporary name keeps the suffix (``.x.tmp.npy``), so writers that pick a format by the
    suffix (OpenCV, numpy) still do.
    """
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """``path.write_text(text)``, atomically."""
    with replaced_when_done(path) as tmp:
        tmp.write_text(text)


def check_run_folder(path: str | os.PathLike, flag: str) -> None:
    """Raises a UserError when ``path`` cannot be a run folder: it, or the nearest of its parents
    that exists, is a file."""
    from fmdepth_jax.runtime.errors import UserError

    path = pathlib.Path(path)
    for candidate in (path, *path.parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise UserError(
                    f"{flag} {path}: {candidate} is a file, not a folder; pass a folder "
                    f"(it is created when missing)"
                )
            return
