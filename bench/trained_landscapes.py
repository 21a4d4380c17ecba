"""Convergence basins of the photometric and feature-metric losses at trained FeatureNets.

Reads the runs of ``bench/ablation.py`` (``<workdir>/<setting>_seed<N>``, synthetic world) and, for
each FeatureNet setting (``rec``, ``rec_dis``, ``full`` by default) and seed, loads the trained
FeatureNet and sweeps the losses around the true depth and pose of synthetic test pairs
(``analysis.landscape.compare_landscapes``): depth scale and the pose parameters ``ry``, ``tx``,
``tz``, on the textureless pixels (the world's flat-coloured surfaces short of the far plane) and
the textured ones. A basin is the interval around the truth over which the loss falls towards it;
its width is in log s for the depth scale, radians for ``ry`` and metres for ``tx`` / ``tz``.

Prints a table on stderr and one JSON line: per setting, pixel set, perturbation and loss the mean
and standard deviation of the basin width over the seeds (the photometric loss does not depend on
FeatureNet: one value), and how many of the widths are censored (the basin reaches the end of the
swept range, so the width is a lower bound).

    python bench/trained_landscapes.py --workdir=runs/ablation [--settings rec,rec_dis,full]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from fmdepth_jax import config_base, geometry, weights  # noqa: E402
from fmdepth_jax.analysis import landscape  # noqa: E402
from fmdepth_jax.data.synthetic import FAR_DEPTH_M, SyntheticSource  # noqa: E402

SWEEPS = ("depth_scale", "ry", "tx", "tz")
# Feature pixels stay 8 image pixels (4 feature pixels) away from both images' borders, where the
# warp's padding would otherwise shape the curves.
MARGIN = 8


def test_pairs(height: int, width: int, num_pairs: int, seed: int = 0) -> dict:
    """``num_pairs`` (target, next frame) pairs of distinct synthetic test streets with their truth:
    target, source [B,H,W,3] in [0,1], depth [B,H,W], K [B,3,3], T [B,4,4], masks {name: [B,H,W]}."""
    per_world = 4
    src = SyntheticSource(
        "test",
        num_samples=num_pairs * per_world,
        height=height,
        width=width,
        frame_ids=(0, 1),
        frames_per_world=per_world,
        seed=seed,
    )
    samples = [src.load(src[i * per_world]) for i in range(num_pairs)]
    pairs = np.stack([s["images"] for s in samples]).astype(np.float32) / 255.0
    depth = np.stack([s["depth_gt"] for s in samples])
    textureless = np.stack([s["textureless"] for s in samples])
    return {
        "target": pairs[:, 0],
        "source": pairs[:, 1],
        "depth": depth,
        "K": geometry.scale_intrinsics(np.stack([s["K_norm"] for s in samples]), height, width),
        "T": np.stack([s["poses_gt"][0] for s in samples]),
        "masks": {
            "textureless": textureless & (depth < FAR_DEPTH_M),
            "textured": ~textureless,
        },
    }


def basin_widths(run: Path, pairs: dict, grids: dict) -> dict:
    """{(perturbation, pixels, loss): (width, censored)} of one run's trained FeatureNet."""
    config = weights.config_from_json(run / "config.json")
    checkpoint = run / "checkpoints" / str(config.train.num_steps)
    _, nets, params, stats, _ = weights.load_for_inference(
        checkpoint, config, needs=("depth", "feature")
    )
    phi = landscape.feature_extractor(
        nets.feature, {"params": params["feature"], "batch_stats": stats["feature"]}
    )
    results = landscape.compare_landscapes(
        pairs["target"],
        pairs["source"],
        pairs["depth"],
        pairs["K"],
        pairs["T"],
        pairs["masks"],
        {"feature_metric": phi},
        params=SWEEPS[1:],
        margin=MARGIN,
        **grids,
    )
    return {
        (r["perturbation"], r["pixels"], r["loss"]): (r["width"], bool(r["censored"]))
        for r in landscape.basin_table(results)
    }


