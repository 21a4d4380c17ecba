"""Depth error over training: every checkpoint of a run scored on its config's test split.

Loads the test split once, then for each numbered checkpoint folder under ``<run>/checkpoints``
predicts the test images and computes the depth metrics (median scaling; with the stereo scale too
for a stereo-trained model). Prints a progress line per checkpoint on stderr and one JSON line of
figures on stdout: per step abs_rel and δ1 (and their stereo-scaled values).

    python bench/checkpoint_curve.py --run=runs/drive
    python bench/checkpoint_curve.py --run=runs/drive --split=train   # over-fitting: training frames

``--split=train`` needs ground truth on the training split (the shared drive has lidar only on its
validation frames; point data.root at a drive with ``proj_depth`` or Velodyne scans for it).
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
    for i, step in enumerate(steps):
        with contextlib.redirect_stdout(sys.stderr):  # its report line: stdout is the JSON line
            _, nets, params, stats, _ = weights.load_for_inference(
                run / "checkpoints" / str(step), config
            )
        preds = eval_run.predict_test_depths(nets, params, stats, images, config.eval.batch_size)
        results = eval_run.depth_results(gts, preds, stereo_scale=scale, crop=crop)
        row = {"step": step, "abs_rel": results["median"]["abs_rel"], "a1": results["median"]["a1"]}
        if "stereo_scale" in results:
            row.update(
                stereo_abs_rel=results["stereo_scale"]["abs_rel"],
                stereo_a1=results["stereo_scale"]["a1"],
            )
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
