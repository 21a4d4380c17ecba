"""Input-pipeline throughput: samples/s of make_dataset with 0 and 2 grain workers.

Sources: the synthetic renderer at 96x320 (rendering is the work), and a synthetic drive exported
in the KITTI raw layout at 192x640 read back by KittiRawSource (PNG decoding + resize to 96x320).
Each figure is measured after warm-up batches, so worker start-up is excluded.
Prints one JSON line.

  PYTHONPATH=. python bench/input_pipeline.py [--batches 8] [--batch_size 2]
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import tempfile
import time

from fmdepth_jax.data import pipeline

HEIGHT, WIDTH = 96, 320


def samples_per_second(source, *, num_workers: int, batches: int, batch_size: int) -> float:
    """Steady-state samples/s of the augmented training pipeline over ``batches`` batches."""
    options = pipeline.PipelineOptions(
        height=HEIGHT,
        width=WIDTH,
        pose_height=HEIGHT,
        pose_width=WIDTH,
        batch_size=batch_size,
        seed=0,
        num_workers=num_workers,
    )
    ds = pipeline.make_dataset(source, options)
    it = iter(ds)
    try:
        for _ in range(max(1, num_workers)):  # warm-up: every worker has started and delivered
            next(it)
        start = time.perf_counter()
        for _ in range(batches):
            next(it)
        elapsed = time.perf_counter() - start
    finally:
        it.close()
    return round(batches * batch_size / elapsed, 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--batch_size", type=int, default=2)
    args = parser.parse_args()
    out: dict = {
        "bench": "input_pipeline",
        "unit": "samples/s",
        "resolution": [HEIGHT, WIDTH],
        "batch_size": args.batch_size,
        "batches_timed": args.batches,
        "read_threads": inspect.signature(pipeline.make_dataset).parameters["read_threads"].default,
        "cpu_count": os.cpu_count(),
    }
    try:
        from fmdepth_jax.data.synthetic import SyntheticSource
    except ImportError as e:
        out["synthetic"] = f"skipped: fmdepth_jax.data.synthetic unavailable ({e})"
    else:
        src = SyntheticSource("train", num_samples=100, height=HEIGHT, width=WIDTH, seed=0)
        out["synthetic"] = {
            f"workers_{n}": samples_per_second(
                src, num_workers=n, batches=args.batches, batch_size=args.batch_size
            )
            for n in (0, 2)
        }
    try:
        from fmdepth_jax.data.kitti import KittiRawSource
        from fmdepth_jax.data.synthetic import export_kitti_layout
    except ImportError as e:
        out["kitti_layout"] = f"skipped: export_kitti_layout or KittiRawSource unavailable ({e})"
    else:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            exported = export_kitti_layout(
                tmp,
                num_train_drives=1,
                num_test_drives=0,
                frames_per_drive=12,
                height=2 * HEIGHT,
                width=2 * WIDTH,
            )
            export_s = time.perf_counter() - start
            src = KittiRawSource(
                exported["root"], exported["train_files"], frame_ids=(0, -1, 1, "s")
            )
            out["kitti_layout"] = {
                "native": [2 * HEIGHT, 2 * WIDTH],
                "num_samples": len(src),
                "export_s": round(export_s, 1),
                **{
                    f"workers_{n}": samples_per_second(
                        src, num_workers=n, batches=args.batches, batch_size=args.batch_size
                    )
                    for n in (0, 2)
                },
            }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
