"""Benchmark of one training step of the paper configuration; prints one JSON line.

ResNet-50 DepthNet and FeatureNet (frozen), ResNet-18 PoseNet, MS (two temporal sources + stereo),
global batch 2, 192x640 by default (``--height 320 --width 1024`` on a GPU).

    python bench/train_step.py [--height 192 --width 640 --batch 2 --steps 3 --dtype float32]
                               [--conv fast|xla|both] [--config configs/synthetic.py]
                               [--largest_batch [--memory_gb 70]]

``--largest_batch`` also searches the largest global batch whose compiled step fits the device's
memory (doubling from ``--batch``, then bisecting; each candidate is compiled and its footprint read
from XLA's memory analysis, the largest is then run, stepping down if it runs out of memory) and
reports its step time and images/s as ``largest_*``. The memory is the accelerator's limit, or
``--memory_gb`` (required on CPU, where the device reports none).

``--conv xla`` is a direct port: the networks traced with plain XLA ops (``lax.conv_general_dilated``,
``reduce_window`` max pooling) and compiled with XLA's default options, instead of
``fmdepth_jax.models.ops.conv`` / ``models.ops.pooling`` and the options of
``fmdepth_jax.runtime.compiler``; the baseline of those modules' speed-up. ``--conv both``
compiles both and alternates their steps in one process (the figures then carry an ``xla_`` /
``fast_`` prefix); ``--conv all`` adds
``fast_xla_options`` (the library's ops with XLA's default options), which separates the two effects.

Figures: compile seconds, median step seconds, images/s, compiled FLOPs per step, the FLOP/s that
achieves, the FLOP/s of a large float32 matmul in the same process (the machine's practical peak),
the compiled temporaries (GB), the minor page faults and system CPU seconds of a step (median), and
peak RSS. The authors' PyTorch step is timed beside this one, on the same machine in the same run,
by ``bench/peer_train_step.py`` (which runs this script for our side).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmdepth_jax.runtime import hugepages  # noqa: E402

if __name__ == "__main__":  # as train.py runs; FMDEPTH_HUGE_PAGES=0 measures without
    hugepages.reexec_with_huge_pages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fmdepth_jax import config_base, geometry, system
from fmdepth_jax.models.ops import conv  # noqa: E402
from fmdepth_jax.runtime import compiler, parallel  # noqa: E402
from fmdepth_jax.train import training


def matmul_flops_per_second(n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of an n x n float32 matmul: the better of XLA's default and the library's options."""
    a = jnp.ones((n, n), jnp.float32)
    best = 0.0
    for f in (jax.jit(lambda x: x @ x), compiler.jit(lambda x: x @ x)):
        f(a).block_until_ready()
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            f(a).block_until_ready()
            times.append(time.perf_counter() - t)
        best = max(best, 2 * n**3 / float(np.median(times)))
    return best


def largest_batch(fits, start: int, limit: int) -> int | None:
    """The largest multiple of ``start`` in ``[start, limit]`` for which ``fits(batch)`` holds,
    assuming ``fits`` is monotone (true up to some batch, false above): doubling from ``start``,
    then bisecting the last interval, so about 2 log2(limit / start) calls. None if ``start`` does
    not fit. (``start`` is a multiple of the device count, so every candidate shards evenly.)"""
    limit = limit // start * start
    if limit < start or not fits(start):
        return None
    good, bad = start, None
    while bad is None:
        candidate = min(2 * good, limit)
        if candidate == good:
            return good
        if fits(candidate):
            good = candidate
        else:
            bad = candidate
    while True:
        middle = (good + bad) // 2 // start * start
        if middle <= good:
            return good
        if fits(middle):
            good = middle
        else:
            bad = middle


