"""The entry points' persistent compilation cache: each program is compiled once per machine.

XLA compiles the train step of the smallest config in minutes on a 2-core CPU, and every entry
point compiles its networks again in each new process. JAX can keep compiled programs on disk
(its persistent compilation cache); ``enable()`` turns it on for train.py, evaluate.py, predict.py
and export.py, in ``<cache>/xla`` where ``<cache>`` is ``$FMDEPTH_CACHE``, else
``$XDG_CACHE_HOME/fmdepth_jax``, else ``~/.cache/fmdepth_jax`` (the folder of decoded video
frames too). A later run of the same program with the same shapes, XLA flags and jax version
loads it in a fraction of a second instead.

``FMDEPTH_COMPILATION_CACHE=0`` turns it off. A cache that jax was already told about
(``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir`` set in the program) is kept as it
is, so a test suite or a cluster's own cache wins. Library code never turns the cache on: a
notebook or another program decides for itself.
"""

from __future__ import annotations

import os
import pathlib
import sys

ENV_SWITCH = "FMDEPTH_COMPILATION_CACHE"
ENV_FOLDER = "FMDEPTH_CACHE"
# Programs that compile faster than this are not worth a disk entry (jax's default is 1 s; the
# evaluation's and the picture's programs take 0.2-1 s each, and add up in every run).
MIN_COMPILE_SECONDS = 0.2
# A bound on the folder: jax evicts the least recently used entries past it. The tiny config's
# programs take about 10 MB, the paper configuration's a few hundred.
MAX_BYTES = 4 * 2**30


def switched_off() -> bool:
    return os.environ.get(ENV_SWITCH, "").strip().lower() in ("0", "false", "no", "off")


def default_folder() -> pathlib.Path:
    """``<cache>/xla`` (module docstring)."""
    if os.environ.get(ENV_FOLDER):
        base = pathlib.Path(os.environ[ENV_FOLDER])
    else:
        home_cache = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
        base = pathlib.Path(home_cache) / "fmdepth_jax"
    return base / "xla"


def enable() -> str | None:
    """Turns the persistent compilation cache on (module docstring) before anything is compiled;
    returns its folder, or None when it is off.

    Before jax is imported this only sets jax's environment variables (``setdefault``: a value the
    user set wins), so that a command that fails on its flags or config does not wait for jax;
    afterwards it sets jax's config, where nothing has set a folder yet."""
    jax = sys.modules.get("jax")
    configured = (
        jax.config.jax_compilation_cache_dir if jax else os.environ.get("JAX_COMPILATION_CACHE_DIR")
    )
    if configured:
        return str(configured)
    if switched_off():
        return None
    target = default_folder()
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: compiling every time is slower, not wrong
        return None
    settings = {
        "jax_compilation_cache_dir": str(target),
        "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_SECONDS,
        "jax_compilation_cache_max_size": MAX_BYTES,
    }
    for name, value in settings.items():
        variable = name.upper()
        if variable in os.environ:
            continue
        if jax:
            jax.config.update(name, value)
        else:
            os.environ[variable] = str(value)
    return str(target)


def folder() -> str | None:
    """The folder jax keeps compiled programs in now, or None (no persistent cache)."""
    import jax  # imported here: this module runs before jax loads and sets what jax reads then

    return jax.config.jax_compilation_cache_dir or None
