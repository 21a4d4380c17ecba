"""The paper's ablations (docs/method.md §10) on the synthetic world: loss terms and FeatureNet's.

Every setting trains ``configs/synthetic.py`` (MS, FeatureNet joint) with the same budget and the
same seeds and is evaluated on the same 64 synthetic test images; only the loss switches differ:

- ``ph_smooth``: photometric + first- and second-order smoothness, no feature-metric term;
- ``full``:      photometric + feature-metric + smoothness, FeatureNet with L_rec + L_dis + L_cvt; also
  the paper's "L_ph + L_fm" row, which keeps the smoothness term (docs/fidelity.md);
- ``ph_fm_no_smoothness``: photometric + feature-metric without smoothness (not a row of the paper);
- ``rec``, ``rec_dis``, ``rec_cvt``: ``full`` with FeatureNet trained on L_rec alone, L_rec + L_dis,
  L_rec + L_cvt (the paper's FeatureNet loss ablation; ``full`` is its "all" row).

Prints one JSON line: per setting the mean and standard deviation over seeds of abs_rel and δ1,
overall and on textureless pixels (median scaling), plus the budget. Each finished run is appended
to ``<workdir>/runs.jsonl``; re-running the same command skips the runs already there, so an
interrupted ablation loses at most the run in progress.

    python bench/ablation.py --workdir=runs/ablation [--steps 200 --seeds 0,1,2 --settings full,rec]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

from fmdepth_jax import config_base  # noqa: E402
from fmdepth_jax.train import experiment  # noqa: E402

# Loss overrides of each setting, applied to configs/synthetic.py.
SETTINGS = {
    "ph_smooth": {"loss.use_feature_metric": False},
    "ph_fm_no_smoothness": {"loss.smoothness": "none"},
    "full": {},
    "rec": {"loss.dis_weight": 0.0, "loss.cvt_weight": 0.0},
    "rec_dis": {"loss.cvt_weight": 0.0},
    "rec_cvt": {"loss.dis_weight": 0.0},
}
ROWS = {"overall": "model (median scaling)", "textureless": "model, textureless pixels"}


def base_config():
    return config_base.load_config(ROOT / "configs" / "synthetic.py")


def run_config(setting: str, seed: int, steps: int):
    config = base_config()
    for key, value in SETTINGS[setting].items():
        group, name = key.split(".")
        config[group][name] = value
    config.seed = seed
    config.train.num_steps = steps
    config.train.val_every = steps
    config.train.checkpoint_every = steps
    config.train.image_every = 10 * steps
    config.eval.odometry_sequences = ()
    return config


def summarise(runs: list[dict]) -> dict:
    """{setting: {row_metric: {"mean", "std", "n"}}} over the seeds of each setting."""
    summary: dict[str, dict] = {}
    for setting in dict.fromkeys(r["setting"] for r in runs):
        rows = [r for r in runs if r["setting"] == setting]
        out = {"seeds": [r["seed"] for r in rows]}
        for row in ROWS:
            for metric in ("abs_rel", "a1"):
                values = [r[row][metric] for r in rows]
                out[f"{row}_{metric}"] = {
                    "mean": round(statistics.fmean(values), 4),
                    "std": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
                }
        summary[setting] = out
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="folder for the runs and runs.jsonl")
    parser.add_argument("--steps", type=int, default=200, help="training steps of every run")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # Seeds of one setting compile the same programs: keep them across runs (and re-runs).
    jax.config.update(
        "jax_compilation_cache_dir",
        os.environ.get("JAX_COMPILATION_CACHE_DIR", str(workdir / "jit_cache")),
    )
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    log = workdir / "runs.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    done = [r for r in done if r["steps"] == args.steps]
    todo = [
        (s, seed)
        for s in settings
        for seed in seeds
        if not any(r["setting"] == s and r["seed"] == seed for r in done)
    ]
    start = time.time()
    for index, (setting, seed) in enumerate(todo):
        if index:
            eta = (time.time() - start) / index * (len(todo) - index)
            print(
                f"[ablation] run {index + 1}/{len(todo)}: {setting} seed {seed}, ETA {eta / 60:.0f} min",
                file=sys.stderr,
                flush=True,
            )
        t = time.time()
        result = experiment.train_and_evaluate(
            run_config(setting, seed, args.steps), workdir / f"{setting}_seed{seed}"
        )
        depth = result["eval"]["depth"]
        record = {
            "setting": setting,
            "seed": seed,
            "steps": args.steps,
            "seconds": round(time.time() - t, 1),
            **{row: {m: depth[name][m] for m in ("abs_rel", "a1")} for row, name in ROWS.items()},
        }
        with log.open("a") as f:
            f.write(json.dumps(record) + "\n")
        done.append(record)
    runs = [r for r in done if r["setting"] in settings and r["seed"] in seeds]
    print(
        json.dumps(
            {
                "bench": "ablation",
                "world": "synthetic",
                "config": "configs/synthetic.py",
                "steps": args.steps,
                "seeds": seeds,
                "test_images": 64,
                "summary": summarise(runs),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