def compiled_bytes(compiled) -> int:
    """Device bytes of a compiled program: arguments + outputs + temporaries - donated aliases."""
    m = compiled.memory_analysis()
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def random_batch(
    batch: int, height: int, width: int, pose_h: int, pose_w: int, frames: int
) -> dict:
    rng = np.random.default_rng(0)
    images = rng.random((batch, frames, height, width, 3), dtype=np.float32)
    K = np.asarray(
        geometry.scale_intrinsics(geometry.KITTI_NORMALIZED_K, height, width), np.float32
    )
    stereo = np.tile(np.eye(4, dtype=np.float32), (batch, 1, 1))
    stereo[:, 0, 3] = -0.015
    pose = rng.random((batch, frames, pose_h, pose_w, 3), dtype=np.float32)
    return {
        "images": images,
        "images_aug": images,
        "pose_images_aug": pose,
        "K": np.tile(K, (batch, 1, 1)),
        "stereo_T": stereo,
    }


def paper_config():
    """The paper's training configuration at 192x640 (module docstring)."""
    config = config_base.base_config()
    config.data.height, config.data.width = 192, 640
    config.data.pose_height, config.data.pose_width = 192, 640
    config.model.depth_layers, config.model.feature_layers = 50, 50
    config.model.dtype = "float32"
    config.train.feature_mode = "frozen"
    config.train.batch_size = 2
    return config


