"""A run folder's record of its config and checkpoints: what may change on resume
(``RESUMABLE_CHANGES``), the check of a resumed run's config against that record, ``config.json``,
and the restore of the newest readable checkpoint (docs/design.md §6.2, §6.3)."""

from __future__ import annotations

import json
import pathlib
import shutil
from typing import Any

import jax
import ml_collections

from fmdepth_jax.runtime import files
from fmdepth_jax.runtime.errors import ConfigError, first_line
from fmdepth_jax.train import checkpointing
from fmdepth_jax.train.training.step import State

#: Config fields that may differ when a run is resumed: how long and how often, where the data
#: lives, what is evaluated, how many devices, and the starting weights (only read by a fresh run).
#: Not data.num_workers: the saved data-iterator state has the shape of the worker count.
RESUMABLE_CHANGES = (
    "train.num_steps",
    "train.log_every",
    "train.image_every",
    "train.checkpoint_every",
    "train.val_every",
    "train.val_batches",
    "train.keep_checkpoints",
    "train.keep_best",
    "train.async_checkpoints",
    "train.max_consecutive_nonfinite",
    "train.allow_config_change",
    "train.feature_init",
    "init_from",
    "init.",
    "eval.",
    "data.root",
    "data.split_dir",
    "data.skip_unreadable",
    "data.cache_dir",
    "data.stereo_root",
    "data.num_val",
    "data.num_test",
    "data.val_split",
    "data.val_lines",
    "data.test_split",
    "data.test_lines",
    "num_devices",
    "distributed",
)


