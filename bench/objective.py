"""Benchmark: value_and_grad of the FeatDepth objective with respect to the disparities.

Batch 2 at 192x640 with three sources (two temporal neighbours and the stereo partner, MS mode),
FeatDepth decoder disparities at H/2..H/16 and features phi at H/2 with 64 channels. Prints one
JSON line: shapes, device, compile seconds and the median wall-clock and process-CPU seconds of a
step (the CPU figure stays meaningful when other jobs share the machine).

    python bench/objective.py [--steps 5]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

try:
    import fmdepth_jax  # noqa: F401  (installed package)
except ImportError:  # running from a checkout without installing: use the repository root
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from fmdepth_jax import geometry
from fmdepth_jax.objective import ObjectiveConfig, featdepth_objective
from fmdepth_jax.runtime import compiler

B, H, W, S, C_PHI = 2, 192, 640, 3, 64


def _inputs(seed: int):
    """Random but plausible inputs: images in [0,1], small motions, the nominal stereo baseline."""
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    target = f32(rng.uniform(0, 1, (B, H, W, 3)))
    sources = f32(rng.uniform(0, 1, (B, S, H, W, 3)))
    K = f32(
        np.broadcast_to(geometry.scale_intrinsics(geometry.KITTI_NORMALIZED_K, H, W), (B, 3, 3))
    )
    temporal = [
        geometry.pose_to_matrix(
            f32(rng.normal(0, 0.01, (B, 3))), f32(rng.normal(0, 0.1, (B, 3))), invert=inv
        )
        for inv in (True, False)
    ]
    stereo = geometry.stereo_transform(jnp.array([-1.0, 1.0]), jnp.array([1.0, -1.0]))
    source_T = jnp.stack(temporal + [stereo], axis=1)  # [B,S,4,4]
    disparities = tuple(
        f32(rng.uniform(0.01, 0.2, (B, H // 2 ** (s + 1), W // 2 ** (s + 1), 1))) for s in range(4)
    )
    phi_target = f32(rng.normal(size=(B, H // 2, W // 2, C_PHI)))
    phi_sources = f32(rng.normal(size=(B, S, H // 2, W // 2, C_PHI)))
    return disparities, (target, sources, source_T, K, phi_target, phi_sources)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="timed steps after compilation")
    args = parser.parse_args()

    config = ObjectiveConfig(stereo=True)

    def loss(disparities, rest):
        return featdepth_objective(disparities, *rest, config=config, rng=None)

    step = compiler.jit(jax.value_and_grad(loss, has_aux=True))
    disparities, rest = _inputs(0)

    start = time.perf_counter()
    compiled = step.lower(disparities, rest).compile()
    compile_s = time.perf_counter() - start

    jax.block_until_ready(compiled(disparities, rest))  # warm-up run
    times, cpu_times = [], []
    for i in range(args.steps):
        disparities, rest = _inputs(i + 1)
        jax.block_until_ready((disparities, rest))
        start, start_cpu = time.perf_counter(), time.process_time()
        (value, _), grads = compiled(disparities, rest)
        jax.block_until_ready((value, grads))
        times.append(time.perf_counter() - start)
        # CPU seconds of this process (all threads): comparable across runs on a shared machine.
        cpu_times.append(time.process_time() - start_cpu)

    print(
        json.dumps(
            {
                "bench": "objective_value_and_grad",
                "device": str(jax.devices()[0].platform),
                "batch": B,
                "image": [H, W],
                "sources": S,
                "disparities": [list(d.shape) for d in disparities],
                "phi": [H // 2, W // 2, C_PHI],
                "config": "MS (stereo=True: no auto-masking, no disparity normalisation)",
                "compile_s": round(compile_s, 3),
                "step_s_median": round(statistics.median(times), 4),
                "step_cpu_s_median": round(statistics.median(cpu_times), 4),
                "cpu_count": os.cpu_count(),
                "steps": args.steps,
                "loss": float(value),
            }
        )
    )


if __name__ == "__main__":
    main()
