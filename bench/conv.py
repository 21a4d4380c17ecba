"""Benchmark of fmdepth_jax.models.ops.conv against lax.conv_general_dilated, layer by layer.

For convolution shapes of the paper's networks at 192x640 (ResNet-50 encoder layers and decoder
layers, 6 images: a batch of 2 with 3 frames), the GFLOP/s of the forward pass, of the input
gradient and of the kernel gradient, each jitted alone: plain lax compiled with XLA's default
options (``lax_xla_options``), plain lax and the module (its 1x1 matmul path) compiled with the
options of ``fmdepth_jax.runtime.compiler``. Prints one JSON line: per layer, the three rates of each and
the speed-ups on forward + backward (``speedup``: module against lax, both with the library's
options; ``speedup_vs_xla_options``: module against lax with XLA's defaults).

    python bench/conv.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from networks import time_compiled  # noqa: E402  (bench/networks.py)

from fmdepth_jax.models.ops import conv  # noqa: E402
from fmdepth_jax.runtime import compiler  # noqa: E402

LAYOUT = ("NHWC", "HWIO", "NHWC")

# (name, height, width, Cin, Cout, kernel, stride) for 6 images of 192x640
LAYERS = [
    ("stem 7x7/2", 192, 640, 3, 64, 7, 2),
    ("layer1 1x1 256->64", 48, 160, 256, 64, 1, 1),
    ("layer1 3x3 64", 48, 160, 64, 64, 3, 1),
    ("layer1 1x1 64->256", 48, 160, 64, 256, 1, 1),
    ("layer2 3x3 128", 24, 80, 128, 128, 3, 1),
    ("layer3 3x3 256", 12, 40, 256, 256, 3, 1),
    ("layer3 1x1 1024->256", 12, 40, 1024, 256, 1, 1),
    ("decoder 3x3 64->32", 96, 320, 64, 32, 3, 1),
    ("decoder 3x3 16 full res", 192, 640, 16, 16, 3, 1),
]


def rates(conv_fn, x, w, dy, stride, pads, repeats):
    """GFLOP/s of forward, input gradient and kernel gradient of conv_fn(x, w)."""
    f = lambda x, w: conv_fn(x, w, (stride, stride), pads, dimension_numbers=LAYOUT)
    flops = 2.0 * dy.size * w.shape[0] * w.shape[1] * w.shape[2]
    input_grad = lambda x, w, dy: jax.vjp(lambda x: f(x, w), x)[1](dy)[0]
    kernel_grad = lambda x, w, dy: jax.vjp(lambda w: f(x, w), w)[1](dy)[0]
    t = [
        time_compiled(fn, args, repeats, warmup=1)["ms"] / 1e3
        for fn, args in ((f, (x, w)), (input_grad, (x, w, dy)), (kernel_grad, (x, w, dy)))
    ]
    return [round(flops / s / 1e9, 1) for s in t], sum(t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--images", type=int, default=6)
    args = parser.parse_args()
    layers = []
    key = jax.random.PRNGKey(0)
    for name, h, w_, ci, co, k, s in LAYERS:
        x = jax.random.normal(key, (args.images, h, w_, ci))
        w = jax.random.normal(key, (k, k, ci, co)) / np.sqrt(k * k * ci)
        pads = [(k // 2, k // 2)] * 2
        y = lax.conv_general_dilated(x, w, (s, s), pads, dimension_numbers=LAYOUT)
        dy = jax.random.normal(key, y.shape)
        with compiler.xla_defaults():
            plain_rates, plain_s = rates(lax.conv_general_dilated, x, w, dy, s, pads, args.repeats)
        lax_rates, lax_s = rates(lax.conv_general_dilated, x, w, dy, s, pads, args.repeats)
        ours_rates, ours_s = rates(conv.conv_general_dilated, x, w, dy, s, pads, args.repeats)
        layers.append(
            {
                "layer": name,
                "lax_xla_options_gflops_fwd_dx_dw": plain_rates,
                "lax_gflops_fwd_dx_dw": lax_rates,
                "module_gflops_fwd_dx_dw": ours_rates,
                "speedup": round(lax_s / ours_s, 2),
                "speedup_vs_xla_options": round(plain_s / ours_s, 2),
            }
        )
        print(
            f"{name}: lax (XLA options) {plain_rates} lax {lax_rates} module {ours_rates} GFLOP/s",
            file=sys.stderr,
            flush=True,
        )
    print(
        json.dumps(
            {
                "bench": "conv",
                "device": jax.devices()[0].device_kind,
                "images": args.images,
                "compiler_options": compiler.OPTIONS,
                "layers": layers,
            }
        )
    )


if __name__ == "__main__":
    main()
