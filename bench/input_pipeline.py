"""Input-pipeline throughput on real KITTI JPEG frames: samples/s and samples per CPU-second.

The source is ``configs/kitti_drive.py``'s (the shared drive 2011_09_26_drive_0005, colour stereo
JPEGs of 1242x375, its train split) at the paper's MS setting: frame ids (0, -1, 1, 's'), images and
pose inputs at 192x640, flip and colour jitter on. For 0, 1 and 2 grain worker processes the
augmented training stream is read for ``--warmup`` batches (worker start-up, first decodes), then
``--batches`` batches are timed. Samples per CPU-second divides the samples by the user + system CPU
seconds that this process and every process below it (grain's workers) spent in the timed batches,
read from /proc: a figure that does not depend on how many cores the host has, which is what a
projection to a larger host needs. ``--synthetic`` adds the procedural source at 96x320 (its cost
is rendering). Prints one JSON line; exits 2 without the shared drive.

  python bench/input_pipeline.py [--batches 20 --warmup 3 --batch_size 4 --workers 0,1,2]
      [--height 192 --width 640] [--cv2_threads N] [--half_size_jpeg] [--synthetic]
  python bench/input_pipeline.py --stages [--height 192 --width 640]
  python bench/input_pipeline.py --decode_check 96x320

``--stages`` prints instead the CPU milliseconds of each stage of one sample (``stage_profile``);
``--decode_check HxW`` how far half-size JPEG decoding lands from the full decode at that size,
beside how far bilinear resizing lands from area resizing (``decode_check``).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from fmdepth_jax import data  # noqa: E402
from fmdepth_jax.config_base import load_config  # noqa: E402
from fmdepth_jax.data import pipeline  # noqa: E402

CONFIG = "configs/kitti_drive.py:ms"
FRAME_IDS = (0, -1, 1, "s")
_TICKS = os.sysconf("SC_CLK_TCK")


def _stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (which may hold spaces), or None for a
    process that has gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()


def tree_cpu_seconds() -> float:
    """User + system CPU seconds of this process, its live descendants and the children they reaped.

    ``getrusage(RUSAGE_CHILDREN)`` counts a child only once it has exited and been waited for, while
    grain's workers live through the timed batches: their CPU is read from /proc instead. Fields
    (after the name): 1 ppid, 11-12 utime/stime, 13-14 cutime/cstime of reaped children."""
    parents: dict[int, int] = {}
    stats: dict[int, list[str]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            fields = _stat_fields(int(name))
            if fields is not None:
                parents[int(name)], stats[int(name)] = int(fields[1]), fields
    root = os.getpid()
    ticks = 0
    for pid, fields in stats.items():
        p = pid
        while p not in (root, 0, 1) and p in parents:
            p = parents[p]
        if p == root:
            ticks += sum(int(v) for v in fields[11:15])
    return ticks / _TICKS


def _own_cpu_seconds() -> float:
    """User + system CPU seconds of this process's threads alone."""
    t = os.times()
    return t.user + t.system


def drive_config(height: int, width: int):
    """The kitti_drive config at ``height`` x ``width`` for images and pose inputs, MS frames."""
    config = load_config(CONFIG)
    config.data.height, config.data.width = height, width
    config.data.pose_height, config.data.pose_width = height, width
    config.data.frame_ids = FRAME_IDS
    config.data.augment = True
    return config


def measure(source, options: pipeline.PipelineOptions, *, warmup: int, batches: int) -> dict:
    """Steady-state figures of ``make_dataset(source, options)`` over ``batches`` batches."""
    it = iter(pipeline.make_dataset(source, options))
    try:
        for _ in range(warmup + options.num_workers):  # every worker has started and delivered
            next(it)
        cpu0, own0, wall0 = tree_cpu_seconds(), _own_cpu_seconds(), time.perf_counter()
        for _ in range(batches):
            next(it)
        wall, cpu = time.perf_counter() - wall0, tree_cpu_seconds() - cpu0
        own = _own_cpu_seconds() - own0
    finally:
        it.close()
    samples = batches * options.batch_size
    return {
        "samples_per_s": round(samples / wall, 2),
        "samples_per_cpu_s": round(samples / cpu, 2),
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "cpu_s_this_process": round(own, 2),
    }