def _flat_json(tree: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b.c": value}`` of a parsed JSON tree; an empty group is a value (``{}``), so that
    filling it (``model.depth_kwargs``) counts as a change."""
    if isinstance(tree, dict) and tree:
        out = {}
        for key, value in tree.items():
            out.update(_flat_json(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def _resumable(key: str) -> bool:
    return any(key == f or (f.endswith(".") and key.startswith(f)) for f in RESUMABLE_CHANGES)


def identity_fields(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """The run's identity: ``{"a.b": JSON value}`` of every config field outside
    ``RESUMABLE_CHANGES``; every checkpoint records it (``checkpointing.config_identity``)."""
    flat = _flat_json(json.loads(config.to_json_best_effort()))
    return {key: value for key, value in sorted(flat.items()) if not _resumable(key)}


_UNSET = "(not set)"


def config_changes(saved: dict, config: ml_collections.ConfigDict) -> list[tuple[str, Any, Any]]:
    """``(field, saved value, new value)`` of every field outside ``RESUMABLE_CHANGES`` in which a
    run's saved config (``config.json`` parsed, or a checkpoint's flat ``identity_fields``) and
    ``config`` differ. Fields the saved config lacks (an older version's run) are not compared,
    unless it holds their group empty."""
    old = _flat_json(saved)
    new = identity_fields(config)

    def inside_empty_group(key: str, other: dict) -> bool:
        parts = key.split(".")
        return any(other.get(".".join(parts[:i])) == {} for i in range(1, len(parts)))

    changes = [
        (key, old.get(key, _UNSET), new.get(key, _UNSET))
        for key in sorted(set(old) | set(new))
        if not _resumable(key)
        and (
            (key in old and key in new and old[key] != new[key])
            or (key not in old and inside_empty_group(key, old))
            or (key not in new and key in old and inside_empty_group(key, new))
        )
    ]
    return changes


def _recorded_identity(workdir: pathlib.Path) -> tuple[dict, int] | None:
    """``(identity_fields, step)`` as the newest checkpoint with a readable meta records them, or
    None for checkpoints of versions that recorded none."""
    reader = checkpointing.Checkpointer(workdir / "checkpoints", read_only=True)
    try:
        for step in sorted(reader.all_steps(), reverse=True):
            try:
                meta = reader.read_meta(step)
            except checkpointing.CheckpointError:  # a damaged step: the restore passes over it too
                continue
            fields = meta.get("config")
            if not isinstance(fields, dict):
                return None
            if checkpointing.config_identity(fields)["config_fingerprint"] != meta.get(
                "config_fingerprint"
            ):
                raise ConfigError(
                    f"checkpoint {workdir / 'checkpoints' / str(step)}: its record of the run's "
                    f"config does not match its fingerprint (the meta was edited or damaged); "
                    f"start a fresh --workdir, or resume on purpose with "
                    f"--config.train.allow_config_change=True"
                )
            return fields, step
    finally:
        reader.close()
    return None


def _config_json_problem(saved_file: pathlib.Path) -> tuple[dict | None, str | None]:
    """``(parsed config.json, None)``, or ``(None, what is wrong with it)``."""
    if not saved_file.is_file():
        return None, "missing"
    try:
        saved = json.loads(saved_file.read_text())
    except (OSError, ValueError) as error:
        return None, f"unreadable ({first_line(error, 200)})"
    if not isinstance(saved, dict):
        return None, f"not a JSON object (a {type(saved).__name__})"
    return saved, None


def _check_resume(
    config: ml_collections.ConfigDict, workdir: pathlib.Path, step: int
) -> list[tuple[str, Any, Any]]:
    """Stops before anything is written when the run in ``workdir`` was made with another config;
    returns the changes that ``train.allow_config_change`` lets through (``config_changes``).

    The config record of the newest checkpoint decides, whatever state ``config.json`` is in
    (missing, unreadable, edited); only checkpoints of versions that recorded none are compared
    with ``config.json``."""
    saved_file = workdir / "config.json"
    allowed = bool(config.train.allow_config_change)
    recorded = None if allowed else _recorded_identity(workdir)
    json_config, problem = _config_json_problem(saved_file)
    if recorded is not None:
        saved, where = recorded[0], f"as its checkpoint of step {recorded[1]} records it"
    elif problem is None:
        saved, where = json_config, f"as {saved_file} records it"
    elif problem == "missing":
        return []
    elif allowed:
        return [("config.json", problem, "replaced")]
    else:
        raise ConfigError(
            f"{saved_file} is {problem}; it describes the checkpoints of this run: restore it, "
            f"or pass --config.train.allow_config_change=True to replace it with this config"
        )
    changes = config_changes(saved, config)
    if changes and not allowed:
        shown = "; ".join(
            f"{k}: {v_old!r} there, {v_new!r} here" for k, v_old, v_new in changes[:6]
        )
        more = f"; and {len(changes) - 6} more" if len(changes) > 6 else ""
        raise ConfigError(
            f"--workdir {workdir} holds a run (checkpoint at step {step}) made with another config "
            f"({where}): {shown}{more}. Nothing was changed. Start a fresh run with another "
            f"--workdir, or resume with the new values on purpose with "
            f"--config.train.allow_config_change=True."
        )
    if recorded is not None and problem is not None:
        print(
            f"{saved_file} is {problem}; this config matches the run's own record in its "
            f"checkpoint of step {recorded[1]}, so config.json is written again.",
            flush=True,
        )
    return changes


def _save_config(
    config: ml_collections.ConfigDict,
    workdir: pathlib.Path,
    resumed_step: int | None,
    changed: bool,
) -> None:
    """Writes ``config.json`` atomically; a resumed run that ``changed`` fields outside
    ``RESUMABLE_CHANGES`` (``train.allow_config_change``) keeps the old one beside it."""
    if jax.process_index() != 0:
        return
    target = workdir / "config.json"
    workdir.mkdir(parents=True, exist_ok=True)
    text = config.to_json_best_effort(indent=2, sort_keys=True)
    if target.is_file() and resumed_step is not None and changed:
        kept, suffix = workdir / f"config.before_step_{resumed_step}.json", 1
        while kept.exists():  # a second change at the same step keeps the first copy too
            kept, suffix = workdir / f"config.before_step_{resumed_step}_{suffix}.json", suffix + 1
        shutil.copy2(target, kept)
        print(
            f"config.json replaced (train.allow_config_change); the previous one is {kept}",
            flush=True,
        )
    files.write_text(target, text)


def latest_saved_step(workdir: pathlib.Path) -> int | None:
    """The newest complete checkpoint step of a run folder, or None (read-only: nothing is created)."""
    directory = workdir / "checkpoints"
    if not directory.is_dir():
        return None
    reader = checkpointing.Checkpointer(directory, read_only=True)
    try:
        return reader.latest_step()
    finally:
        reader.close()


def _restore(
    checkpointing, workdir: pathlib.Path, state: State
) -> tuple[State, dict, dict, list[int]]:
    """The run's newest readable checkpoint (``Checkpointer.restore``), read without writing."""
    reader = checkpointing.Checkpointer(workdir / "checkpoints", read_only=True)
    try:
        restored = reader.restore(state)
    finally:
        reader.close()
    variables = {"params": restored[0]["params"], "batch_stats": restored[0]["batch_stats"]}
    bad = checkpointing.first_nonfinite(variables)
    if bad is not None:
        raise checkpointing.CheckpointError(
            f"checkpoint {workdir / 'checkpoints' / str(reader.restored_step)}: {bad}; training "
            f"cannot go on from it: move that step folder away to resume from an earlier one"
        )
    return (*restored, reader.unreadable_steps)


def _set_aside(workdir: pathlib.Path, steps: list[int]) -> None:
    """Moves unreadable step folders to ``<workdir>/unreadable_checkpoints/`` (kept, not deleted),
    so that training can write those steps again."""
    if not steps or jax.process_index() != 0:
        return
    aside = workdir / "unreadable_checkpoints"
    aside.mkdir(exist_ok=True)
    for step in steps:
        target = aside / str(step)
        suffix = 1
        while target.exists():
            target, suffix = aside / f"{step}_{suffix}", suffix + 1
        (workdir / "checkpoints" / str(step)).rename(target)
        print(f"moved the unreadable checkpoint of step {step} to {target}", flush=True)
