"""Test set-up shared by every test module.

Eight fake CPU devices are requested before jax is imported anywhere, so that the sharding tests
can build a ('data',) mesh in-process; single-device code is unaffected (it runs on device 0).
"""

import os
import pathlib

import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Several tests compile the same programs (e.g. train() run twice for the resume test, and the
# subprocesses of the multi-process tests): a persistent compilation cache shared by the whole
# session (and its subprocesses, which inherit the environment) compiles each of them once.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "fmdepth_jax_test_jit_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import pytest  # noqa: E402

SHARED_DATA = pathlib.Path(
    os.environ.get("FMDEPTH_SHARED_DATA", pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
).resolve()


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The folder of real KITTI samples (see ../shared/data/PROVENANCE.md); skips when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real-data folder {SHARED_DATA} is absent (set FMDEPTH_SHARED_DATA to point at it)")
    return SHARED_DATA


# Test files that take minutes, longest first (measured with --durations on the 2-core machine). The
# suite runs in two processes, a file in each at a time (pyproject's addopts: -n 2 --dist loadfile
# --no-loadscope-reorder), in this order: the workers begin with the long files, so that none of
# them is left running alone at the end while the other worker idles.
LONG_FILES_FIRST = ("test_training.py", "test_refine.py", "test_parallel.py", "test_overfit_real.py",
                    # after test_training, whose tiny programs its train.py runs then load from the cache
                    "test_failure_paths.py",
                    "test_predict.py", "test_video.py", "test_export.py", "test_recipe.py",
                    "test_notebooks.py", "test_weights.py", "test_convert.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
