"""Benchmark of the networks: prints ONE JSON line of timings and compiled FLOPs.

For each net (DepthNet ResNet-50 + FeatDepth decoder, FeatureNet ResNet-50, PoseNet ResNet-18 on
pairs), each dtype and each resolution:
  fwd      eval-mode forward (inference): jit(apply(train=False))
  fwd_bwd  train-mode forward + backward: jit(value_and_grad of the mean output w.r.t. params),
           with batch statistics and dropout as in training
and for FeatureNet additionally `phi` (FeatureNet.features: conv1 + bn1 + relu only) beside
`encoder` (the full ResNet-50 encoder), both eval-mode forward.
Each entry has the median and min wall time over `--repeats` runs (after `--warmup` untimed runs),
the compile time, and XLA's FLOP estimate of the compiled program (cost_analysis()['flops']).

  python bench/networks.py                    # 192x640, batch 2, float32 and bfloat16
  python bench/networks.py --large            # also 320x1024
  python bench/networks.py --dtypes=float32 --nets=depth --repeats=5
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmdepth_jax.models import DepthNet, FeatureNet, PoseNet, ResNetEncoder  # noqa: E402
from fmdepth_jax.runtime import compiler  # noqa: E402

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def random_variables(model, x_shape, seed=0):
    """Variables shaped like model.init (drawn with numpy: compiling flax's init costs more than the
    forward pass on CPU, and the values do not matter for timing)."""
    abstract = jax.eval_shape(
        lambda x: model.init(
            {"params": jax.random.key(0), "dropout": jax.random.key(0)}, x, train=False
        ),
        jax.ShapeDtypeStruct(x_shape, jnp.float32),
    )
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            value = rng.normal(0.0, 1.0 / np.sqrt(np.prod(leaf.shape[:-1])), leaf.shape)
        elif name in ("scale", "var"):
            value = np.ones(leaf.shape)
        else:
            value = np.zeros(leaf.shape)
        return jnp.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, abstract)


def flops_of(compiled) -> float | None:
    """XLA's FLOP estimate; cost_analysis() is a dict (a list of one dict in older jax)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float(cost["flops"]) if cost and "flops" in cost else None


def time_compiled(fn, args, repeats: int, warmup: int) -> dict:
    """Compile fn for args, run `warmup` untimed runs, then time `repeats` runs."""
    t0 = time.perf_counter()
    compiled = compiler.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    flops = flops_of(compiled)
    return {
        "ms": round(1e3 * statistics.median(times), 2),
        "min_ms": round(1e3 * min(times), 2),
        "gflops": None if flops is None else round(flops / 1e9, 3),
        "compile_s": round(compile_s, 2),
    }


def mean_of_outputs(out) -> jax.Array:
    """A scalar depending on every output (the 'loss' of the backward benchmark)."""
    return sum(jnp.mean(leaf.astype(jnp.float32)) for leaf in jax.tree_util.tree_leaves(out))


def bench_net(model, x, repeats: int, warmup: int) -> dict:
    v = random_variables(model, x.shape)
    params, rest = v["params"], {k: val for k, val in v.items() if k != "params"}
    key = jax.random.key(1)

    def fwd(v, x):
        return model.apply(v, x, train=False)

    def fwd_bwd(params, rest, x, key):
        def loss(p):
            out, upd = model.apply(
                {"params": p, **rest}, x, train=True, rngs={"dropout": key}, mutable=["batch_stats"]
            )
            return mean_of_outputs(out), upd

        return jax.value_and_grad(loss, has_aux=True)(params)

    return {
        "fwd": time_compiled(fwd, (v, x), repeats, warmup),
        "fwd_bwd": time_compiled(fwd_bwd, (params, rest, x, key), repeats, warmup),
    }


def bench_phi(dtype, x, repeats: int, warmup: int) -> dict:
    model = FeatureNet(50, dtype=dtype)
    v = random_variables(model, x.shape)
    enc = ResNetEncoder(50, 1, normalize_input=False, dtype=dtype)
    enc_v = {"params": v["params"]["encoder"], "batch_stats": v["batch_stats"]["encoder"]}
    return {
        "phi": time_compiled(
            lambda v, x: model.apply(v, x, method=FeatureNet.features), (v, x), repeats, warmup
        ),
        "encoder": time_compiled(
            lambda v, x: enc.apply(v, x, train=False), (enc_v, x), repeats, warmup
        ),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--large", action="store_true", help="also benchmark 320x1024")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1, help="timed runs per entry")
    parser.add_argument(
        "--warmup",
        type=int,
        default=None,
        help="untimed runs before timing (default 0 on CPU, where a run takes seconds and "
        "the first one costs nothing extra worth excluding, 1 on accelerators)",
    )
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--nets", default="depth,feature,pose,phi")
    args = parser.parse_args(argv)

    warmup = (
        args.warmup if args.warmup is not None else (0 if jax.default_backend() == "cpu" else 1)
    )
    sizes = [(192, 640)] + ([(320, 1024)] if args.large else [])
    nets = args.nets.split(",")
    results = {}
    t_start = time.perf_counter()
    for h, w in sizes:
        rng = np.random.default_rng(0)
        x3 = jnp.asarray(rng.random((args.batch, h, w, 3)), jnp.float32)
        # PoseNet sees the pair at the same resolution here (the reference resizes to 192x640).
        x6 = jnp.asarray(rng.random((args.batch, h, w, 6)), jnp.float32)
        for dname in args.dtypes.split(","):
            dtype = DTYPES[dname]
            entry = {}
            if "depth" in nets:
                entry["depth_net"] = bench_net(
                    DepthNet(50, "featdepth", dtype=dtype), x3, args.repeats, warmup
                )
            if "feature" in nets:
                entry["feature_net"] = bench_net(
                    FeatureNet(50, dtype=dtype), x3, args.repeats, warmup
                )
            if "pose" in nets:
                entry["pose_net"] = bench_net(PoseNet(18, 2, dtype=dtype), x6, args.repeats, warmup)
            if "phi" in nets:
                entry["feature_net_phi_vs_encoder"] = bench_phi(dtype, x3, args.repeats, warmup)
            results[f"{h}x{w}/{dname}"] = entry
    print(
        json.dumps(
            {
                "bench": "networks",
                "backend": jax.default_backend(),
                "device": str(jax.devices()[0].device_kind),
                "batch": args.batch,
                "repeats": args.repeats,
                "warmup": warmup,
                "total_s": round(time.perf_counter() - t_start, 1),
                "results": results,
            }
        )
    )


if __name__ == "__main__":
    main()
