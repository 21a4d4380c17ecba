"""The paper's ablations (docs/method.md §10), paired over seeds, on the synthetic world or a real drive.

Every setting trains the same config (``--config``: ``synthetic``, the main job
``configs/synthetic.py``, or ``kitti_drive``, ``configs/kitti_drive.py``) at its own recipe unless
``--steps`` shortens it, with the same seeds; only the loss switches differ:

- ``ph_smooth``: photometric + first- and second-order smoothness, no feature-metric term;
- ``full``:      photometric + feature-metric + smoothness, FeatureNet with L_rec + L_dis + L_cvt; also
  the paper's "L_ph + L_fm" row, which keeps the smoothness term (docs/fidelity.md);
- ``ph_fm_no_smoothness``: photometric + feature-metric without smoothness (not a row of the paper);
- ``rec``, ``rec_dis``, ``rec_cvt``: ``full`` with FeatureNet trained on L_rec alone, L_rec + L_dis,
  L_rec + L_cvt (the paper's FeatureNet loss ablation; ``full`` is its "all" row).

A seed fixes the initial weights and the order of the training samples, so two settings at one seed
differ only in their losses: the comparison is **paired**. Each setting's runs are scored overall and
on the textureless pixels (the synthetic world's flat-coloured surfaces; on a real drive the
low-texture pixels of ``evaluation.depth.low_texture_mask``, from the image), median scaling. The
JSON line gives per setting the mean and standard deviation over seeds and, against ``ph_smooth``,
the mean paired difference with its 95 % confidence interval (Student's t over the seeds); a
difference is *established* when its interval excludes zero.

On a drive it also draws ``<workdir>/lidar_errors_seed<N>.png``: each setting's abs_rel at the
lidar points of three scored frames, at the first seed whose runs' checkpoints are all there.

Each finished run is appended to ``<workdir>/runs.jsonl``; re-running the command skips the runs
already there, and a run interrupted midway resumes from its last checkpoint.

    python bench/ablation.py --workdir=runs/ablation --seeds=0,1,2,3,4
    python bench/ablation.py --config=kitti_drive --workdir=runs/ablation_drive \\
        --settings=ph_smooth,full --seeds=0,1,2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats as scipy_stats  # noqa: E402

from fmdepth_jax import config_base, weights  # noqa: E402
from fmdepth_jax.analysis import viz  # noqa: E402
from fmdepth_jax.evaluation import depth as depth_eval  # noqa: E402
from fmdepth_jax.evaluation import run as eval_run  # noqa: E402
from fmdepth_jax.train import experiment  # noqa: E402

# Loss overrides of each setting.
SETTINGS = {
    "ph_smooth": {"loss.use_feature_metric": False},
    "ph_fm_no_smoothness": {"loss.smoothness": "none"},
    "full": {},
    "rec": {"loss.dis_weight": 0.0, "loss.cvt_weight": 0.0},
    "rec_dis": {"loss.cvt_weight": 0.0},
    "rec_cvt": {"loss.dis_weight": 0.0},
}
CONFIGS = {"synthetic": "synthetic.py", "kitti_drive": "kitti_drive.py"}
ROWS = ("overall", "textureless")
METRICS = ("abs_rel", "a1")
BASELINE = "ph_smooth"


def run_config(config_name: str, setting: str, seed: int, steps: int | None):
    """The config of one run: the recipe with the setting's loss switches, at ``seed``."""
    config = config_base.load_config(ROOT / "configs" / CONFIGS[config_name])
    for key, value in SETTINGS[setting].items():
        group, name = key.split(".")
        config[group][name] = value
    config.seed = seed
    if steps:
        config.train.num_steps = steps
    steps = config.train.num_steps
    config.train.val_every = steps
    config.train.image_every = 10 * steps
    config.eval.odometry_sequences = ()
    return config


def paired_difference(values: list[float], baseline: list[float], level: float = 0.95) -> dict:
    """Mean of ``values[i] - baseline[i]`` with its ``level`` Student-t interval over the pairs.

    With one pair there is no interval (``low`` and ``high`` None): one seed cannot say how large
    the spread is.
    """
    diffs = np.asarray(values, np.float64) - np.asarray(baseline, np.float64)
    n = diffs.size
    mean = float(diffs.mean())
    if n < 2:
        return {"mean": round(mean, 4), "low": None, "high": None, "n": n}
    half = scipy_stats.t.ppf(0.5 + level / 2, n - 1) * diffs.std(ddof=1) / math.sqrt(n)
    return {
        "mean": round(mean, 4),
        "low": round(float(mean - half), 4),
        "high": round(float(mean + half), 4),
        "n": n,
        "established": bool(mean - half > 0 or mean + half < 0),
    }


