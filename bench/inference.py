"""Benchmark of depth inference, of the deployed artefacts and of the persistent compilation cache;
prints one JSON line.

Depth prediction as ``predict.py`` and ``evaluate.py`` run it (``system.predict_depth``: DepthNet
in inference mode, finest disparity upsampled to the input size, converted to depth), jitted, for
the paper's ResNet-50 DepthNet at 192x640 and 320x1024 (random weights: speed does not depend on
them). For each resolution: images/s at the given batch (median of timed calls after a warm-up),
compiled GFLOP per image, and the compile seconds of a fresh process without and with the
persistent compilation cache (``jax_compilation_cache_dir``): the first child process compiles and
fills an empty cache, the second finds it there. Peak RSS of this process is reported too.

Deployment (``export.py``, ``fmdepth_jax.deploy.export``), side by side in the same process: the same
model exported with a dynamic batch to ONNX (run by onnxruntime on the CPU) and to a serialised
``jax.export`` artefact (``jax.export.deserialize`` then ``jax.jit(exported.call)``); for each of
``--deploy_batches`` the images/s of predict.py's jitted function, of onnxruntime and of the
artefact (called with ``export.CPU_COMPILER_OPTIONS``, as docs/deploy.md says, and with XLA's
defaults), and their largest relative depth difference to the jitted function; per artefact the
export seconds (conversion or lowering, without the parity check export.py adds), the file size
and the load seconds (onnxruntime session / deserialize) and first-call seconds (compilation) at
each batch.

    python bench/inference.py [--sizes 192x640,320x1024 --batch 4 --calls 3 --depth_layers 50]
                              [--deploy_batches 1,4 --ort_threads 0 --no_deploy --no_cache_test]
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


def build_model(height: int, width: int, depth_layers: int):
    """(config, nets, params, batch_stats) of the networks with random weights at height x width."""
    import jax

    from fmdepth_jax import config_base, system
    from fmdepth_jax.runtime import compiler

    config = config_base.base_config()
    config.data.height, config.data.width = height, width
    config.data.pose_height, config.data.pose_width = height, width
    config.model.depth_layers = depth_layers
    nets = system.build_networks(config)
    params, stats = compiler.jit(
        lambda r: system.init_variables(nets, r, height, width, height, width)
    )(jax.random.PRNGKey(0))
    return config, nets, params, stats


def build(height: int, width: int, depth_layers: int):
    """(jitted predict, params, batch_stats) for a DepthNet at height x width."""
    from fmdepth_jax import system
    from fmdepth_jax.runtime import compiler

    _, nets, params, stats = build_model(height, width, depth_layers)
    predict = compiler.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))
    return predict, params, stats


def median_seconds(call, calls: int) -> float:
    """Median wall seconds of ``calls`` calls of ``call()`` (which must block until done)."""
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def deploy_rows(
    built,
    height: int,
    width: int,
    batches,
    calls: int,
    ort_threads: int,
    workdir: str,
    compiled: dict,
) -> dict:
    """The jitted function, onnxruntime and the deserialised jax.export side by side at ``batches``.

    ``built``: ``build_model``'s result; ``compiled``: {batch: predict.py's function compiled}
    (filled here for the batches it lacks).
    """
    import jax
    import numpy as np

    from fmdepth_jax import system, weights
    from fmdepth_jax.deploy import export as E
    from fmdepth_jax.runtime import compiler

    config, nets, params, stats = built
    model = E.Model(config, nets, params, stats, weights.Weights(Path("random"), "random weights"))
    files = {
        "onnx": Path(workdir) / f"depth_{height}x{width}.onnx",
        "jaxexport": Path(workdir) / f"depth_{height}x{width}.jaxexport",
    }
    row: dict = {}
    start = time.perf_counter()
    E.export_onnx(
        E.predictor(model, height=height, width=width, upsample="slices"), files["onnx"], None
    )
    row["onnx"] = {"export_s": round(time.perf_counter() - start, 1)}
    start = time.perf_counter()
    E.export_jax(E.predictor(model, height=height, width=width), files["jaxexport"], None)
    row["jaxexport"] = {"export_s": round(time.perf_counter() - start, 1)}
    for fmt, path in files.items():
        row[fmt]["size_mb"] = round(path.stat().st_size / 1e6, 1)
    start = time.perf_counter()
    session = E.onnx_session(files["onnx"], threads=ort_threads or None)
    row["onnx"]["load_s"] = round(time.perf_counter() - start, 2)
    start = time.perf_counter()
    exported = E.load_jax(files["jaxexport"])
    row["jaxexport"]["load_s"] = round(time.perf_counter() - start, 3)
    # As docs/deploy.md says to call it on a CPU, and with XLA's defaults (what a plain jax.jit gives).
    artefacts = {
        "jaxexport": jax.jit(exported.call, compiler_options=E.CPU_COMPILER_OPTIONS),
        "jaxexport_xla_defaults": jax.jit(exported.call),
    }

    predict = compiler.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))
    for batch in batches:
        images = (
            np.random.default_rng(batch).uniform(size=(batch, height, width, 3)).astype(np.float32)
        )
        if batch not in compiled:
            compiled[batch] = predict.lower(params, stats, images).compile()
        run_jit = compiled[batch]
        want = np.asarray(run_jit(params, stats, images)) * np.float32(
            model.scale
        )  # the warm-up call;
        # the artefacts' depth is in metres for a stereo-trained config (the base config is), as predict.py's
        jit_s = median_seconds(lambda: jax.block_until_ready(run_jit(params, stats, images)), calls)
        start = time.perf_counter()
        got_onnx = session.run(["depth"], {"image": images})[0]
        row["onnx"][f"first_call_s_batch_{batch}"] = round(time.perf_counter() - start, 2)
        ort_s = median_seconds(lambda: session.run(["depth"], {"image": images}), calls)
        figures = {
            "jit_images_per_s": round(batch / jit_s, 3),
            "onnxruntime_images_per_s": round(batch / ort_s, 3),
        }
        differences = {
            "onnx_max_rel_diff": float(f"{E.max_relative_difference(got_onnx, want):.3g}")
        }
        for name, artefact in artefacts.items():
            start = time.perf_counter()
            got = np.asarray(artefact(images)["depth"])
            if name == "jaxexport":
                row["jaxexport"][f"first_call_s_batch_{batch}"] = round(
                    time.perf_counter() - start, 2
                )
            seconds = median_seconds(lambda: jax.block_until_ready(artefact(images)), calls)
            figures[f"{name}_images_per_s"] = round(batch / seconds, 3)
            differences[f"{name}_max_rel_diff"] = float(
                f"{E.max_relative_difference(got, want):.3g}"
            )
        row[f"batch_{batch}"] = {**figures, **differences}
        print(
            f"[inference] {height}x{width} batch {batch}: {row[f'batch_{batch}']}",
            file=sys.stderr,
            flush=True,
        )
    return row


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


def _version(package: str) -> str:
    from importlib import metadata

    return metadata.version(package)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="192x640,320x1024")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--calls", type=int, default=3, help="timed calls after the warm-up")
    parser.add_argument("--depth_layers", type=int, default=50)
    parser.add_argument(
        "--no_cache_test", action="store_true", help="skip the compile-cache children"
    )
    parser.add_argument(
        "--deploy_batches", default="1,4", help="batches of the deployment comparison"
    )
    parser.add_argument(
        "--ort_threads",
        type=int,
        default=0,
        help="onnxruntime intra-op threads (0: its default, one per core)",
    )
    parser.add_argument(
        "--no_deploy", action="store_true", help="skip the ONNX / jax.export comparison"
    )
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from fmdepth_jax import system
    from fmdepth_jax.runtime import compiler

    result = {
        "bench": "inference",
        "device": jax.devices()[0].platform,
        "batch": args.batch,
        "depth_layers": args.depth_layers,
        "dtype": "float32",
    }
    if not args.no_deploy:
        import onnxruntime

        result["deploy_versions"] = {
            "onnxruntime": onnxruntime.__version__,
            "jax": jax.__version__,
            "jax2onnx": _version("jax2onnx"),
        }
    for size in args.sizes.split(","):
        height, width = (int(v) for v in size.lower().split("x"))
        built = build_model(height, width, args.depth_layers)
        _, nets, params, stats = built
        predict = compiler.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))
        images = jnp.asarray(
            np.random.default_rng(0).uniform(size=(args.batch, height, width, 3)), jnp.float32
        )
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
        row = {
            "images_per_s": round(args.batch / step, 3),
            "seconds_per_call": round(step, 3),
            "gflop_per_image": round(float(cost.get("flops", float("nan"))) / args.batch / 1e9, 2),
            "compile_s_in_process": round(in_process_compile, 2),
        }
        if not args.no_cache_test:
            with tempfile.TemporaryDirectory() as cache_dir:
                row["compile_s_fresh_process_empty_cache"] = round(
                    child_compile(height, width, args.batch, args.depth_layers, cache_dir), 2
                )
                row["compile_s_fresh_process_warm_cache"] = round(
                    child_compile(height, width, args.batch, args.depth_layers, cache_dir), 2
                )
        print(f"[inference] {height}x{width}: {row}", file=sys.stderr, flush=True)
        if not args.no_deploy:
            batches = [int(b) for b in args.deploy_batches.split(",")]
            with tempfile.TemporaryDirectory() as workdir:
                row["deploy"] = deploy_rows(
                    built,
                    height,
                    width,
                    batches,
                    args.calls,
                    args.ort_threads,
                    workdir,
                    {args.batch: compiled},
                )
        result[f"{height}x{width}"] = row
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
