"""One writer per run folder: the lock that train.py and evaluate.py hold on their ``--workdir``.

The lock is an advisory ``flock`` on ``<workdir>/.fmdepth.lock``, whose text names the holder
(command, process id, host, start time). The kernel drops an ``flock`` when its process ends in
any way, SIGKILL included, so a lock file left behind by a crash locks nothing: the next run
takes it over. Where the file system has no ``flock`` (some network mounts), the process id in
the file is checked instead (a holder on this host that no longer runs is stale).

Within one process the lock is re-entrant (training then its final evaluation), and ``kept``
keeps it across the gap between two holders, so that no other process can slip in between.
Readers (predict.py, export.py, ``init_from``) take no lock: they write nothing into the run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import os
import pathlib
import socket
import sys
import time
from collections.abc import Iterator

from fmdepth_jax.runtime import errors

LOCK_NAME = ".fmdepth.lock"


@dataclasses.dataclass
class _Held:
    fd: int
    path: pathlib.Path
    created: list[pathlib.Path]  # folders the lock created (removed again when left empty)
    count: int = 0


_HELD: dict[str, _Held] = {}
_KEEP: dict[str, int] = {}  # workdir -> how many ``kept`` blocks are open on it


def _key(workdir: pathlib.Path) -> str:
    return os.path.realpath(workdir)


def holder_text(command: str) -> str:
    """What the lock file says of its holder, e.g. ``train.py (process 123 on host, since ...)``."""
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    return f"{command} (process {os.getpid()} on {socket.gethostname()}, since {started})"


def read_holder(path: pathlib.Path) -> str:
    """The holder's line of a lock file, or words saying it could not be read."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "another process (its lock file cannot be read)"
    return text[0][:300] if text else "another process (it is starting)"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _stale_by_pid(path: pathlib.Path) -> bool:
    """Without flock: the file's holder ran on this host and no longer does."""
    line = read_holder(path)
    try:
        pid = int(line.split("(process ", 1)[1].split()[0])
        host = line.split(" on ", 1)[1].split(",")[0]
    except (IndexError, ValueError):
        return False
    return host == socket.gethostname() and not _pid_alive(pid)


def _made_folders(workdir: pathlib.Path) -> list[pathlib.Path]:
    """Creates ``workdir`` and its missing parents; returns those it created, deepest first."""
    missing = []
    for folder in (workdir, *workdir.parents):
        if folder.exists():
            break
        missing.append(folder)
    workdir.mkdir(parents=True, exist_ok=True)
    return missing


def _in_use(workdir: pathlib.Path, path: pathlib.Path, flag: str) -> errors.WorkdirInUse:
    return errors.WorkdirInUse(
        f"{flag} {workdir} is in use by {read_holder(path)}; wait for it to end or pass another "
        f"{flag} (a lock left by a process that has ended is taken over by itself; "
        f"the lock file is {path})"
    )


def _acquire(workdir: pathlib.Path, command: str, flag: str) -> _Held:
    created = _made_folders(workdir)
    path = workdir / LOCK_NAME
    try:
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise _in_use(workdir, path, flag) from None
            except OSError as error:
                if error.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    os.close(fd)
                    raise
                if os.fstat(fd).st_size and not _stale_by_pid(path):
                    os.close(fd)
                    raise _in_use(workdir, path, flag) from None
            # A holder that ended removed the file it had locked: this lock is on a file that no
            # longer has the name, so it locks nothing; take the name's current file instead.
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, (holder_text(command) + "\n").encode())
        return _Held(fd, path, created)
    except BaseException:
        _remove_empty(created)
        raise


def _remove_empty(folders: list[pathlib.Path]) -> None:
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:  # not empty (the run wrote into it), or already gone
            return


def _release(key: str) -> None:
    held = _HELD.pop(key)
    with contextlib.suppress(OSError):
        os.unlink(held.path)  # while still locked: the next holder never sees a half-released file
    os.close(held.fd)
    _remove_empty(held.created)


@contextlib.contextmanager
def held(
    workdir: str | os.PathLike,
    command: str | None = None,
    *,
    flag: str = "--workdir",
    active: bool = True,
) -> Iterator[None]:
    """Holds the lock of ``workdir`` (created when missing) for the block.

    Raises ``errors.WorkdirInUse`` naming the holder at once when another process holds it. The
    folders the lock created are removed again when the block leaves them empty, so a run that
    fails at start-up leaves no trace. ``active=False`` (a process other than 0 of a multi-process
    run) takes no lock.
    """
    if not active:
        yield
        return
    workdir = pathlib.Path(workdir)
    key = _key(workdir)
    if key not in _HELD:
        name = command or pathlib.Path(sys.argv[0]).name or "python"
        _HELD[key] = _acquire(workdir, name, flag)
    _HELD[key].count += 1
    try:
        yield
    finally:
        _HELD[key].count -= 1
        if _HELD[key].count == 0 and not _KEEP.get(key):
            _release(key)


@contextlib.contextmanager
def kept(workdir: str | os.PathLike) -> Iterator[None]:
    """Within the block, a lock of ``workdir`` that this process takes stays held until the block
    ends, even between two ``held`` blocks (training, then the evaluation of its result)."""
    key = _key(pathlib.Path(workdir))
    _KEEP[key] = _KEEP.get(key, 0) + 1
    try:
        yield
    finally:
        _KEEP[key] -= 1
        if not _KEEP[key]:
            del _KEEP[key]
            if key in _HELD and _HELD[key].count == 0:
                _release(key)


def is_held(workdir: str | os.PathLike) -> bool:
    """Whether this process holds the lock of ``workdir``."""
    return _key(pathlib.Path(workdir)) in _HELD