def setup(config):
    """(nets, tx, schedule, mesh, fresh_state(), host_batch(size)) of a config's train step: random
    initial weights, an optimiser as training builds it, a ('data',) mesh of every device; each
    ``fresh_state()`` is a new copy on the mesh (the step donates its state), ``host_batch`` a
    random numpy batch at the config's sizes."""
    d = config.data
    nets = system.build_networks(config)
    rng = jax.random.PRNGKey(0)
    params, stats = compiler.jit(
        lambda r: system.init_variables(nets, r, d.height, d.width, d.pose_height, d.pose_width)
    )(rng)
    tx, schedule = training.make_optimizer(config, 1000, params)
    mesh = parallel.make_data_mesh()

    def fresh_state():
        state = jax.device_put(
            training.create_state(params, stats, tx, rng, config.train.feature_mode),
            parallel.replicated(mesh),
        )
        return jax.tree.map(lambda x: x.copy() if isinstance(x, jax.Array) else x, state)

    def host_batch(size):
        return random_batch(size, d.height, d.width, d.pose_height, d.pose_width, len(d.frame_ids))

    return nets, tx, schedule, mesh, fresh_state, host_batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config",
        default=None,
        help="a config file[:variant] whose data sizes, networks and feature mode to "
        "use (default: the paper configuration below; flags still override)",
    )
    parser.add_argument("--height", type=int, default=None, help="default 192")
    parser.add_argument("--width", type=int, default=None, help="default 640")
    parser.add_argument("--pose_height", type=int, default=None, help="default 192")
    parser.add_argument("--pose_width", type=int, default=None, help="default 640")
    parser.add_argument("--batch", type=int, default=None, help="global batch, default 2")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument(
        "--dtype", default=None, choices=["float32", "bfloat16"], help="default float32"
    )
    parser.add_argument("--depth_layers", type=int, default=None, help="default 50")
    parser.add_argument("--feature_layers", type=int, default=None, help="default 50")
    parser.add_argument(
        "--feature_mode", default=None, choices=["frozen", "joint"], help="default frozen"
    )
    parser.add_argument(
        "--frames", default=None, choices=["m", "ms"], help="default ms: [0, -1, 1, 's']"
    )
    parser.add_argument(
        "--no_feature_metric", action="store_true", help="the objective without L_fm"
    )
    parser.add_argument(
        "--conv",
        default="fast",
        choices=["fast", "xla", "both", "all"],
        help="fast: the library's ops and compiler options; xla: plain XLA ops and "
        "options; both / all: compiled and stepped alternately in this process "
        "(all adds fast_xla_options; module docstring)",
    )
    parser.add_argument(
        "--largest_batch",
        action="store_true",
        help="also find and time the largest batch that fits (module docstring)",
    )
    parser.add_argument("--max_batch", type=int, default=256, help="upper end of the batch search")
    parser.add_argument(
        "--memory_gb",
        type=float,
        default=None,
        help="memory budget of the batch search (default: the device's limit)",
    )
    args = parser.parse_args()

    config = config_base.load_config(args.config) if args.config else paper_config()
    for flag, (section, field) in {
        "height": ("data", "height"),
        "width": ("data", "width"),
        "pose_height": ("data", "pose_height"),
        "pose_width": ("data", "pose_width"),
        "batch": ("train", "batch_size"),
        "dtype": ("model", "dtype"),
        "depth_layers": ("model", "depth_layers"),
        "feature_layers": ("model", "feature_layers"),
        "feature_mode": ("train", "feature_mode"),
    }.items():
        if getattr(args, flag) is not None:
            setattr(config[section], field, getattr(args, flag))
    if args.frames is not None:
        config.data.frame_ids = (0, -1, 1, "s") if args.frames == "ms" else (0, -1, 1)
    if args.no_feature_metric:
        config.loss.use_feature_metric = False
    d = config.data
    args.height, args.width, args.pose_height, args.pose_width = (
        d.height,
        d.width,
        d.pose_height,
        d.pose_width,
    )
    args.batch, args.dtype = config.train.batch_size, config.model.dtype
    args.depth_layers, args.feature_layers = config.model.depth_layers, config.model.feature_layers
    args.feature_mode = config.train.feature_mode
    nets, tx, schedule, mesh, fresh_state, host_batch = setup(config)
    batch = parallel.to_global(host_batch(args.batch), mesh)

    variants = {"both": ["xla", "fast"], "all": ["xla", "fast_xla_options", "fast"]}.get(
        args.conv, [args.conv]
    )
    states = {v: fresh_state() for v in variants}
    compiled, compile_s, flops = {}, {}, {}
    for variant in variants:
        # a new jitted function per variant: a trace is cached per function, the ops switch acts
        # when tracing and the options switch when jitting
        with compiler.xla_defaults() if variant != "fast" else contextlib.nullcontext():
            step = training.jit_train_step(training.make_train_step(nets, tx, schedule), mesh)
        t0 = time.perf_counter()
        with conv.xla_convolutions() if variant == "xla" else contextlib.nullcontext():
            compiled[variant] = step.lower(states[variant], batch).compile()
        compile_s[variant] = time.perf_counter() - t0
        cost = compiled[variant].cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops[variant] = float(cost.get("flops", float("nan"))) if cost else float("nan")

    # Every variant steps its own copy of the state; with several variants the steps alternate
    # (A, B, A, B, ...) so that a drift of the machine's speed hits all of them alike.
    times = {v: [] for v in variants}
    os_costs = {v: [] for v in variants}  # (minor page faults, system CPU s) of each step
    for _ in range(args.steps + 1):  # the first call includes transfers and allocation: dropped
        for variant in variants:
            before = resource.getrusage(resource.RUSAGE_SELF)
            t = time.perf_counter()
            states[variant], metrics = compiled[variant](states[variant], batch)
            jax.block_until_ready(metrics)
            times[variant].append(time.perf_counter() - t)
            after = resource.getrusage(resource.RUSAGE_SELF)
            os_costs[variant].append(
                (after.ru_minflt - before.ru_minflt, after.ru_stime - before.ru_stime)
            )
    peak = matmul_flops_per_second()
    result = {
        "bench": "train_step",
        "device": jax.devices()[0].device_kind,
        "num_devices": jax.device_count(),
        "config": {
            "height": args.height,
            "width": args.width,
            "batch": args.batch,
            "depth_layers": args.depth_layers,
            "feature_layers": args.feature_layers,
            "pose_layers": config.model.pose_layers,
            "mode": "MS" if nets.stereo else "M",
            "config_file": args.config,
            "dtype": args.dtype,
            "feature_mode": args.feature_mode,
            "conv": args.conv,
            "feature_metric": bool(config.loss.use_feature_metric),
        },
        "matmul_gflops": round(peak / 1e9, 1),
        "huge_pages": hugepages.active(),
    }
    for variant in variants:
        step_s = float(np.median(times[variant][1:]))
        prefix = "" if len(variants) == 1 else f"{variant}_"
        result.update(
            {
                f"{prefix}compile_seconds": round(compile_s[variant], 2),
                f"{prefix}step_seconds": round(step_s, 3),
                f"{prefix}step_seconds_all": [round(t, 3) for t in times[variant][1:]],
                f"{prefix}images_per_second": round(args.batch / step_s, 3),
                f"{prefix}gflop_per_step": round(flops[variant] / 1e9, 1),
                f"{prefix}achieved_gflops": round(flops[variant] / step_s / 1e9, 1),
                f"{prefix}achieved_fraction_of_matmul": round(flops[variant] / step_s / peak, 3),
                # XLA:CPU mallocs its temporaries at every call; glibc maps large blocks afresh, so
                # each step faults its temporaries in again (docs/performance.md)
                f"{prefix}minor_page_faults_per_step": int(
                    np.median([f for f, _ in os_costs[variant][1:]])
                ),
                f"{prefix}system_cpu_seconds_per_step": round(
                    float(np.median([s for _, s in os_costs[variant][1:]])), 3
                ),
                f"{prefix}temp_gb": round(
                    compiled[variant].memory_analysis().temp_size_in_bytes / 2**30, 2
                ),
            }
        )
    for variant in variants:
        if variant != "xla" and "xla" in variants:
            result[f"{variant}_over_xla_speedup"] = round(
                result["xla_step_seconds"] / result[f"{variant}_step_seconds"], 3
            )
    if args.largest_batch:
        step = training.jit_train_step(training.make_train_step(nets, tx, schedule), mesh)
        result.update(largest_batch_figures(args, step, fresh_state, host_batch, mesh))
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    result["loss"] = float(metrics["total"])
    print(json.dumps(result))


