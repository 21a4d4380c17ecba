"""What the entry points (train.py, evaluate.py, predict.py, export.py) share: their common flags,
how they start, and how they fail.

Each script defines its flags and calls ``run(main, required=...)``. Before ``main``:

- ``--help`` lists the script's own flags and the shared ones (``--config``, ``--checkpoint``,
  ``--print_config``, ``--debug``), each with its one line of help;
- ``--print_config`` prints the resolved config (the file, its variant and every ``--config.*``
  override; without ``--config``, the run's ``config.json``) as JSON and exits;
- a missing required flag is one line;
- XLA's compilations get announced and Ctrl-C during them acts at once
  (``fmdepth_jax.runtime.compile_watch``), and compiled programs are kept on disk
  (``fmdepth_jax.runtime.compile_cache``); XLA's own C++ log lines (its "Very slow compile?" alarm
  among them) are off unless ``--debug`` or ``TF_CPP_MIN_LOG_LEVEL`` says otherwise.

Failures:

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

import contextlib
import json
import os
import pathlib
import signal
import sys
from collections.abc import Callable, Iterator, Sequence

import ml_collections
from absl import app, flags
from ml_collections import config_flags

from fmdepth_jax import config_base
from fmdepth_jax.runtime import compile_cache, compile_watch, errors

EXIT_ERROR = 1
EXIT_INTERRUPTED = 128 + signal.SIGINT  # 130, as a shell reports a process that Ctrl-C ended

_DEBUG = flags.DEFINE_bool(
    "debug",
    False,
    "Show the Python traceback of a user error (a bad flag, "
    "config, file or checkpoint) instead of the one-line message; also "
    "FMDEPTH_DEBUG=1.",
)
_PRINT_CONFIG = flags.DEFINE_bool(
    "print_config",
    False,
    "Print the resolved config (the --config file, its variant and every --config.* override; "
    "without --config, the run's config.json) as JSON and exit.",
)
#: Flags of this module that every script's --help lists with its own.
SHARED_FLAGS = ("config", "checkpoint", "print_config", "debug")
#: Config fields that fix the networks' shapes: a checkpoint fits only a config that agrees on them.
ARCHITECTURE_FIELDS = (
    "model.",
    "data.height",
    "data.width",
    "data.pose_height",
    "data.pose_width",
    "data.frame_ids",
    "train.feature_mode",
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


def define_config_flag(help_text: str):
    """``--config=FILE[:variant]`` with ``--config.a.b=value`` overrides (ml_collections)."""
    return config_flags.DEFINE_config_file("config", None, help_text, lock_config=True)


def define_model_flags():
    """(--config, --checkpoint) of the scripts that load a trained model (predict.py, export.py):
    the config defaults to the run's config.json, the weights are any form of fmdepth_jax.weights."""
    config = define_config_flag(
        "Model config file[:variant]; default: the run folder's config.json."
    )
    checkpoint = flags.DEFINE_string(
        "checkpoint",
        None,
        "The model (required): a run folder, its checkpoints/ folder, a "
        "checkpoints/<step> folder, a converted .msgpack, or the authors' / "
        "Monodepth2's PyTorch weights (fmdepth_jax.weights).",
    )
    return config, checkpoint


def no_arguments(argv: Sequence[str]) -> None:
    """Raises a one-line usage error for positional arguments of a script that takes only flags."""
    if len(argv) > 1:
        raise errors.UsageError(
            f"unexpected arguments {' '.join(argv[1:])}; {pathlib.Path(argv[0]).name} takes only "
            f"flags (--help lists them)"
        )


def run(
    main: Callable[[list[str]], None],
    argv: Sequence[str] | None = None,
    *,
    required: Sequence[str] = (),
) -> None:
    """``absl.app.run(main)`` with the start-up and failure behaviour of the module docstring;
    ``required``: the flags without which ``main`` cannot run (``--print_config`` needs none)."""
    argv = list(sys.argv if argv is None else argv)
    debug = debug_requested(argv)
    if (
        not debug
    ):  # read when jaxlib loads: XLA's C++ ERROR lines, its slow-compile alarm among them
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    _list_shared_flags_in_help()
    try:
        problem = config_flag_problem(argv)
        if problem:
            fail(problem)
        app.run(_started(main, required), argv=argv)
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


def _started(main: Callable[[list[str]], None], required: Sequence[str]):
    def started(argv: list[str]) -> None:
        if _PRINT_CONFIG.value:
            print_config()
            return
        missing = [name for name in required if flags.FLAGS[name].value is None]
        if missing:
            flag = flags.FLAGS[missing[0]]
            raise errors.UsageError(f"--{flag.name} is required: {flag.help}")

        compile_cache.enable()
        compile_watch.install_when_jax_loads()
        main(argv)

    return started


def _list_shared_flags_in_help() -> None:
    """absl's --help shows the main module's flags: this module's shared ones become its too."""
    for name in SHARED_FLAGS:
        if name in flags.FLAGS:
            flags.FLAGS.register_key_flag_for_module(sys.argv[0], flags.FLAGS[name])


