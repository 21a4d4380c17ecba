"""CPU time of one epoch of the main job's training samples, with and without the view cache.

The main job (configs/synthetic.py) draws its 4000 training samples in a shuffled order; each
renders four views (target, previous and next frame, stereo partner), so every left view is asked
for three times. ``SyntheticSource`` keeps rendered views (``view_cache_bytes``); this loads the same
shuffled samples from a source without the cache and from one with it, in one process, one after
the other, and prints one JSON line: CPU seconds, renders and the cache's bytes for each.

    PYTHONPATH=. python bench/synthetic_epoch.py [--samples 4000] [--config configs/synthetic.py]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fmdepth_jax import config_base
from fmdepth_jax.data import make_source, synthetic
from fmdepth_jax.data.synthetic import source as synthetic_source


def load_all(source, order) -> dict:
    """Loads ``source``'s samples in ``order``: CPU seconds, wall seconds and renders."""
    renders = [0]
    render = synthetic.SyntheticWorld.render

    def counted(self, *args, **kwargs):
        renders[0] += 1
        return render(self, *args, **kwargs)

    synthetic.SyntheticWorld.render = counted
    try:
        cpu, wall = time.process_time(), time.perf_counter()
        for i in order:
            source.load(source[int(i)])
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        synthetic.SyntheticWorld.render = render
    return {
        "cpu_s": round(cpu, 1),
        "wall_s": round(wall, 1),
        "renders": renders[0],
        "ms_per_sample": round(1000 * cpu / len(order), 2),
        "cache_mb": round(source._views._bytes / 2**20),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/synthetic.py")
    parser.add_argument(
        "--samples", type=int, default=0, help="first N of the shuffled epoch (0: all)"
    )
    args = parser.parse_args()
    data = config_base.load_config(args.config).data
    order = np.random.default_rng(0).permutation(data.num_train)
    order = order[: args.samples] if args.samples else order
    out = {
        "bench": "synthetic_epoch",
        "config": args.config,
        "resolution": [data.height, data.width],
        "frame_ids": list(map(str, data.frame_ids)),
        "samples": len(order),
    }
    without = make_source(data, "train")
    without._views = synthetic_source._ViewCache(0)  # as view_cache_bytes=0
    out["without_cache"] = load_all(without, order)
    synthetic_source._cached_world.cache_clear()  # the second pass builds its streets again, as the first did
    out["with_cache"] = load_all(make_source(data, "train"), order)
    out["cpu_ratio"] = round(out["with_cache"]["cpu_s"] / out["without_cache"]["cpu_s"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