def summarise(runs: list[dict]) -> dict:
    """{setting: {"seeds", "wall_seconds", "<row>_<metric>": {"mean", "std", "n"},
    "vs_ph_smooth": {...}}}."""
    summary: dict[str, dict] = {}
    by_setting = {s: {r["seed"]: r for r in runs if r["setting"] == s} for s in SETTINGS}
    base = by_setting.get(BASELINE, {})
    for setting, rows_by_seed in by_setting.items():
        if not rows_by_seed:
            continue
        seeds = sorted(rows_by_seed)
        out: dict = {"seeds": seeds}
        seconds = [rows_by_seed[s]["seconds"] for s in seeds if "seconds" in rows_by_seed[s]]
        if seconds:  # each run's wall time as recorded (training, evaluation and compiles)
            out["wall_seconds"] = {
                "total": round(sum(seconds), 1),
                "median_per_run": round(statistics.median(seconds), 1),
            }
        for row in ROWS:
            for metric in METRICS:
                values = [rows_by_seed[s][row][metric] for s in seeds if row in rows_by_seed[s]]
                if values:
                    out[f"{row}_{metric}"] = {
                        "mean": round(statistics.fmean(values), 4),
                        "std": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
                        "n": len(values),
                    }
        paired = [s for s in seeds if s in base]
        if setting != BASELINE and paired:
            out[f"vs_{BASELINE}"] = {
                f"{row}_{metric}": paired_difference(
                    [rows_by_seed[s][row][metric] for s in paired],
                    [base[s][row][metric] for s in paired],
                )
                for row in ROWS
                for metric in METRICS
            }
        summary[setting] = out
    return summary


def verdicts(summary: dict) -> list[str]:
    """One plain sentence per setting on whether its abs_rel differs from ph_smooth's."""
    lines = []
    for setting, out in summary.items():
        diffs = out.get(f"vs_{BASELINE}")
        if not diffs:
            continue
        for row in ROWS:
            d = diffs[f"{row}_abs_rel"]
            if d["n"] < 2:
                lines.append(f"{setting} vs {BASELINE}, {row}: one seed, no interval")
                continue
            word = "lower" if d["mean"] < 0 else "higher"
            state = "established" if d["established"] else "not established (the interval holds 0)"
            lines.append(
                f"{setting} vs {BASELINE}, {row} abs_rel: {d['mean']:+.4f} [{d['low']:+.4f}, "
                f"{d['high']:+.4f}] over {d['n']} seeds: {word}, {state}"
            )
    return lines


class DriveScorer:
    """Scores a drive run's final checkpoint overall and on the low-texture pixels of its frames."""

    def __init__(self, config):
        test = eval_run.collect_test_set(config, "test")
        self.gts, self.images = test["depth_gt"], test["images"][:, 0]
        self.masks = [
            depth_eval.low_texture_mask(image[None], gt.shape)[0]
            for image, gt in zip(self.images, self.gts)
        ]
        crop = depth_eval.garg_crop_mask(*self.gts[0].shape)
        # The lidar points that the metrics score, per frame.
        self.scored = [crop & (g > 1e-3) & (g < eval_run.MAX_EVAL_DEPTH) for g in self.gts]
        self.low_texture_points = int(sum((s & m).sum() for s, m in zip(self.scored, self.masks)))
        self.points = int(sum(s.sum() for s in self.scored))

    def predict(self, config, workdir: Path) -> np.ndarray:
        """Depth [N,h,w] of the run's final checkpoint on the scored frames."""
        step = config.train.num_steps
        _, nets, params, stats, _ = weights.load_for_inference(
            workdir / "checkpoints" / str(step), config
        )
        return eval_run.predict_test_depths(
            nets, params, stats, self.images, config.eval.batch_size
        )

    def error_maps(self, preds: np.ndarray) -> np.ndarray:
        """abs_rel error [N,H,W] at each scored lidar point (median scaling, Garg crop), NaN
        elsewhere: the overall row's protocol, point by point."""
        return np.stack(
            [
                depth_eval.relative_error_map(
                    gt, eval_run.resize_depth(pred, gt.shape), max_depth=eval_run.MAX_EVAL_DEPTH
                )
                for gt, pred in zip(self.gts, preds)
            ]
        )

    def __call__(self, config, workdir: Path) -> dict:
        preds = self.predict(config, workdir)
        results = eval_run.depth_results(
            self.gts, preds, textureless=self.masks, crop="garg", stereo_scale=None
        )
        return {
            "overall": {m: results["median"][m] for m in METRICS},
            "textureless": {m: results["median_textureless"][m] for m in METRICS},
        }


def draw_lidar_errors(
    scorer: DriveScorer, config_name: str, settings: list[str], seed: int, steps: int | None,
    workdir: Path, frames: int = 3,
) -> Path:  # fmt: skip
    """``<workdir>/lidar_errors_seed<seed>.png``: each setting's abs_rel at the lidar points of the
    ``frames`` scored frames spread evenly over the drive (the first, the last, evenly between: not
    chosen by any prediction), the low-texture pixels tinted and outlined."""
    low = [int((mask & points).sum()) for mask, points in zip(scorer.masks, scorer.scored)]
    chosen = sorted(set(np.linspace(0, len(scorer.gts) - 1, frames).round().astype(int).tolist()))
    errors = {}
    for setting in settings:
        config = run_config(config_name, setting, seed, steps)
        maps = scorer.error_maps(scorer.predict(config, workdir / f"{setting}_seed{seed}"))
        errors[f"{setting}, seed {seed}"] = maps[chosen]
    rows = [
        f"scored frame {i + 1} of {len(scorer.gts)}: {low[i]} of its "
        f"{int(scorer.scored[i].sum())} lidar points low-texture"
        for i in chosen
    ]
    return viz.point_error_figure(
        scorer.images[chosen],
        np.stack([scorer.masks[i] for i in chosen]),
        errors,
        workdir / f"lidar_errors_seed{seed}.png",
        row_titles=rows,
    )