def kitti_block(args) -> dict:
    config = drive_config(args.height, args.width)
    source = data.make_source(config.data, "train")
    out = {"config": CONFIG, "num_samples": len(source), "frame_ids": list(FRAME_IDS)}
    for n in args.workers:
        options = pipeline.PipelineOptions.from_data(
            config.data,
            batch_size=args.batch_size,
            seed=0,
            augment=True,
            num_workers=n,
            opencv_threads=args.cv2_threads,
            half_size_jpeg=args.half_size_jpeg,
        )
        out[f"workers_{n}"] = measure(source, options, warmup=args.warmup, batches=args.batches)
    return out


def synthetic_block(args) -> dict:
    from fmdepth_jax.data.synthetic import SyntheticSource

    height, width = 96, 320
    source = SyntheticSource("train", num_samples=100, height=height, width=width, seed=0)
    out: dict = {"resolution": [height, width]}
    for n in args.workers:
        options = pipeline.PipelineOptions(
            height=height,
            width=width,
            pose_height=height,
            pose_width=width,
            batch_size=args.batch_size,
            num_workers=n,
            opencv_threads=args.cv2_threads,
        )
        out[f"workers_{n}"] = measure(source, options, warmup=args.warmup, batches=args.batches)
    return out


def stage_profile(source, height: int, width: int, *, repeats: int = 10) -> dict:
    """CPU milliseconds of each stage for one sample (four frames) of ``source``, in this process:
    decoding (``source.load``), decoding + resizing (``LoadAndResize``, pose size = image size),
    ``finalize_sample`` with flip and colour jitter and with the flip alone, and each jitter
    operation on the sample's resized frames."""
    record = source[0]
    load = pipeline.LoadAndResize(source, height, width, height, width)
    element = load.map(0)
    frames = element["images"].astype(np.float32) / np.float32(255.0)
    params = pipeline.JitterParams(brightness=1.1, contrast=1.1, saturation=1.1, hue=0.05)

    def cpu_ms(fn) -> float:
        fn()
        start = time.process_time()
        for _ in range(repeats):
            fn()
        return round(1000 * (time.process_time() - start) / repeats, 2)

    return {
        "decode": cpu_ms(lambda: source.load(record)),
        "decode_and_resize": cpu_ms(lambda: load.map(0)),
        "finalize_flip_jitter": cpu_ms(lambda: pipeline.finalize_sample(element, True, params)),
        "finalize_flip": cpu_ms(lambda: pipeline.finalize_sample(element, True, None)),
        "brightness": cpu_ms(lambda: pipeline.adjust_brightness(frames, 1.1)),
        "contrast": cpu_ms(lambda: pipeline.adjust_contrast(frames, 1.1)),
        "saturation": cpu_ms(lambda: pipeline.adjust_saturation(frames, 1.1)),
        "hue": cpu_ms(lambda: pipeline.adjust_hue(frames, 0.05)),
    }


