"""Online refinement (docs/method.md §7): vmapped chunks against a per-sample Python loop.

All forms run the same math (``per_sample.make_refine_step``: K Adam steps of the training objective
per test sample from the same trained parameters, then a depth prediction) on the same synthetic
test samples in the same process:
- loop:       written here: for each sample, K calls of one jitted update step, then a jitted
              prediction (the baseline);
- scan_vmap:  ``refine_split(loop="scan", vmap_width=None)``: one compiled call per chunk of
              ``chunk_size`` samples, ``lax.scan`` over steps, ``vmap`` over samples (each with its
              own parameter copy and Adam state); the default on accelerators;
- host_vmap:  ``refine_split(loop="host", vmap_width=None)``: K jitted calls per chunk, each an
              update vmapped over the chunk's samples;
- default:    ``refine_split`` with its defaults (on CPU: loop="host", vmap_width=1, i.e. the
              baseline's strategy inside the library).
Every form is compiled first; then each runs the whole set ``--rounds`` times, interleaved, so a
change of machine load hits all forms alike. Prints one JSON line: the median samples/s of each
form over the rounds (compilation excluded and reported separately),
their ratio to the loop, the largest relative difference of the predicted depths, and settings.

    python bench/refine.py [--config configs/synthetic.py] [--steps 5 --samples 8 --chunk_size 4 --rounds 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmdepth_jax.runtime import hugepages  # noqa: E402

if __name__ == "__main__":  # as train.py runs; FMDEPTH_HUGE_PAGES=0 measures without
    hugepages.reexec_with_huge_pages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fmdepth_jax import config_base, system  # noqa: E402
from fmdepth_jax.refinement import per_sample  # noqa: E402
from fmdepth_jax.runtime import compiler  # noqa: E402

STRATEGIES = {
    "default": {},
    "host_vmap": {"loop": "host", "vmap_width": None},
    "scan_vmap": {"loop": "scan", "vmap_width": None},
}


def test_samples(config, count: int) -> dict:
    """``count`` un-augmented samples of the config's test split (numpy, leading axis count)."""
    from fmdepth_jax.data import make_source, pipeline

    d = config.data
    source = make_source(d, "test")
    dataset = pipeline.make_dataset(source, pipeline.PipelineOptions.one_pass(d, batch_size=count))
    return next(iter(dataset))


def loop_form(nets, params, stats, samples, *, steps, lr, rng):
    """Per-sample Python loop over a jitted single update: (run() -> depths [N,H,W], compile s)."""
    fns = per_sample.make_refine_step(nets, lr=lr)
    update = compiler.jit(fns.update)
    init = compiler.jit(fns.init)
    predict = compiler.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))
    feature = params["feature"]
    n = samples["images"].shape[0]
    on_device = {k: jnp.asarray(v) for k, v in samples.items()}

    def one(i, num_steps):
        sample = {k: v[i : i + 1] for k, v in on_device.items()}
        key = jax.random.fold_in(rng, i)
        trainable = {k: params[k] for k in per_sample.TRAINABLE}
        opt_state = init(trainable)
        for k in range(num_steps):
            trainable, opt_state, _ = update(
                trainable, opt_state, feature, stats, sample, jax.random.fold_in(key, k)
            )
        return predict(dict(trainable, feature=feature), stats, sample["images_aug"][:, 0])[0]

    def run():
        return np.asarray(jax.block_until_ready(jnp.stack([one(i, steps) for i in range(n)])))

    t = time.perf_counter()
    jax.block_until_ready(one(0, 1))  # compiles update, init and predict
    return run, time.perf_counter() - t