def synthetic_rows(result: dict) -> dict:
    depth = result["eval"]["depth"]
    names = {"overall": "model (median scaling)", "textureless": "model, textureless pixels"}
    return {row: {m: depth[names[row]][m] for m in METRICS} for row in ROWS}


def run_record(
    config_name: str, setting: str, seed: int, steps: int, rows: dict, result: dict, seconds: float
) -> dict:
    """The runs.jsonl line of one run; its wall time only when it trained now (a run trained
    before, whose record was lost, is scored from its results and its time is not known)."""
    record = {"config": config_name, "setting": setting, "seed": seed, "steps": steps}
    if not result.get("finished_before"):
        record["seconds"] = round(seconds, 1)
    return {**record, **rows}


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="folder for the runs and runs.jsonl")
    parser.add_argument("--config", default="synthetic", choices=sorted(CONFIGS))
    parser.add_argument(
        "--steps", type=int, default=0, help="training steps of every run (0: the recipe's)"
    )
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    args.settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown:
        parser.error(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
    try:
        args.seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds takes integers separated by commas, got {args.seeds!r}")
    return args


def main() -> None:
    args = parse_args()
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # Seeds of one setting compile the same programs: keep them across runs (and re-runs).
    jax.config.update(
        "jax_compilation_cache_dir",
        os.environ.get("JAX_COMPILATION_CACHE_DIR", str(workdir / "jit_cache")),
    )
    steps = run_config(args.config, BASELINE, 0, args.steps).train.num_steps
    log = workdir / "runs.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    done = [r for r in done if r["steps"] == steps and r.get("config", "synthetic") == args.config]
    # Seed by seed, so that an ablation stopped early leaves complete pairs.
    todo = [
        (s, seed)
        for seed in args.seeds
        for s in args.settings
        if not any(r["setting"] == s and r["seed"] == seed for r in done)
    ]
    scorer = None
    start = time.time()
    for index, (setting, seed) in enumerate(todo):
        eta = (
            f", ETA {(time.time() - start) / index * (len(todo) - index) / 60:.0f} min"
            if index
            else ""
        )
        print(
            f"[ablation] run {index + 1}/{len(todo)}: {setting} seed {seed}{eta}",
            file=sys.stderr,
            flush=True,
        )
        t = time.time()
        config = run_config(args.config, setting, seed, args.steps)
        run_dir = workdir / f"{setting}_seed{seed}"
        with contextlib.redirect_stdout(sys.stderr):  # the runs' reports: stdout is the JSON line
            result = experiment.train_and_evaluate(config, run_dir)
        if result["stopped_by"]:
            raise SystemExit(f"[ablation] {run_dir} stopped by {result['stopped_by']}: run again")
        if args.config == "synthetic":
            rows = synthetic_rows(result)
        else:
            with contextlib.redirect_stdout(sys.stderr):
                scorer = scorer or DriveScorer(config)
                rows = scorer(config, run_dir)
        record = run_record(args.config, setting, seed, steps, rows, result, time.time() - t)
        with log.open("a") as f:
            f.write(json.dumps(record) + "\n")
        done.append(record)
    runs = [r for r in done if r["setting"] in args.settings and r["seed"] in args.seeds]
    summary = summarise(runs)
    for line in verdicts(summary):
        print(f"[ablation] {line}", file=sys.stderr, flush=True)
    out = {"bench": "ablation", "config": args.config, "steps": steps, "seeds": args.seeds}
    if args.config == "kitti_drive":
        with contextlib.redirect_stdout(sys.stderr):
            scorer = scorer or DriveScorer(run_config(args.config, BASELINE, 0, args.steps))
        out["low_texture"] = {
            "window": depth_eval.LOW_TEXTURE_WINDOW,
            "threshold": depth_eval.LOW_TEXTURE_THRESHOLD,
            "lidar_points": scorer.low_texture_points,
            "of_lidar_points": scorer.points,
        }
        paired = [
            seed
            for seed in args.seeds
            if all(
                (workdir / f"{s}_seed{seed}" / "checkpoints" / str(steps)).is_dir()
                for s in args.settings
            )
        ]  # the first seed whose every run's checkpoint is still here
        if paired:
            with contextlib.redirect_stdout(sys.stderr):
                figure = draw_lidar_errors(
                    scorer, args.config, args.settings, paired[0], args.steps, workdir
                )
            print(f"[ablation] the settings' errors at the lidar points: {figure}", file=sys.stderr)
    print(json.dumps({**out, "summary": summary}), flush=True)


if __name__ == "__main__":
    main()