def decode_check(root: str, height: int, width: int) -> dict:
    """How far OpenCV's half-size JPEG decoding (``IMREAD_REDUCED_COLOR_2``, then area resizing to
    ``height`` x ``width``) lands from the pipeline's full decode + area resize, beside how far
    bilinear resizing lands from area resizing, over every JPEG of the drive (mean and max absolute
    difference in [0,1] units); and the CPU milliseconds per frame of each way."""
    paths = sorted(glob.glob(os.path.join(root, "*", "*", "image_0[23]", "data", "*.jpg")))
    diffs = {"reduced_decode": [], "bilinear_resize": []}
    maxima = dict.fromkeys(diffs, 0.0)
    cpu = {"full_decode_area": 0.0, "reduced_decode_area": 0.0}
    for path in paths:
        start = time.process_time()
        full = cv2.resize(cv2.imread(path), (width, height), interpolation=cv2.INTER_AREA)
        middle = time.process_time()
        half = cv2.imread(path, cv2.IMREAD_REDUCED_COLOR_2)
        reduced = cv2.resize(half, (width, height), interpolation=cv2.INTER_AREA)
        cpu["full_decode_area"] += middle - start
        cpu["reduced_decode_area"] += time.process_time() - middle
        bilinear = cv2.resize(cv2.imread(path), (width, height), interpolation=cv2.INTER_LINEAR)
        for key, other in (("reduced_decode", reduced), ("bilinear_resize", bilinear)):
            d = np.abs(other.astype(np.float32) - full.astype(np.float32)) / 255.0
            diffs[key].append(float(d.mean()))
            maxima[key] = max(maxima[key], float(d.max()))
    out: dict = {"frames": len(paths), "size": [height, width]}
    for key in diffs:
        out[key] = {
            "mean_abs": round(float(np.mean(diffs[key])), 5),
            "max_abs": round(maxima[key], 4),
        }
    out["cpu_ms_per_frame"] = {k: round(1000 * v / max(1, len(paths)), 2) for k, v in cpu.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument(
        "--workers", type=lambda s: [int(v) for v in s.split(",")], default=[0, 1, 2]
    )
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument(
        "--cv2_threads",
        type=int,
        default=pipeline.OPENCV_THREADS,
        help="OpenCV threads of each reading process (PipelineOptions.opencv_threads; "
        "0: none, -1: OpenCV's default of one per core)",
    )
    parser.add_argument("--synthetic", action="store_true", help="add the synthetic source")
    parser.add_argument(
        "--half_size_jpeg",
        action="store_true",
        help="PipelineOptions.half_size_jpeg (only takes effect at sizes up to half of 375x1242)",
    )
    parser.add_argument(
        "--stages", action="store_true", help="only the CPU milliseconds of each stage of a sample"
    )
    parser.add_argument(
        "--decode_check",
        type=lambda s: [int(v) for v in s.split("x")],
        default=None,
        metavar="HxW",
        help="only compare half-size JPEG decoding with the full decode at HxW (e.g. 96x320)",
    )
    args = parser.parse_args()
    root = drive_config(args.height, args.width).data.root
    if not os.path.isdir(root):
        print(
            f"input_pipeline: the shared KITTI drive {os.path.abspath(root)} is absent; set "
            "FMDEPTH_SHARED_DATA to the folder that holds kitti_raw_0005",
            file=sys.stderr,
        )
        sys.exit(2)
    if args.decode_check:
        cv2.setNumThreads(args.cv2_threads)  # CPU per frame as a reading process spends it
        print(
            json.dumps(
                {"bench": "input_pipeline.decode_check", **decode_check(root, *args.decode_check)}
            )
        )
        return
    if args.stages:
        cv2.setNumThreads(args.cv2_threads)
        source = data.make_source(drive_config(args.height, args.width).data, "train")
        stages = stage_profile(source, args.height, args.width)
        print(json.dumps({"bench": "input_pipeline.stages", "unit": "CPU ms per sample", **stages}))
        return
    defaults = pipeline.PipelineOptions(
        height=1, width=1, pose_height=1, pose_width=1, batch_size=1
    )
    out: dict = {
        "bench": "input_pipeline",
        "resolution": [args.height, args.width],
        "batch_size": args.batch_size,
        "warmup_batches": args.warmup,
        "batches_timed": args.batches,
        "half_size_jpeg": args.half_size_jpeg,
        "read_threads": defaults.read_threads,
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(v, 2) for v in os.getloadavg()],
    }
    out["kitti_drive"] = kitti_block(args)
    out["cv2_threads"] = cv2.getNumThreads()  # as make_dataset set it for this process's reads
    if args.synthetic:
        out["synthetic"] = synthetic_block(args)
    out["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
