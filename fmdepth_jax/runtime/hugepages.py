"""Huge pages for large allocations on CPU: glibc's ``glibc.malloc.hugetlb`` tunable, by re-executing.

XLA:CPU allocates a compiled program's temporaries with ``malloc`` at every call and frees them at
the end. glibc serves blocks that large with ``mmap`` and returns them with ``munmap``, so every
train step faults its temporaries in again, 4 KB page by page, and the kernel zeroes each page:
in the paper configuration (2.6 GB of temporaries) about 680,000 minor faults and 2 s of kernel
time per step on the project's 2-core CPU (``bench/train_step.py`` prints both). With the tunable
``glibc.malloc.hugetlb=1`` (glibc 2.35 or later) malloc asks for transparent huge pages on those
blocks: about 11,000 faults and 0.9 s per step, and the step ran 0.47 -> 0.52 of the matmul's
FLOP/s in alternated processes (docs/performance.md).

glibc reads tunables once, when the process starts, so a running script can only get them by
starting again: ``reexec_with_huge_pages()`` replaces the process (``os.execv``: same process id,
same arguments and interpreter options) with one whose ``GLIBC_TUNABLES`` has the tunable added.
The entry scripts (``train.py``, ``evaluate.py``) and the CPU benchmarks call it first thing, before
anything else has run; importing the library never does. It does nothing when the tunable is
already set, when huge pages are unavailable (not Linux, glibc older than 2.35, transparent huge
pages set to ``never``), when the script came from stdin or an interactive prompt, or when
``FMDEPTH_HUGE_PAGES=0`` is in the environment (the switch to measure or run without).
"""

from __future__ import annotations

import os
import re
import signal
import sys

TUNABLE = "glibc.malloc.hugetlb=1"
ENV_SWITCH = "FMDEPTH_HUGE_PAGES"
_ENV_DONE = "FMDEPTH_HUGE_PAGES_REEXECUTED"  # set across the exec: never restart twice
_THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"


def glibc_at_least(version: str, minimum: tuple[int, int] = (2, 35)) -> bool:
    """Whether a ``os.confstr('CS_GNU_LIBC_VERSION')`` string ("glibc 2.36") is ``minimum`` or later."""
    match = re.fullmatch(r"glibc (\d+)\.(\d+).*", version.strip())
    return bool(match) and (int(match.group(1)), int(match.group(2))) >= minimum


def thp_mode(setting: str) -> str | None:
    """The selected mode of the kernel's THP setting ("always [madvise] never" -> "madvise")."""
    match = re.search(r"\[(\w+)\]", setting)
    return match.group(1) if match else None


def active() -> bool:
    """Whether this process was started with the tunable."""
    return TUNABLE in os.environ.get("GLIBC_TUNABLES", "").split(":")


def unavailable_reason() -> str | None:
    """Why huge pages cannot be turned on here, or None when they can."""
    if not sys.platform.startswith("linux"):
        return f"not Linux ({sys.platform})"
    try:
        version = os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (ValueError, OSError):
        version = ""
    if not glibc_at_least(version):
        return f"needs glibc 2.35 or later (this is {version or 'not glibc'})"
    try:
        with open(_THP_SETTING) as f:
            mode = thp_mode(f.read())
    except OSError:
        return f"no transparent huge pages ({_THP_SETTING} unreadable)"
    if mode not in ("always", "madvise"):
        return f"transparent huge pages are '{mode}'"
    return None


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # held across the re-exec


def reexec_with_huge_pages() -> None:
    """Restarts this script with glibc's huge-page tunable, or returns at once (module docstring)."""
    if os.environ.get(_ENV_DONE):
        _deliver_held_signals()
        return
    if os.environ.get(ENV_SWITCH, "") == "0" or active() or unavailable_reason() is not None:
        return
    if sys.argv[0] in ("", "-"):  # interactive or read from stdin: nothing to start again
        return
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    os.environ["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}" if tunables else TUNABLE
    os.environ[_ENV_DONE] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    # A Ctrl-C or SIGTERM that lands during the exec would be lost (the handler that saw it is
    # replaced); blocked, it stays pending across the exec and reaches the new process when
    # ``_deliver_held_signals`` unblocks it there.
    signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        os.execv(sys.executable, [sys.executable] + list(sys.orig_argv[1:]))
    except OSError:
        _deliver_held_signals()
        raise


def _deliver_held_signals() -> None:
    """Unblocks the stop signals held across the exec; a Ctrl-C that waited there ends the run as
    the entry points report one (one line, exit status 130)."""
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    except KeyboardInterrupt:
        print("error: interrupted (Ctrl-C)", file=sys.stderr, flush=True)
        sys.exit(128 + signal.SIGINT)
