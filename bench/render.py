"""Speed of the synthetic renderer: milliseconds per rendered view, wall-clock and CPU time.

One world (seed 5) is rendered frame after frame from the left camera, after a first frame that
fills the ray and layout caches (excluded). The renderer is numpy in one thread, so its CPU time is
its cost and the wall-clock time what a training run waits for on a loaded machine. Prints one
JSON line.

  PYTHONPATH=. python bench/render.py [--frames 8] [--height 96] [--width 320]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from fmdepth_jax.data import synthetic


def measure(frames: int, height: int, width: int, seed: int = 5) -> dict:
    """Wall-clock and CPU milliseconds of ``frames`` renders (frames 1.., frame 0 warms up)."""
    world = synthetic.SyntheticWorld(seed, frames + 1)
    world.render(0, "l", height, width)
    wall, cpu = [], []
    for f in range(1, frames + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        world.render(f, "l", height, width)
        wall.append(1e3 * (time.perf_counter() - w0))
        cpu.append(1e3 * (time.process_time() - c0))
    return {
        "bench": "render",
        "unit": "ms per view",
        "resolution": [height, width],
        "frames_timed": frames,
        "wall_median": round(float(np.median(wall)), 2),
        "wall_min": round(min(wall), 2),
        "wall_max": round(max(wall), 2),
        "cpu_median": round(float(np.median(cpu)), 2),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=320)
    args = parser.parse_args(argv)
    out = measure(args.frames, args.height, args.width)
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
