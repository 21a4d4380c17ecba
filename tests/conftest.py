"""Test set-up shared by every test module.

Eight fake CPU devices are requested before jax is imported anywhere, so that the sharding tests
can build a ('data',) mesh in-process; single-device code is unaffected (it runs on device 0). XLA
compiles at LLVM optimisation level 1 (``suite_env.FAST_COMPILE_FLAG``: why, and what it costs).
"""

import os
import pathlib
import tempfile

# tests/ is on sys.path, as for every test module.
from suite_env import (
    FAST_COMPILE_FLAG,
    missing,
    prerequisites_required,
    pythonpath_with,
    required_message,
)

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count=8 {FAST_COMPILE_FLAG}")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Several tests compile the same programs (e.g. train() run twice for the resume test, and the
# subprocesses of the multi-process tests): a persistent compilation cache shared by the whole
# session (and its subprocesses, which inherit the environment) compiles each of them once.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "fmdepth_jax_test_jit_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import pytest  # noqa: E402

# bench/suite_time.py sets FMDEPTH_COMPILE_REPORT: then every test's XLA compilations are counted,
# in this process and in the processes it starts (the probe's sitecustomize, through PYTHONPATH).
_PROBE_DIR = pathlib.Path(__file__).resolve().parent / "helpers" / "compile_probe"
if os.environ.get("FMDEPTH_COMPILE_REPORT"):
    import sys

    sys.path.insert(0, str(_PROBE_DIR))
    import compile_probe  # noqa: E402

    compile_probe.install()
    os.environ["PYTHONPATH"] = pythonpath_with(_PROBE_DIR)
else:
    compile_probe = None

SHARED_DATA = pathlib.Path(
    os.environ.get(
        "FMDEPTH_SHARED_DATA",
        pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data",
    )
).resolve()


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The folder of real KITTI samples (FMDEPTH_SHARED_DATA); skips when absent, fails under
    FMDEPTH_REQUIRE_SHARED=1."""
    if not SHARED_DATA.is_dir():
        missing(
            f"the real-data folder {SHARED_DATA} is absent",
            "set FMDEPTH_SHARED_DATA to the folder of real KITTI samples",
        )
    return SHARED_DATA


# pytest.importorskip's reason, as its skip reports carry it (tests and module-level calls alike).
_IMPORT_SKIP = "Skipped: could not import "
_EXTRAS_REMEDY = "install the extras as .ci/run does (pip install -e '.[test,parity,export]')"


def _fail_if_required(report) -> None:
    """Under FMDEPTH_REQUIRE_SHARED=1, an importorskip skip (torch, onnx, ... absent) becomes a
    failure with a one-line message; the other skips (a CPU-only check on a GPU, ...) stay skips."""
    if not (report.skipped and prerequisites_required()) or hasattr(report, "wasxfail"):
        return
    if not isinstance(report.longrepr, tuple) or not report.longrepr[2].startswith(_IMPORT_SKIP):
        return
    reason = report.longrepr[2].removeprefix("Skipped: ")
    report.outcome = "failed"
    report.longrepr = required_message(reason, _EXTRAS_REMEDY)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_if_required(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_if_required(outcome.get_result())


# Test files that take minutes, longest first (the test seconds of each, from bench/suite_time.py on
# a fresh clone). The suite runs in two processes, a file in each at a time (pyproject's
# addopts: -n 2 --dist loadfile --no-loadscope-reorder), in this order: the workers begin with the
# long files, so that none of them is left running alone at the end while the other worker idles.
# test_failure_paths.py comes after test_training.py on the same worker, so that the tiny programs
# its train.py runs load from the cache instead of being compiled beside test_training's set-up.
LONG_FILES_FIRST = (
    "test_training.py",  # 455 s
    "test_refine.py",  # 438
    "test_failure_paths.py",  # 326
    "test_reliability.py",  # about 380 on a loaded 2-core CPU; after failure_paths for its cache
    "test_parallel.py",  # 149
    "test_video.py",
    "test_reference_parity.py",
    "test_convert.py",  # 128, 121, 85
    "test_export.py",
    "test_protocols.py",
    "test_weights.py",  # 77, 75, 68
    "test_fidelity_switches.py",
    "test_notebooks.py",
    "test_predict.py",  # 66, 55, 54
    "test_overfit_real.py",
    "test_recipe.py",
    "test_objective.py",
    "test_models.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
    items.sort(
        key=lambda item: rank.get(item.path.name, len(rank))
    )  # stable: the rest keep their order


if compile_probe is not None:
    _phase_seconds: dict[str, float] = {}

    def pytest_runtest_logreport(report):
        _phase_seconds[report.nodeid] = _phase_seconds.get(report.nodeid, 0.0) + report.duration

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        os.environ[compile_probe.TEST_ENV] = item.nodeid
        before = compile_probe.snapshot()
        yield
        after = compile_probe.snapshot()
        delta = {k: after[k] - before.get(k, 0.0) for k in after}
        compile_probe.write_line(
            f"worker-{os.getpid()}.jsonl",
            {"test": item.nodeid, "seconds": _phase_seconds.pop(item.nodeid, 0.0), **delta},
        )

    def pytest_sessionfinish(session, exitstatus):
        compile_probe.write_functions()
