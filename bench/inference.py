"""Benchmark of depth inference and of the persistent compilation cache; prints one JSON line.

Depth prediction as ``predict.py`` and ``evaluate.py`` run it (``training.predict_depth``: DepthNet
in inference mode, finest disparity upsampled to the input size, converted to depth), jitted, for
the paper's ResNet-50 DepthNet at 192x640 and 320x1024 (random weights: speed does not depend on
them). For each resolution: images/s at the given batch (median of timed calls after a warm-up),
compiled GFLOP per image, and the compile seconds of a fresh process without and with the
persistent compilation cache (``jax_compilation_cache_dir``): the first child process compiles and
fills an empty cache, the second finds it there. Peak RSS of this process is reported too.

    python bench/inference.py [--sizes 192x640,320x1024 --batch 4 --calls 3 --depth_layers 50]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build(height: int, width: int, depth_layers: int):
    """(jitted predict, params, batch_stats, nets) for a DepthNet at height x width."""
    import jax

    from fmdepth_jax import compiler, config_base, training

    config = config_base.base_config()
    config.data.height, config.data.width = height, width
    config.data.pose_height, config.data.pose_width = height, width
    config.model.depth_layers = depth_layers
    nets = training.build_networks(config)
    params, stats = compiler.jit(lambda r: training.init_variables(nets, r, height, width, height, width))(
        jax.random.PRNGKey(0))
    predict = compiler.jit(lambda p, s, x: training.predict_depth(nets, p, s, x))
    return predict, params, stats


def compile_seconds(height: int, width: int, batch: int, depth_layers: int) -> float:
    """Seconds to lower and compile the prediction in this process (the child's job)."""
    import jax
    import jax.numpy as jnp

    predict, params, stats = build(height, width, depth_layers)
    images = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
    start = time.perf_counter()
    predict.lower(params, stats, images).compile()
    return time.perf_counter() - start


def child_compile(height: int, width: int, batch: int, depth_layers: int, cache_dir: str) -> float:
    """Compile seconds in a fresh Python process that uses ``cache_dir`` as its persistent cache."""
    code = (
        "import sys, jax; sys.path.insert(0, %r);"
        "jax.config.update('jax_compilation_cache_dir', %r);"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0);"
        "jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0);"
        "sys.path.insert(0, %r); import inference;"
        "print('COMPILE_S', inference.compile_seconds(%d, %d, %d, %d))"
        % (str(ROOT), cache_dir, str(ROOT / "bench"), height, width, batch, depth_layers)
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    lines = [l for l in out.stdout.splitlines() if l.startswith("COMPILE_S")]
    if out.returncode or not lines:
        raise RuntimeError(f"compile child failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    return float(lines[-1].split()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="192x640,320x1024")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--calls", type=int, default=3, help="timed calls after the warm-up")
    parser.add_argument("--depth_layers", type=int, default=50)
    parser.add_argument("--no_cache_test", action="store_true", help="skip the compile-cache children")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    result = {"bench": "inference", "device": jax.devices()[0].platform, "batch": args.batch,
              "depth_layers": args.depth_layers, "dtype": "float32"}
    for size in args.sizes.split(","):
        height, width = (int(v) for v in size.lower().split("x"))
        predict, params, stats = build(height, width, args.depth_layers)
        images = jnp.asarray(np.random.default_rng(0).uniform(size=(args.batch, height, width, 3)),
                             jnp.float32)
        start = time.perf_counter()
        compiled = predict.lower(params, stats, images).compile()
        in_process_compile = time.perf_counter() - start
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        jax.block_until_ready(compiled(params, stats, images))
        times = []
        for _ in range(args.calls):
            start = time.perf_counter()
            jax.block_until_ready(compiled(params, stats, images))
            times.append(time.perf_counter() - start)
        step = statistics.median(times)
        row = {"images_per_s": round(args.batch / step, 3), "seconds_per_call": round(step, 3),
               "gflop_per_image": round(float(cost.get("flops", float("nan"))) / args.batch / 1e9, 2),
               "compile_s_in_process": round(in_process_compile, 2)}
        if not args.no_cache_test:
            with tempfile.TemporaryDirectory() as cache_dir:
                row["compile_s_fresh_process_empty_cache"] = round(
                    child_compile(height, width, args.batch, args.depth_layers, cache_dir), 2)
                row["compile_s_fresh_process_warm_cache"] = round(
                    child_compile(height, width, args.batch, args.depth_layers, cache_dir), 2)
        result[f"{height}x{width}"] = row
        print(f"[inference] {height}x{width}: {row}", file=sys.stderr, flush=True)
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
