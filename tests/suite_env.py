"""The environment of the suite's processes and of the Python processes its tests start."""

from __future__ import annotations

import importlib.util
import os
import pathlib
import types
from typing import NoReturn

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Set to 1 by .ci/run: a test that would skip for want of the real-data folder (../shared/data),
# torch or another package of the extras, or the authors' reference code fails instead, so that a
# CI run that lacks them cannot pass by skipping. tests/conftest.py turns pytest.importorskip's
# skips into failures; the other skips of that kind call ``missing``.
REQUIRE_SHARED = "FMDEPTH_REQUIRE_SHARED"

# LLVM at optimisation level 1 instead of XLA's default 2. Most of the suite's time is XLA compiling
# (bench/suite_time.py: 71 % before this), and level 1 compiled the tiny train step 1.5x faster
# (28 s against 43 s) with the same step time and the same numbers (gradient norm equal to 2e-6
# relative); the default synthetic model's step ran 5 % slower. Level 0 compiles faster still but
# ran the tiny step 4.6x slower, and one of its compilations returned a zero gradient.
# XLA:CPU's older loop emitters instead of its fusion emitters (MLIR-based) cut the tiny train
# step's compile from 45 s to 31 s of CPU time (44.7 / 30.8, one process, cache off) with the same
# step time; the gradient norm moved by 3e-5 relative (another summation order), the loss by 1e-7.
# They pay only at a low LLVM level: at XLA's default level they doubled the compile, which is one
# reason the library keeps XLA's defaults (docs/performance.md, 'Test suite').
# XLA aborts at start-up ("Flag parsing failed") on a flag its jaxlib does not know: should a later
# jaxlib drop one of these, delete it here (tests/helpers/one_step_worker.py imports LOOP_EMITTERS).
LOOP_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
FAST_COMPILE_FLAG = f"--xla_backend_optimization_level=1 {LOOP_EMITTERS}"


def prerequisites_required() -> bool:
    """Whether FMDEPTH_REQUIRE_SHARED asks for missing data, packages or reference code to fail."""
    return os.environ.get(REQUIRE_SHARED, "") not in ("", "0")


def required_message(reason: str, remedy: str) -> str:
    """The one-line failure of a missing prerequisite under FMDEPTH_REQUIRE_SHARED."""
    return f"{REQUIRE_SHARED}=1 and {reason}: {remedy}, or unset {REQUIRE_SHARED} to skip instead"


def missing(reason: str, remedy: str, *, allow_module_level: bool = False) -> NoReturn:
    """Skips the test (or module) for want of data or code that a machine may lack, or fails it when
    FMDEPTH_REQUIRE_SHARED is set. ``reason`` says what is absent, ``remedy`` how to provide it."""
    if prerequisites_required():
        pytest.fail(required_message(reason, remedy), pytrace=False)
    pytest.skip(f"{reason} ({remedy})", allow_module_level=allow_module_level)


def pythonpath_with(folder: str | os.PathLike) -> str:
    """PYTHONPATH with ``folder`` first and this process's entries after it."""
    return os.pathsep.join(filter(None, [str(folder), os.environ.get("PYTHONPATH")]))


def load_script(name: str, path: str | os.PathLike) -> types.ModuleType:
    """A script that is not a package module (train.py, predict.py, bench/...), imported as ``name``."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def subprocess_env(**overrides: str) -> dict[str, str]:
    """This process's environment (the suite's XLA flags and compilation cache, so that a
    subprocess's programs share the cache with the in-process tests: XLA flags are part of its key)
    with the repository first on PYTHONPATH and jax on the CPU, updated with ``overrides``."""
    return {**os.environ, "PYTHONPATH": pythonpath_with(ROOT), "JAX_PLATFORMS": "cpu", **overrides}
