"""Runs one train step of the tiny synthetic config on a fixed global batch of 4 and saves params.

    python one_step_worker.py OUT.npz NUM_PROCESSES PROCESS_ID PORT LOCAL_DEVICES

With NUM_PROCESSES > 1 the processes join through jax.distributed on localhost (CPU collectives
over gloo); each feeds only its own rows of the global batch.
"""

import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # tests/, for suite_env
from suite_env import LOOP_EMITTERS  # noqa: E402 (standard library only: before jax)

out, num_processes, process_id, port, local_devices = (
    sys.argv[1],
    int(sys.argv[2]),
    int(sys.argv[3]),
    int(sys.argv[4]),
    int(sys.argv[5]),
)
# LLVM's optimisation off and XLA:CPU's older loop emitters: each process compiles the step for one
# execution, and so the tiny step's compile takes 11 s of CPU time instead of 26 s at level 0 alone
# and 31 s with the suite's flags (every process compiles, so this is most of the test's time).
os.environ["XLA_FLAGS"] = (
    f"--xla_force_host_platform_device_count={local_devices} "
    f"--xla_backend_optimization_level=0 {LOOP_EMITTERS}"
)
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from fmdepth_jax import config_base, system  # noqa: E402
from fmdepth_jax.runtime import parallel  # noqa: E402
from fmdepth_jax.train import training  # noqa: E402

if num_processes > 1:
    # On a loaded 2-core machine a long compile can starve the heartbeat threads past the default
    # 100 s, which the coordination service takes for a crashed task; the shutdown barrier likewise
    # waits for the slower process.
    parallel.maybe_initialize_distributed(
        True,
        coordinator_address=f"localhost:{port}",
        num_processes=num_processes,
        process_id=process_id,
        heartbeat_timeout_seconds=1200,
        shutdown_timeout_seconds=1200,
    )

config_file = pathlib.Path(__file__).resolve().parents[2] / "configs" / "synthetic.py"
config = config_base.load_config(f"{config_file}:tiny")

from fmdepth_jax.data import make_source, pipeline  # noqa: E402

nets = system.build_networks(config)
d = config.data
dataset = pipeline.make_dataset(
    make_source(d, "train"), pipeline.PipelineOptions.from_data(d, batch_size=4, seed=0)
)
global_batch = system.model_inputs(next(iter(dataset)), nets)
rows = 4 // jax.process_count()
local = {
    k: v[jax.process_index() * rows : (jax.process_index() + 1) * rows]
    for k, v in global_batch.items()
}

mesh = parallel.make_data_mesh()
rng = jax.random.PRNGKey(0)
params, stats = training.initial_variables(config, nets)  # jitted, as train() does (seed 0)
tx, schedule = training.make_optimizer(config, 32, params)
state = jax.device_put(training.create_state(params, stats, tx, rng), parallel.replicated(mesh))
step = training.jit_train_step(training.make_train_step(nets, tx, schedule), mesh)
new_state, metrics = step(state, parallel.to_global(local, mesh))
flat = jax.tree_util.tree_flatten_with_path(jax.device_get(new_state["params"]))[0]
if jax.process_index() == 0:
    np.savez(
        out,
        **{jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat},
        __loss=np.asarray(metrics["total"]),
        __lr=np.asarray(metrics["lr"]),
        __grad_norm=np.asarray(metrics["grad_norm"]),
        __devices=np.asarray(jax.device_count()),
    )
print(
    f"process {jax.process_index()}/{jax.process_count()}: {jax.device_count()} devices, "
    f"loss {float(metrics['total']):.6f}",
    flush=True,
)