def largest_batch_figures(args, step, fresh_state, host_batch, mesh) -> dict:
    """``largest_*`` figures of ``--largest_batch`` for the library's variant (module docstring):
    ``step`` the jitted train step, ``fresh_state()`` a new state on the mesh, ``host_batch(n)`` a
    numpy batch of n samples."""
    limit = (jax.devices()[0].memory_stats() or {}).get("bytes_limit")
    if args.memory_gb is not None:
        limit = args.memory_gb * 2**30
    if not limit:
        raise SystemExit(
            f"--largest_batch: the {jax.default_backend()} device reports no memory "
            f"limit; give the budget with --memory_gb"
        )
    # Candidates are only compiled, from shapes: no state or batch is built for them.
    state_shape = jax.eval_shape(fresh_state)
    sample = host_batch(1)
    footprints = {}

    def fits(batch):
        shapes = {
            k: jax.ShapeDtypeStruct((batch,) + v.shape[1:], v.dtype) for k, v in sample.items()
        }
        footprints[batch] = compiled_bytes(step.lower(state_shape, shapes).compile())
        print(
            f"batch {batch}: {footprints[batch] / 2**30:.2f} GiB of {limit / 2**30:.2f}",
            file=sys.stderr,
            flush=True,
        )
        return footprints[batch] <= limit

    start = max(args.batch, jax.device_count())
    best = largest_batch(fits, start, args.max_batch)
    figures = {
        "largest_batch_limit_gb": round(limit / 2**30, 2),
        "largest_batch_footprints_gb": {
            str(b): round(v / 2**30, 2) for b, v in sorted(footprints.items())
        },
    }
    while best is not None:
        try:
            state, data = fresh_state(), parallel.to_global(host_batch(best), mesh)
            times = []
            for _ in range(args.steps + 1):  # the first call includes transfers: dropped
                t = time.perf_counter()
                state, metrics = step(state, data)
                jax.block_until_ready(metrics)
                times.append(time.perf_counter() - t)
        except jax.errors.JaxRuntimeError as error:  # the estimate fitted but the run did not
            if "RESOURCE_EXHAUSTED" not in str(error) or best - start < start:
                raise
            print(
                f"batch {best} ran out of memory; trying {best - start}",
                file=sys.stderr,
                flush=True,
            )
            best -= start
            continue
        step_s = float(np.median(times[1:]))
        figures.update(
            {
                "largest_batch": best,
                "largest_batch_step_seconds": round(step_s, 3),
                "largest_batch_images_per_second": round(best / step_s, 3),
            }
        )
        return figures
    figures["largest_batch"] = None  # not even the starting batch fits the budget
    return figures


if __name__ == "__main__":
    main()
