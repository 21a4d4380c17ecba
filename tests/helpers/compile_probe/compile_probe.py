"""Counts this process's XLA compilations and their seconds, for ``bench/suite_time.py``.

Active only where ``FMDEPTH_COMPILE_REPORT`` names a folder. The listeners are registered the moment
jax is first imported (an import hook, so that nothing imports jax earlier than the program would:
several programs set XLA / JAX variables before their first ``import jax``). The pytest processes
write one line per test (``tests/conftest.py``); any other process, e.g. a ``train.py`` a test
starts, writes its totals at exit, tagged with the test that started it (``FMDEPTH_COMPILE_TEST``,
set by the test process and inherited through the environment).
"""

from __future__ import annotations

import atexit
import importlib.abc
import importlib.util
import json
import os
import sys
import threading

REPORT_ENV = "FMDEPTH_COMPILE_REPORT"
TEST_ENV = "FMDEPTH_COMPILE_TEST"

# Seconds: backend compile (fresh XLA compiles and persistent-cache loads together, as jax times
# them), of which cache loads; tracing; lowering to MLIR. Counts: compile requests that consulted
# the persistent cache, its hits.
_EVENTS = {
    "/jax/core/compile/backend_compile_duration": "backend_seconds",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_seconds",
    "/jax/core/compile/jaxpr_trace_duration": "trace_seconds",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_seconds",
}
_COUNTS = {
    "/jax/core/compile/backend_compile_duration": "compiles",
    "/jax/compilation_cache/compile_requests_use_cache": "cache_requests",
    "/jax/compilation_cache/cache_hits": "cache_hits",
}
_totals: dict[str, float] = {}
# The same seconds and compile counts per jitted function name (eager operations go by their
# primitive's name), over the whole process: which programs the suite compiles, and how often.
_functions: dict[str, dict[str, float]] = {}
_lock = threading.Lock()
_installed = False
_functions_exit_registered = False


def _plain_name(fun_name) -> str:
    """jax names a function ``f`` in its trace events and ``jit(f)`` in its compile events."""
    name = str(fun_name)
    return name[4:-1] if name.startswith("jit(") and name.endswith(")") else name


def _add(key: str, value: float, fun_name=None) -> None:
    """Adds to the process's totals and, for an event that names its function, to that one's."""
    with _lock:
        _totals[key] = _totals.get(key, 0.0) + value
        if fun_name is not None:
            counts = _functions.setdefault(_plain_name(fun_name), {})
            counts[key] = counts.get(key, 0.0) + value


def _on_duration(event: str, duration: float, fun_name: str | None = None, **_) -> None:
    if event in _EVENTS:
        _add(_EVENTS[event], duration, fun_name)
    if event in _COUNTS:
        _add(_COUNTS[event], 1, fun_name)


def _on_event(event: str, **_) -> None:
    if event in _COUNTS:
        _add(_COUNTS[event], 1)


def snapshot() -> dict[str, float]:
    """The running totals of this process (seconds and counts; see ``_EVENTS`` / ``_COUNTS``)."""
    with _lock:
        return dict(_totals)


def _register() -> None:
    global _installed
    if _installed:
        return
    import jax.monitoring  # jax is imported by now: this is called right after its import

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)
    _installed = True


class _RegisterAfterJaxImport(importlib.abc.MetaPathFinder):
    """Finds jax as the other finders do, and registers the listeners once its module has run."""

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
            _register()

        spec.loader.exec_module = exec_module
        return spec


def install() -> bool:
    """Starts counting in this process if ``FMDEPTH_COMPILE_REPORT`` is set; True if it is."""
    if not os.environ.get(REPORT_ENV):
        return False
    if "jax" in sys.modules:
        _register()
    elif not any(isinstance(f, _RegisterAfterJaxImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterJaxImport())
    write_functions_at_exit()
    return True


def _report_file(file_name: str, mode: str):
    folder = os.environ[REPORT_ENV]
    os.makedirs(folder, exist_ok=True)
    return open(os.path.join(folder, file_name), mode, encoding="utf-8")


def write_line(file_name: str, record: dict) -> None:
    """Appends one JSON line to ``$FMDEPTH_COMPILE_REPORT/file_name``."""
    with _report_file(file_name, "a") as f:
        f.write(json.dumps(record) + "\n")


def functions() -> dict[str, dict[str, float]]:
    """Per function name: this process's compile seconds and counts (keys as in ``snapshot``)."""
    with _lock:
        return {name: dict(counts) for name, counts in _functions.items()}


def write_functions() -> None:
    """This process's per-function totals (``functions``), in ``functions-PID.json`` (rewritten)."""
    if _functions:
        with _report_file(f"functions-{os.getpid()}.json", "w") as f:
            json.dump({"argv": sys.argv[:2], "functions": functions()}, f)


def write_functions_at_exit() -> None:
    """``write_functions`` when the process exits. (pytest-xdist's workers end without running
    exit handlers: tests/conftest.py writes theirs when the session finishes.)"""
    global _functions_exit_registered
    if not _functions_exit_registered:
        _functions_exit_registered = True
        atexit.register(write_functions)


def write_totals_at_exit() -> None:
    """For a process a test started: its totals, tagged with that test, when it exits."""

    def write():
        if (
            "_pytest" in sys.modules
        ):  # a pytest process: tests/conftest.py writes its lines per test
            return
        totals = snapshot()
        if totals:
            write_line(
                f"child-{os.getpid()}.jsonl",
                {"test": os.environ.get(TEST_ENV, ""), "argv": sys.argv[:2], **totals},
            )

    atexit.register(write)