def split_form(nets, params, stats, samples, *, steps, lr, rng, chunk_size, **strategy):
    """``per_sample.refine_split``: (run() -> depths [N,H,W], compile s)."""
    kwargs = dict(chunk_size=chunk_size, steps=steps, lr=lr, rng=rng, **strategy)
    first = {k: v[:chunk_size] for k, v in samples.items()}
    t = time.perf_counter()
    per_sample.refine_split(nets, params, stats, first, **kwargs)  # compiles the chunk call
    compile_and_one_chunk_s = time.perf_counter() - t

    def run():
        return per_sample.refine_split(nets, params, stats, samples, **kwargs)

    t = time.perf_counter()
    run()
    run_s = time.perf_counter() - t
    n_chunks = -(-samples["images"].shape[0] // chunk_size)
    return run, max(compile_and_one_chunk_s - run_s / n_chunks, 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/synthetic.py", help="config file[:variant]")
    parser.add_argument("--steps", type=int, default=5, help="refinement steps K (the paper: 20)")
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--chunk_size", type=int, default=4)
    parser.add_argument(
        "--forms",
        default="loop,default,host_vmap,scan_vmap",
        help="comma list of the forms of the module docstring",
    )
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="timed runs of every form, interleaved (form A, B, ..., A, B, ...)",
    )
    args = parser.parse_args()

    config = config_base.load_config(args.config)
    d, m = config.data, config.model
    nets = system.build_networks(config)
    params, stats = compiler.jit(
        lambda r: system.init_variables(nets, r, d.height, d.width, d.pose_height, d.pose_width)
    )(jax.random.PRNGKey(0))
    keys = per_sample.select_inputs(test_samples(config, args.samples), nets)
    samples = {k: np.asarray(v, np.float32) for k, v in keys.items()}
    rng = jax.random.PRNGKey(1)
    n = args.samples
    forms = [f.strip() for f in args.forms.split(",") if f.strip()]
    result = {
        "bench": "refine",
        "config": args.config,
        "height": d.height,
        "width": d.width,
        "pose_height": d.pose_height,
        "pose_width": d.pose_width,
        "frame_ids": list(d.frame_ids),
        "depth_layers": m.depth_layers,
        "pose_layers": m.pose_layers,
        "feature_layers": m.feature_layers,
        "trainable_params_M": round(
            sum(x.size for k in per_sample.TRAINABLE for x in jax.tree.leaves(params[k])) / 1e6, 2
        ),
        "steps": args.steps,
        "samples": n,
        "chunk_size": args.chunk_size,
        "lr": args.lr,
        "backend": jax.default_backend(),
        "devices": jax.device_count(),
        "huge_pages": hugepages.active(),
        "default_strategy": list(per_sample.default_strategy()),
    }
    runs = {}
    for form in forms:  # compile every form first, then time them in interleaved rounds
        if form == "loop":
            runs[form], compile_s = loop_form(
                nets, params, stats, samples, steps=args.steps, lr=args.lr, rng=rng
            )
        elif form in STRATEGIES:
            runs[form], compile_s = split_form(
                nets,
                params,
                stats,
                samples,
                steps=args.steps,
                lr=args.lr,
                rng=rng,
                chunk_size=args.chunk_size,
                **STRATEGIES[form],
            )
        else:
            raise SystemExit(f"unknown form {form!r} in --forms")
        result[f"{form}_compile_s"] = round(compile_s, 1)
    depths, rates = {}, {form: [] for form in forms}
    for _ in range(max(args.rounds, 1)):
        for form in forms:
            t = time.perf_counter()
            depths[form] = runs[form]()
            rates[form].append(n / (time.perf_counter() - t))
    for form in forms:
        result[f"{form}_samples_per_s"] = round(float(np.median(rates[form])), 4)
        result[f"{form}_samples_per_s_rounds"] = [round(r, 3) for r in rates[form]]
    if "loop" in depths:
        for form in depths:
            if form != "loop":
                result[f"{form}_over_loop"] = round(
                    result[f"{form}_samples_per_s"] / result["loop_samples_per_s"], 3
                )
                result[f"{form}_max_rel_depth_diff_vs_loop"] = float(
                    np.max(np.abs(depths[form] - depths["loop"]) / depths["loop"])
                )
    result["peak_rss_gb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