def summarise(widths_by_setting: dict[str, list[dict]]) -> dict:
    """{setting: {pixels: {perturbation: {loss: {"mean", "std", "n", "censored"}}}}}."""
    out: dict = {}
    for setting, runs in widths_by_setting.items():
        for key in runs[0]:
            perturbation, pixels, loss = key
            values = [r[key][0] for r in runs]
            out.setdefault(setting, {}).setdefault(pixels, {}).setdefault(perturbation, {})[
                loss
            ] = {
                "mean": round(statistics.fmean(values), 4),
                "std": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
                "n": len(values),
                "censored": sum(r[key][1] for r in runs),
            }
    return out


def table(summary: dict) -> str:
    lines = [f"{'setting':<10}{'pixels':<13}{'sweep':<13}{'photometric':>16}{'feature-metric':>22}"]
    for setting, by_pixels in summary.items():
        for pixels, by_sweep in by_pixels.items():
            for sweep, by_loss in by_sweep.items():
                ph, fm = by_loss["photometric"], by_loss["feature_metric"]
                lines.append(
                    f"{setting:<10}{pixels:<13}{sweep:<13}{ph['mean']:>15.4f}{_mark(ph)}"
                    f"{fm['mean']:>13.4f}{_mark(fm)} ± {fm['std']:.4f}"
                )
    lines.append("+: at least one seed's basin reaches the end of the sweep (a lower bound)")
    return "\n".join(lines)


def _mark(cell: dict) -> str:
    return "+" if cell["censored"] else " "


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="bench/ablation.py's --workdir")
    parser.add_argument("--settings", default="rec,rec_dis,full")
    parser.add_argument("--pairs", type=int, default=8, help="test pairs (distinct streets)")
    parser.add_argument("--rotation", type=float, default=0.2, help="ry swept over +-this (rad)")
    parser.add_argument(
        "--translation", type=float, default=2.0, help="tx, tz swept over +-this (m)"
    )
    args = parser.parse_args()
    workdir = Path(args.workdir)
    settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    runs = {
        s: sorted(p for p in workdir.glob(f"{s}_seed*") if (p / "results.json").is_file())
        for s in settings
    }
    missing = [s for s, found in runs.items() if not found]
    if missing:
        raise SystemExit(
            f"error: no finished run of {missing} under {workdir}; run bench/ablation.py "
            f"--workdir={workdir} --settings={','.join(missing)} first"
        )
    d = config_base.load_config(ROOT / "configs" / "synthetic.py").data
    pairs = test_pairs(d.height, d.width, args.pairs)
    grids = {
        "log_scales": landscape.log_scale_grid(0.5, 2.0, 33),
        "rotation_offsets": landscape.offset_grid(-args.rotation, args.rotation, 33),
        "translation_offsets": landscape.offset_grid(-args.translation, args.translation, 33),
    }
    for name, mask in pairs["masks"].items():
        print(f"{name}: {mask.mean():.1%} of the pixels of {args.pairs} pairs", file=sys.stderr)
    widths: dict[str, list[dict]] = {}
    total, start = sum(len(v) for v in runs.values()), time.time()
    for setting, folders in runs.items():
        for folder in folders:
            # the loader's report of what it filled goes with the progress: stdout is the JSON line
            with contextlib.redirect_stdout(sys.stderr):
                widths.setdefault(setting, []).append(basin_widths(folder, pairs, grids))
            done = sum(len(v) for v in widths.values())
            eta = (time.time() - start) / done * (total - done)
            print(
                f"[landscapes] {done}/{total}: {folder.name}, ETA {eta:.0f} s",
                file=sys.stderr,
                flush=True,
            )
    summary = summarise(widths)
    print(table(summary), file=sys.stderr)
    print(
        json.dumps(
            {
                "bench": "trained_landscapes",
                "workdir": str(workdir),
                "pairs": args.pairs,
                "margin_pixels": MARGIN,
                "sweeps": {
                    "log_depth_scale": [-0.693, 0.693],
                    "ry_rad": args.rotation,
                    "t_m": args.translation,
                },
                "seeds": {s: [f.name for f in folders] for s, folders in runs.items()},
                "pixel_fraction": {k: round(float(m.mean()), 4) for k, m in pairs["masks"].items()},
                "widths": summary,
            }
        )
    )


if __name__ == "__main__":
    main()
