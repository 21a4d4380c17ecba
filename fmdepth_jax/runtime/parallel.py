"""Mesh, shardings and multi-host start-up: the one way this project runs in parallel.

Data parallelism only: the global batch is split along its leading axis over a ``('data',)`` mesh
of every device of every process, and the training state is replicated. ``jax.jit`` with
``NamedSharding`` does the rest (XLA inserts the gradient all-reduce, and BatchNorm statistics are
reduced over the global batch because they are plain means over the leading axis).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from absl import logging
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from fmdepth_jax.runtime import errors

DATA_AXIS = "data"

# Environment variables that mean "this process is one of several launched by a cluster manager".
_CLUSTER_ENV_VARS = (
    "JAX_COORDINATOR_ADDRESS",
    "SLURM_NTASKS",
    "OMPI_COMM_WORLD_SIZE",
    "TPU_WORKER_ID",
)


def maybe_initialize_distributed(enabled: bool | None = None, **kwargs: Any) -> bool:
    """Calls ``jax.distributed.initialize`` when asked to or when a cluster launched this process.

    Args:
      enabled: True forces initialisation, False forbids it, None decides from the environment
        (any of JAX_COORDINATOR_ADDRESS, SLURM_NTASKS, OMPI_COMM_WORLD_SIZE, TPU_WORKER_ID set).
      **kwargs: passed to ``jax.distributed.initialize`` (coordinator_address, num_processes,
        process_id, local_device_ids) for launches that the auto-detection cannot see.
    Returns:
      Whether ``jax.distributed`` was initialised by this call.
    """
    if enabled is None:
        enabled = any(os.environ.get(name) for name in _CLUSTER_ENV_VARS)
    if not enabled:
        return False
    if (
        jax.config.jax_platforms in (None, "", "cpu")
        or os.environ.get("JAX_PLATFORMS", "") == "cpu"
    ):
        # CPU processes exchange gradients through gloo; without it a cross-process all-reduce fails.
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    logging.info(
        "jax.distributed: process %d of %d, %d local / %d global devices",
        jax.process_index(),
        jax.process_count(),
        jax.local_device_count(),
        jax.device_count(),
    )
    return True


def make_data_mesh(devices: list[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D ``('data',)`` mesh over ``devices`` (default: every device of every process).

    The axis type is given explicitly as ``Auto``: XLA then propagates the batch sharding through
    convolutions, resizes and reductions without per-op annotations, which is what a pure data
    parallel model wants.
    """
    devices = list(jax.devices()) if devices is None else list(devices)
    return jax.make_mesh(
        (len(devices),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=devices
    )


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Sharding of the training state: a full copy on every device."""
    return NamedSharding(mesh, P())


def batch_sharded(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Sharding of a batch array: its leading (batch) axis split over the ``data`` axis."""
    return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_size(global_batch_size: int, mesh: jax.sharding.Mesh) -> int:
    """Returns the per-process batch size, or raises if the global batch does not split evenly."""
    num_devices = mesh.devices.size
    if global_batch_size % num_devices:
        raise errors.ConfigError(
            f"train.batch_size={global_batch_size} is not divisible by the {num_devices} devices of the "
            f"mesh; choose a multiple of {num_devices} (per-device batch x devices)."
        )
    return global_batch_size // jax.process_count()


def to_global(
    batch: dict[str, np.ndarray], mesh: jax.sharding.Mesh, data_axis: str = DATA_AXIS
) -> dict[str, jax.Array]:
    """This process's batch -> global ``jax.Array``s sharded ``P(data_axis)`` on the leading axis.

    Each process passes the rows it loaded (its process slice); the global batch is their
    concatenation in process order. The local batch must split evenly over this process's devices.
    64-bit leaves (``index``) become 32-bit unless ``jax_enable_x64`` is set, as for any jax array.
    """
    if data_axis not in mesh.axis_names:
        raise ValueError(
            f"mesh axes {mesh.axis_names} have no '{data_axis}' axis; build the mesh with it."
        )
    sharding = NamedSharding(mesh, P(data_axis))
    out = {}
    for key, value in batch.items():
        local = np.asarray(value)
        try:
            out[key] = jax.make_array_from_process_local_data(sharding, local)
        except ValueError as e:
            raise ValueError(
                f"batch key '{key}' of local shape {local.shape} cannot be sharded over mesh axis "
                f"'{data_axis}' of size {mesh.shape[data_axis]} ({jax.process_count()} process(es)); "
                "make the per-process batch size a multiple of this process's devices on that axis."
            ) from e
    return out


def compile_then_sync(jitted: Any, name: str) -> Any:
    """``jitted`` for one process; for several, a callable that compiles ahead of time and then waits
    for every process before the first execution of each new input signature.

    Processes compile the same program independently and may finish tens of seconds apart (a loaded
    host, a slower machine). Without the barrier the first to finish waits inside the program's
    first collective, and CPU collectives (gloo) give up after 30 s, failing a healthy run.
    """
    if jax.process_count() == 1:
        return jitted
    compiled: dict[Any, Any] = {}

    def call(*args):
        key = (
            jax.tree.structure(args),
            tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in jax.tree.leaves(args)),
        )
        if key not in compiled:
            compiled[key] = jitted.lower(*args).compile()
            multihost_utils.sync_global_devices(f"{name} compiled")
        return compiled[key](*args)

    return call
