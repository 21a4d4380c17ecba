"""The XLA compiler options of every function the library compiles, and ``jit`` that applies them.

XLA's flags are experimental and move between releases, so they live here and nowhere else.

``OPTIONS`` turns off XLA:CPU's YNNPACK fusions (``xla_cpu_experimental_ynn_fusion_type`` empty),
which jaxlib 0.10 uses by default for dots, convolutions and reductions. On the project's 2-core
x86 CPU they made the networks' convolutions and their gradients several times slower than XLA's
own kernels (scratch microbenchmarks at the paper's shapes, milliseconds with / without YNNPACK:
1x1 256->64 convolution at 6x48x160 forward 55 / 10, kernel gradient 226 / 63; 3x3 513->256 at
2x48x160 kernel gradient 970 / 383; the 7x7 stem's kernel gradient 214 / 76) and the objective's
channel reductions slower too; the paper configuration's train step ran 1.09x faster without them
in one process (``bench/train_step.py``). The option names the CPU compiler; other backends ignore
it.

``jit`` is ``jax.jit`` with ``OPTIONS`` merged into ``compiler_options`` (explicit ones win). Set
the environment variable ``FMDEPTH_XLA_DEFAULTS=1`` (read when a function is jitted) to compile
with XLA's defaults instead, e.g. when a jaxlib no longer knows the option; ``xla_defaults()`` does
the same for the functions jitted inside the block (benchmarks use it for their baselines).
"""

from __future__ import annotations

import contextlib
import functools
import os

import jax

OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
ENV_DEFAULTS = "FMDEPTH_XLA_DEFAULTS"

_defaults_forced = False


def options() -> dict[str, str]:
    """The compiler options ``jit`` adds now: ``OPTIONS``, or none under the switches above."""
    if _defaults_forced or os.environ.get(ENV_DEFAULTS, "") not in ("", "0"):
        return {}
    return dict(OPTIONS)


@contextlib.contextmanager
def xla_defaults():
    """Functions jitted by ``jit`` inside the block compile with XLA's default options."""
    global _defaults_forced
    previous, _defaults_forced = _defaults_forced, True
    try:
        yield
    finally:
        _defaults_forced = previous


def jit(fun=None, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiling with ``options()``; also usable as a decorator
    (``@compiler.jit`` or ``functools.partial(compiler.jit, static_argnames=...)``)."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    merged = dict(options(), **(kwargs.pop("compiler_options", None) or {}))
    return jax.jit(fun, compiler_options=merged or None, **kwargs)