def fail(message: str, status: int = EXIT_ERROR) -> None:
    """Prints ``error: message`` on stderr and exits with ``status``."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    raise SystemExit(status)


# ----------------------------------------------------------------------------------------------
# The run's own config: config.json beside its checkpoints
# ----------------------------------------------------------------------------------------------
def saved_config_file(path: str | os.PathLike | None) -> pathlib.Path | None:
    """The ``config.json`` of the run that ``path`` belongs to (a run folder, its checkpoints/
    folder or one checkpoints/<step> folder), or None."""
    if not path:
        return None
    path = pathlib.Path(path)
    for folder in (path, path.parent, path.parent.parent):
        if (folder / "config.json").is_file() and (folder / "checkpoints").is_dir():
            return folder / "config.json"
    return None


def config_or_saved(config, *sources: str | None, flag: str = "--workdir"):
    """``config`` (``--config``) when given, else the config.json of the first run among
    ``sources`` that has one; a one-line error when there is none."""
    if config is not None:
        return config
    for source in sources:
        saved = saved_config_file(source)
        if saved is not None:
            # Imported here: weights loads jax, which must wait for run()'s settings and flag checks.
            from fmdepth_jax import weights

            return weights.config_from_json(saved)
    named = next((s for s in sources if s), None)
    where = f"{named} holds no config.json of a training run" if named else f"{flag} is not given"
    raise errors.UsageError(
        f"--config is needed: {where}; pass --config=configs/<file>.py[:variant] (the config the "
        f"model was trained with)"
    )


def print_config() -> None:
    """Prints the resolved config as JSON (``--print_config``)."""
    config = flags.FLAGS["config"].value if "config" in flags.FLAGS else None
    names = [n for n in ("checkpoint", "workdir") if n in flags.FLAGS]
    sources = [flags.FLAGS[n].value for n in names]
    config = config_or_saved(config, *sources, flag=f"--{names[0]}" if names else "--workdir")
    print(config.to_json_best_effort(indent=2, sort_keys=True), flush=True)


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def architecture_differences(config, saved: pathlib.Path) -> list[str]:
    """``field: A there, B here`` for each field of ``ARCHITECTURE_FIELDS`` in which ``config``
    and the saved run config ``saved`` (a config.json) differ."""
    try:
        old = _flat(json.loads(saved.read_text()))
    except (OSError, ValueError):
        return []
    new = _flat(json.loads(config.to_json_best_effort()))
    # Over the fields of both: a group that is empty on one side ({} is flattened away) still differs.
    return [
        f"{key}: {old.get(key, '(not set)')!r} there, {new.get(key, '(not set)')!r} here"
        for key in sorted(set(old) | set(new))
        if old.get(key, _MISSING) != new.get(key, _MISSING)
        and any(key == f or (f.endswith(".") and key.startswith(f)) for f in ARCHITECTURE_FIELDS)
    ]


_MISSING = object()


@contextlib.contextmanager
def naming_the_trained_config(config, source: str | None) -> Iterator[None]:
    """A checkpoint that does not fit ``--config`` is reported with the config it was trained with:
    the run's config.json, the fields in which it differs, and that omitting --config uses it."""
    try:
        yield
    except errors.UserError as error:
        saved = saved_config_file(source) if config is not None else None
        if saved is None or type(error).__name__ not in ("WeightsError", "CheckpointError"):
            raise
        differences = architecture_differences(config, saved)
        if not differences:
            raise
        shown = "; ".join(differences[:3]) + ("; ..." if len(differences) > 3 else "")
        hint = (
            f" The checkpoint was trained with the config in {saved} ({shown}): omit --config to "
            f"use it."
        )
        raise errors.UserError(str(error).rstrip() + hint) from error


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


def _shipped_listing() -> str:
    """``"; the repository's configs/ holds a.py, b.py"`` (empty outside a checkout)."""
    shipped = pathlib.Path(__file__).resolve().parents[2] / "configs"
    names = sorted(p.name for p in shipped.glob("*.py")) if shipped.is_dir() else []
    return f"; the repository's configs/ holds {', '.join(names)}" if names else ""


def config_flag_problem(argv: Sequence[str]) -> str | None:
    """A one-line description of what is wrong with ``--config`` and its overrides, or None.

    The config file must exist and load; every ``--config.a.b`` override must name a field of it.
    """
    flags = _flag_values(argv, "config")
    specs = [value for key, value in flags if key == "config" and value]
    if not specs:
        overrides = [key for key, _ in flags if key != "config"]
        if overrides:  # absl would only say that the flag is unknown
            return (
                f"--{overrides[0]} overrides a field of a config, but no --config=FILE names one; "
                f"add it, e.g. --config=configs/synthetic.py{_shipped_listing()}"
            )
        return None
    spec = specs[-1]
    path = spec.partition(":")[0]
    if not pathlib.Path(path).is_file():
        return f"--config={spec}: no config file {path} (looked from {os.getcwd()}){_shipped_listing()}"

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
