"""Test set-up shared by every test module.

Eight fake CPU devices are requested before jax is imported anywhere, so that the sharding tests
can build a ('data',) mesh in-process; single-device code is unaffected (it runs on device 0).
"""

import os
import pathlib

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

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
