"""What the entry points say while XLA compiles, and how they stop when interrupted during it.

XLA compiles in C++ and holds the main thread for minutes on a small CPU (the tiny config's train
step: 2-3 minutes on 2 cores), silently, and a Python signal handler runs only once it returns.
``install()`` (called by ``fmdepth_jax.runtime.cli.run``) listens to jax's compile events
(``jax.monitoring``) so that:

- a line ``compiling NAME ...`` is printed before every compilation that takes a while (one that is
  still running after ``ANNOUNCE_AFTER_S``), and ``compiled NAME in N s`` or ``loaded NAME from the
  compilation cache in N s`` after it; ``announce(label)`` does the same at once around a compile
  that the caller knows to be long (the train step);
- Ctrl-C (SIGINT) or SIGTERM during a compilation ends the process within a fraction of a second
  (``os._exit``) with one ``error:`` line and the status a shell expects (130 / 143). The entry
  points compile before they write anything, so the run folder is then as it was (or holds the
  complete checkpoints of an earlier run); at any other moment the signal reaches Python's
  handlers as usual.

The events are jax's: a scalar ``BACKEND_COMPILE_EVENT`` when a backend compile (or a load from
the persistent cache) starts, a duration of the same name when it ends, and ``CACHE_HIT_EVENT``
in between for a program loaded from the cache.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator

from fmdepth_jax.runtime import compile_cache

BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
#: A compilation still running after this many seconds gets its ``compiling ...`` line.
ANNOUNCE_AFTER_S = 1.0
#: A signal during a compilation that has run this long ends the process at once.
HELD_AFTER_S = 0.3

# The library's jitted functions by their Python names, as a user would call them.
LABELS = {
    "train_step": "the train step",
    "eval_step": "the validation step",
    "init": "the networks' initialisation",
    "picture": "the TensorBoard picture",
    "predict_depth": "the depth network",
}


class _Compile:
    """One backend compile in progress (or a load from the persistent cache)."""

    __slots__ = ("name", "start", "thread", "announced", "hit", "block")

    def __init__(self, name: str, block: _Block | None):
        self.name, self.start, self.thread = name, time.monotonic(), threading.get_ident()
        self.announced, self.hit, self.block = False, False, block


class _Block:
    """An ``announce`` block: its compiles are reported once, by the block."""

    def __init__(self, label: str):
        self.label, self.compiled, self.loaded = label, 0, 0


_lock = threading.Condition()
_open: list[_Compile] = []
_blocks: list[_Block] = []
_installed = False
_out = sys.stdout


def label_of(fun_name: str) -> str:
    """``jit(train_step)`` -> ``the train step``; unknown functions keep their name."""
    name = str(fun_name)
    if name.startswith("jit(") and name.endswith(")"):
        name = name[4:-1]
    return LABELS.get(name, name)


def _say(line: str) -> None:
    print(line, file=_out, flush=True)


def _cache_note() -> str:
    if compile_cache.folder():
        return "once per machine: later runs load it from the compilation cache"
    return f"the compilation cache is off ({compile_cache.ENV_SWITCH}=0): every run compiles it"


def _on_start(event: str, value: float, **kwargs) -> None:
    if event != BACKEND_COMPILE_EVENT:
        return
    with _lock:
        _open.append(_Compile(label_of(kwargs.get("fun_name", "a program")), _current_block()))
        _lock.notify_all()


def _on_duration(event: str, duration: float, **kwargs) -> None:
    if event != BACKEND_COMPILE_EVENT:
        return
    with _lock:
        mine = [c for c in _open if c.thread == threading.get_ident()]
        if not mine:
            return
        done = mine[-1]
        _open.remove(done)
    if done.block is not None:
        if done.hit:
            done.block.loaded += 1
        elif duration >= 0.5:  # eager operations compile in milliseconds
            done.block.compiled += 1
    elif done.announced:
        verb = "loaded {} from the compilation cache" if done.hit else "compiled {}"
        _say(f"{verb.format(done.name)} in {duration:.0f} s")


def _on_event(event: str, **kwargs) -> None:
    if event != CACHE_HIT_EVENT:
        return
    with _lock:
        mine = [c for c in _open if c.thread == threading.get_ident()]
        if mine:
            mine[-1].hit = True


def _current_block() -> _Block | None:
    return (
        _blocks[-1] if _blocks and threading.current_thread() is threading.main_thread() else None
    )


def _announcer() -> None:
    """Prints ``compiling NAME ...`` for each compile that outlives ``ANNOUNCE_AFTER_S``."""
    while True:
        with _lock:
            now = time.monotonic()
            due = [c for c in _open if not c.announced and c.block is None]
            late = [c for c in due if now - c.start >= ANNOUNCE_AFTER_S]
            for c in late:
                c.announced = True
            waiting = [ANNOUNCE_AFTER_S - (now - c.start) for c in due if c not in late]
            if not late:
                _lock.wait(timeout=min(waiting) if waiting else None)
                continue
        for c in late:
            _say(f"compiling {c.name} ... ({_cache_note()})")


def compiling() -> str | None:
    """The name of a compilation in progress (in any thread), or None."""
    current = _oldest()
    if current is None:
        return None
    return current.block.label if current.block else current.name


def _oldest() -> _Compile | None:
    with _lock:
        return _open[0] if _open else None


def _oldest_on_main_thread() -> _Compile | None:
    """The oldest compile that holds the main thread: only such a compile keeps Python's own signal
    handler from running (one on a background thread leaves the main thread free to handle it)."""
    main = threading.main_thread().ident
    with _lock:
        return next((c for c in _open if c.thread == main), None)


@contextlib.contextmanager
def announce(label: str) -> Iterator[None]:
    """Prints ``compiling LABEL ...`` now and how it went at the end of the block (the compiles
    inside it are reported as one). For the compilations a user waits minutes for."""
    _say(f"compiling {label} ... ({_cache_note()})")
    block, start = _Block(label), time.monotonic()
    with _lock:
        _blocks.append(block)
    try:
        yield
    finally:
        with _lock:
            _blocks.remove(block)
    seconds = time.monotonic() - start
    if block.compiled:
        _say(f"compiled {label} in {seconds:.0f} s")
    elif block.loaded:
        _say(f"loaded {label} from the compilation cache in {seconds:.0f} s")
    else:
        _say(f"{label} ready in {seconds:.0f} s")


def compile_ahead(jitted, *args, label: str) -> None:
    """Compiles ``jitted`` for ``args`` (arrays or ``jax.ShapeDtypeStruct``) inside ``announce``, so
    that its first call runs at once. jax keeps the compiled program for that call; a function
    without ``lower`` (``parallel.compile_then_sync`` over several processes) compiles at its call.
    """
    if not hasattr(jitted, "lower"):
        return
    with announce(label):
        jitted.lower(*args).compile()


# ----------------------------------------------------------------------------------------------
# Signals during a compilation
# ----------------------------------------------------------------------------------------------
def _release_run_folder_locks() -> None:
    """The hard exit skips the ``finally`` blocks that release a run folder's lock
    (``fmdepth_jax.runtime.lock``): released here, the folder is left as it was (a folder the lock
    created is removed again)."""
    lock = sys.modules.get("fmdepth_jax.runtime.lock")
    held, release = getattr(lock, "_HELD", None), getattr(lock, "_release", None)
    for key in list(held or ()):
        with contextlib.suppress(Exception):  # exiting regardless: a lock file left locks nothing
            release(key)


def _exit_during_compile(signum: int, name: str) -> None:
    sys.stdout.flush()
    _release_run_folder_locks()
    if signum == signal.SIGINT:
        line = (
            f"error: interrupted (Ctrl-C) while compiling {name}; nothing of this command was "
            "written (a training run resumes from its last checkpoint when it is run again)"
        )
    else:
        line = f"stopped by {signal.Signals(signum).name} while compiling {name}; run the same command to go on"
    try:
        os.write(2, (line + "\n").encode())
    finally:
        os._exit(128 + signum)


def _signal_reader(sock: socket.socket) -> None:
    """Wakes on each signal Python catches (``signal.set_wakeup_fd``); ends the process when the
    main thread is held by a compilation, else leaves the signal to Python's handler."""
    while True:
        try:
            data = sock.recv(64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            if signum in (signal.SIGINT, signal.SIGTERM):
                _exit_if_held(signum)


def _exit_if_held(signum: int) -> None:
    """Exits when the compile open at the signal (if any) runs on for ``HELD_AFTER_S``: eager
    operations compile in milliseconds, and after one Python's handler runs as usual (a training
    run saves its checkpoint)."""
    current = _oldest_on_main_thread()
    while current is not None:
        if time.monotonic() - current.start >= HELD_AFTER_S:
            _exit_during_compile(signum, current.block.label if current.block else current.name)
        time.sleep(0.05)
        with _lock:
            if current not in _open:
                return


def _watch_signals() -> None:
    if threading.current_thread() is not threading.main_thread():
        return
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    # Kept referenced: a collected socket would close the fd Python writes to.
    _watch_signals.sockets = (reader, writer)
    threading.Thread(target=_signal_reader, args=(reader,), name="signals", daemon=True).start()


def install(out=None) -> None:
    """Starts the compile lines and the signal watch in this process (once; module docstring)."""
    global _installed, _out
    if out is not None:
        _out = out
    if _installed:
        return
    import jax.monitoring  # imported here: install runs once jax has loaded, never loads it

    jax.monitoring.register_scalar_listener(_on_start)
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)
    threading.Thread(target=_announcer, name="compile-lines", daemon=True).start()
    _watch_signals()
    _installed = True


class _InstallAfterJaxImport(importlib.abc.MetaPathFinder):
    """Finds jax as the other finders do, and calls ``install`` once its module has run."""

    def find_spec(self, name, path, target=None):
        if name != "jax":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("jax")
        if spec is None or spec.loader is None:
            return spec
        run_module = spec.loader.exec_module

        def exec_module(module):
            run_module(module)
            install()

        spec.loader.exec_module = exec_module
        return spec


def install_when_jax_loads() -> None:
    """``install()`` now if jax is imported, else right after its import: a command that fails
    before it needs jax does not wait for jax to load."""
    if "jax" in sys.modules:
        install()
    elif not any(isinstance(f, _InstallAfterJaxImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _InstallAfterJaxImport())
