"""Depth error over training: every checkpoint of a run scored on its config's test split.

Loads the test split once, then for each numbered checkpoint folder under ``<run>/checkpoints``
predicts the test images and computes the depth metrics (median scaling; with the stereo scale too
for a stereo-trained model). Prints a progress line per checkpoint on stderr and one JSON line of
figures on stdout: per step abs_rel and δ1 (and their stereo-scaled values).

    python bench/checkpoint_curve.py --run=runs/drive
    python bench/checkpoint_curve.py --run=runs/drive --split=train   # over-fitting: training frames

``--split=train`` needs ground truth on the training split (the shared drive has lidar only on its
validation frames; point data.root at a drive with ``proj_depth`` or Velodyne scans for it).
Without it, over-fitting shows in the training objective itself:

    python bench/checkpoint_curve.py --run=runs/drive --objective

adds, per checkpoint, the objective's terms (running statistics, no augmentation) averaged over
every training sample and every validation sample: a loss that keeps falling on the training
frames while it stalls or rises on the held-out ones is a model learning its frames by heart.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmdepth_jax import config_base, system, weights  # noqa: E402
from fmdepth_jax.evaluation import run as eval_run  # noqa: E402
from fmdepth_jax.runtime import compiler  # noqa: E402
from fmdepth_jax.train import training  # noqa: E402


def checkpoint_steps(run: pathlib.Path) -> list[int]:
    """The numbered step folders of ``run/checkpoints``, in order."""
    folder = run / "checkpoints"
    if not folder.is_dir():
        raise SystemExit(f"error: {folder} does not exist: --run takes a train.py --workdir")
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a train.py --workdir")
    parser.add_argument("--split", default="test", choices=("test", "train", "val"))
    parser.add_argument(
        "--objective",
        action="store_true",
        help="also the training objective's terms on the train and val splits per checkpoint",
    )
    args = parser.parse_args()
    run = pathlib.Path(args.run)
    config = weights.config_from_json(run / "config.json")
    test = eval_run.collect_test_set(config, args.split)
    gts, images = test["depth_gt"], test["images"][:, 0]
    crop = "garg" if config.data.name.startswith("kitti") else None
    nets = system.build_networks(config)
    scale = config_base.stereo_scale(config) if nets.stereo else None
    curve, start = [], time.time()
    steps = checkpoint_steps(run)
    eval_step = compiler.jit(training.make_eval_step(nets)) if args.objective else None
    # The objective runs every network it trains; the depth table needs DepthNet alone.
    uses_feature = config.train.feature_mode == "joint" or config.loss.use_feature_metric
    needs = ("depth", "pose") + ("feature",) * uses_feature if args.objective else ("depth",)
    for i, step in enumerate(steps):
        with contextlib.redirect_stdout(sys.stderr):  # its report line: stdout is the JSON line
            _, nets, params, stats, _ = weights.load_for_inference(
                run / "checkpoints" / str(step), config, needs=needs
            )
        preds = eval_run.predict_test_depths(nets, params, stats, images, config.eval.batch_size)
        results = eval_run.depth_results(gts, preds, stereo_scale=scale, crop=crop)
        row = {"step": step, "abs_rel": results["median"]["abs_rel"], "a1": results["median"]["a1"]}
        if "stereo_scale" in results:
            row.update(
                stereo_abs_rel=results["stereo_scale"]["abs_rel"],
                stereo_a1=results["stereo_scale"]["a1"],
            )
        if args.objective:
            for split in ("train", "val"):
                with contextlib.redirect_stdout(sys.stderr):
                    terms, _, count = eval_run.split_objective(
                        config, nets, params, stats, split, eval_step=eval_step
                    )
                row[f"{split}_objective"] = {"num_samples": count, **terms}
        curve.append(row)
        print(
            f"checkpoint {i + 1}/{len(steps)} (step {step}): abs_rel {row['abs_rel']:.4f}, δ1 {row['a1']:.3f} "
            f"[{time.time() - start:.0f} s]",
            file=sys.stderr,
            flush=True,
        )
    print(
        json.dumps(
            {"run": str(run), "split": args.split, "num_images": int(len(gts)), "curve": curve}
        )
    )


if __name__ == "__main__":
    main()
