"""What the entry points (train.py, evaluate.py, predict.py) share: how they fail.

- A user error (``fmdepth_jax.runtime.errors.USER_ERRORS``: a bad flag, config value, file or checkpoint)
  prints one ``error: ...`` line on stderr and exits with status 1, without a traceback.
- Ctrl-C prints one line and exits with 130; train.py's run stopped by SIGTERM / SIGINT (saved,
  resumable) exits with 143 / 130 (128 + the signal's number), so a scheduler can tell "preempted"
  from "done" (0).
- ``--debug`` (or the environment variable ``FMDEPTH_DEBUG=1``) shows the traceback instead.

``--config`` overrides are checked against the config file before absl parses them, so an unknown
field is named with its full path and the fields that do exist.
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
from collections.abc import Callable, Sequence

from absl import app, flags

from fmdepth_jax.runtime import errors

EXIT_ERROR = 1
EXIT_INTERRUPTED = 128 + signal.SIGINT  # 130, as a shell reports a process that Ctrl-C ended

_DEBUG = flags.DEFINE_bool(
    "debug",
    False,
    "Show the Python traceback of a user error (a bad flag, "
    "config, file or checkpoint) instead of the one-line message; also "
    "FMDEPTH_DEBUG=1.",
)


def exit_status_for_signal(signal_name: str) -> int:
    """128 + the signal's number (143 for SIGTERM, 130 for SIGINT), as shells report it."""
    return 128 + int(signal.Signals[signal_name])


def debug_requested(argv: Sequence[str]) -> bool:
    return os.environ.get("FMDEPTH_DEBUG", "").strip().lower() not in (
        "",
        "0",
        "false",
        "no",
        "off",
    ) or any(
        a.lstrip("-") in ("debug", "debug=true", "debug=True", "debug=1", "debug=t", "debug=yes")
        for a in argv
    )


def define_model_flags():
    """(--config, --checkpoint) of the scripts that load a trained model (predict.py, export.py):
    the config defaults to the run's config.json, the weights are any form of fmdepth_jax.weights."""
    from ml_collections import config_flags

    config = config_flags.DEFINE_config_file(
        "config",
        None,
        "Model config file[:variant]; default: the run folder's config.json.",
        lock_config=True,
    )
    checkpoint = flags.DEFINE_string(
        "checkpoint",
        None,
        "The model: a run folder, its checkpoints/ folder, a "
        "checkpoints/<step> folder, a converted .msgpack, or the authors' / "
        "Monodepth2's PyTorch weights (fmdepth_jax.weights).",
    )
    return config, checkpoint


def run(main: Callable[[list[str]], None], argv: Sequence[str] | None = None) -> None:
    """``absl.app.run(main)`` with the failure behaviour of the module docstring."""
    argv = list(sys.argv if argv is None else argv)
    debug = debug_requested(argv)
    try:
        problem = config_flag_problem(argv)
        if problem:
            fail(problem)
        app.run(main, argv=argv)
    except KeyboardInterrupt:
        if debug:
            raise
        fail(
            "interrupted (Ctrl-C); a training run resumes from its last checkpoint when the same "
            "command is run again",
            EXIT_INTERRUPTED,
        )
    except errors.USER_ERRORS as error:
        if debug:
            raise
        fail(str(error))


def fail(message: str, status: int = EXIT_ERROR) -> None:
    """Prints ``error: message`` on stderr and exits with ``status``."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    raise SystemExit(status)


# ----------------------------------------------------------------------------------------------
# --config and its overrides, checked before absl sees them
# ----------------------------------------------------------------------------------------------
def _flag_values(argv: Sequence[str], name: str) -> list[tuple[str, str | None]]:
    """``(flag name, value or None)`` of every ``--name`` / ``--name.sub`` occurrence in argv."""
    found = []
    args = list(argv[1:])
    for i, arg in enumerate(args):
        if arg == "--":
            break
        if not arg.startswith(("--", "-")):
            continue
        key, eq, value = arg.lstrip("-").partition("=")
        if key.startswith("no") and key[2:].startswith(f"{name}."):  # --noconfig.a.b (a false bool)
            key = key[2:]
        if key == name or key.startswith(f"{name}."):
            if not eq:
                value = args[i + 1] if key == name and i + 1 < len(args) else None
            found.append((key, value))
    return found


def config_flag_problem(argv: Sequence[str]) -> str | None:
    """A one-line description of what is wrong with ``--config`` and its overrides, or None.

    The config file must exist and load; every ``--config.a.b`` override must name a field of it.
    """
    specs = [value for key, value in _flag_values(argv, "config") if key == "config" and value]
    if not specs:
        return None
    spec = specs[-1]
    path = spec.partition(":")[0]
    if not pathlib.Path(path).is_file():
        shipped = pathlib.Path(__file__).resolve().parents[1] / "configs"
        names = sorted(p.name for p in shipped.glob("*.py")) if shipped.is_dir() else []
        listing = f"; the repository's configs/ holds {', '.join(names)}" if names else ""
        return f"--config={spec}: no config file {path} (looked from {os.getcwd()}){listing}"
    from fmdepth_jax import config_base

    try:
        config = config_base.load_config(spec)
    except Exception as error:  # the user's config file: any failure in it is theirs to fix
        return f"--config={spec}: the config file fails to load ({errors.first_line(error)})"
    for key, _ in _flag_values(argv, "config"):
        if key == "config":
            continue
        problem = _missing_field(config, key[len("config.") :])
        if problem:
            return f"--{key}: {problem} (in {spec})"
    return None


def _missing_field(config, dotted: str) -> str | None:
    """What is missing on the path ``a.b.c`` of a ConfigDict, or None when it exists."""
    import ml_collections

    node = config
    parts = dotted.split(".")
    for depth, part in enumerate(parts):
        where = ".".join(parts[:depth]) or "the config"
        if not isinstance(node, (ml_collections.ConfigDict, dict)):
            return f"{where} is a value ({type(node).__name__}), not a group of fields"
        if part not in node:
            fields = ", ".join(sorted(node.keys()))
            return f"{where} has no field {part!r}; its fields are {fields}"
        node = node[part]
    return None
