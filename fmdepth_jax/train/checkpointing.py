"""The one wrapper around orbax-checkpoint (its API moves; only this file should need to follow).

A checkpoint of a run holds three items:
- ``state``: the training-state pytree (step, params, batch_stats, opt_state, rng, counters);
- ``data``: the grain iterator state (JSON), so that a resumed run sees the same next batches;
- ``meta``: small JSON facts (the step, the validation loss, and the run's identity: the config
  fields that shape the run and their fingerprint, ``config_identity``), read alone by ``read_meta``.
Saves are atomic (orbax writes into a temporary folder and renames it when complete), so a process
killed in the middle of a save leaves the previous checkpoint restorable. A save that fails (a full
disk, a read-only place) raises one ``StorageError`` naming the folder and the step to resume
from, and removes its temporary folder; an asynchronous save's failure is raised by ``check``,
which the training loop calls every step.

Checkpoints are read on any number of devices: arrays take the shardings of the template given to
``restore``, or one device of this process (``restore_raw``, ``read_meta``), never the saved ones.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import pathlib
import re
import shutil
import sys
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from absl import logging as absl_logging
from orbax.checkpoint import checkpoint_managers

from fmdepth_jax.runtime import errors, files

_ITEMS = ("state", "data", "meta")


class CheckpointError(errors.UserError, RuntimeError):
    """A checkpoint directory exists but cannot be read back."""


def config_identity(fields: dict[str, Any]) -> dict[str, Any]:
    """``{"config": fields, "config_fingerprint": sha256}`` for a checkpoint's meta: ``fields`` are
    the flattened config fields that shape a run (JSON values); the fingerprint is of their
    canonical JSON, so equal configs have equal fingerprints whatever the order of the fields."""
    canonical = json.dumps(fields, sort_keys=True, separators=(",", ":"), default=str)
    return {
        "config": fields,
        "config_fingerprint": hashlib.sha256(canonical.encode()).hexdigest(),
    }


class Checkpointer:
    """Keeps the last ``keep`` checkpoints plus the ``keep_best`` with the lowest validation loss.

    Args:
      directory: the checkpoint folder (``<workdir>/checkpoints``), created if missing.
      keep: how many of the most recent checkpoints to keep.
      keep_best: how many of the best checkpoints (lowest ``val_loss`` metric) to keep besides.
      async_save: write in a background thread (``wait()`` blocks until it is on disk).
      read_only: only read (evaluation, prediction, weights from another run): the folder must
        exist, and nothing in it is created, cleaned up or written.
    """

    def __init__(
        self,
        directory: str | pathlib.Path,
        *,
        keep: int = 3,
        keep_best: int = 1,
        async_save: bool = True,
        read_only: bool = False,
    ):
        self.directory = pathlib.Path(directory).absolute()
        self.unreadable_steps: list[int] = []  # what the last restore passed over
        self.restored_step: int | None = None  # the step the last restore read
        self._saving: int | None = None  # the step of a save that may still be in flight
        _quiet_failed_writes()
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint folder {self.directory}")
        policies = [checkpoint_managers.LatestN(n=keep)]
        if keep_best:
            policies.append(
                checkpoint_managers.BestN(
                    # Ascending sort keeps the last n; reversing keeps the lowest losses.
                    get_metric_fn=lambda metrics: metrics["val_loss"],
                    reverse=True,
                    n=keep_best,
                    keep_checkpoints_without_metrics=False,
                )
            )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=checkpoint_managers.AnyPreservationPolicy(policies),
            enable_async_checkpointing=async_save and not read_only,
            save_interval_steps=0 if read_only else 1,
            cleanup_tmp_directories=not read_only,
            create=not read_only,
            read_only=read_only,
        )
        with _quiet_orbax(read_only):  # it warns that a read-only manager will not save
            self._manager = ocp.CheckpointManager(
                self.directory, options=options, item_names=_ITEMS
            )

    def latest_step(self) -> int | None:
        """The step of the newest complete checkpoint, or None when there is none."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(
        self,
        step: int,
        state: Any,
        data_state: dict | None = None,
        *,
        val_loss: float | None = None,
        meta: dict | None = None,
        force: bool = False,
    ) -> bool:
        """Saves (asynchronously unless disabled) and returns whether a save was started."""
        meta = dict(meta or {}, step=int(step))
        if val_loss is not None:
            meta["val_loss"] = float(val_loss)
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state or {}),
            meta=ocp.args.JsonSave(meta),
        )
        metrics = {"val_loss": float(val_loss)} if val_loss is not None else None
        if (
            self._saving is not None
        ):  # orbax would wait for it too: its failure is reported as its own
            self.wait()
        try:
            started = self._manager.save(int(step), args=args, metrics=metrics, force=force)
        except Exception as error:  # orbax and TensorStore raise many types
            raise self._save_failed(int(step), error) from error
        if started:
            self._saving = int(step)
        return started

    def check(self) -> None:
        """Raises the failure of an asynchronous save that has ended (``StorageError`` for a full
        disk or a read-only place, ``CheckpointError`` otherwise); cheap while one is running."""
        if self._saving is None or self._manager.is_saving_in_progress():
            return
        step, self._saving = self._saving, None
        try:  # the save has ended: this joins its thread, and raises what it raised
            self._manager.wait_until_finished()
        except Exception as error:
            raise self._save_failed(step, error) from error

    def _save_failed(self, step: int | None, error: Exception) -> errors.UserError:
        """The one-line error of a failed save of ``step`` (None: the one in flight), its
        temporary folder removed."""
        self._saving = None
        for partial in self.directory.glob(
            f"{'*' if step is None else step}.orbax-checkpoint-tmp*"
        ):
            shutil.rmtree(partial, ignore_errors=True)
        steps = (
            sorted(int(p.name) for p in self.directory.iterdir() if p.name.isdigit() and p.is_dir())
            if self.directory.is_dir()
            else []
        )
        older = [s for s in steps if step is None or s < step]
        resume = (
            f"run the same command: it resumes from step {older[-1]}"
            if older
            else "run the same command: it starts afresh (no checkpoint was complete)"
        )
        which = "the last checkpoint" if step is None else f"the checkpoint of step {step}"
        code = storage_errno(error)
        if code is not None:
            reason, advice = files.reason_and_advice(code)
            return errors.StorageError(
                f"cannot write {which} in {self.directory}: {reason}; {advice}, then {resume}",
                code,
            )
        return CheckpointError(
            f"{which} could not be written in {self.directory} ({_reason(error)}); {resume}"
        )

    def restore(self, state_template: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """Restores ``(state, data_state, meta)`` of ``step``, or of the newest step that can be read.

        ``state_template`` is a pytree of arrays (or ``jax.ShapeDtypeStruct`` with shardings) with
        the structure of the saved state; restored arrays take its shardings. Without ``step``, an
        unreadable newest checkpoint (truncated, corrupted) is reported in one stderr line and the
        one before it is tried; ``unreadable_steps`` then lists the steps passed over.
        Raises:
          CheckpointError: naming the folder and step, when no checkpoint can be restored.
        """
        abstract = jax.tree.map(_abstract, state_template)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract),
            data=ocp.args.JsonRestore(),
            meta=ocp.args.JsonRestore(),
        )
        restored = self._restore_newest(step, args, "restored")
        return restored["state"], dict(restored["data"] or {}), dict(restored["meta"] or {})

    def restore_raw(self, step: int | None = None) -> dict:
        """The saved state as host arrays without a template (to take params from another run);
        falls back to older steps as ``restore`` does."""

        def args_of(candidate: int) -> Any:
            return ocp.args.Composite(state=ocp.args.StandardRestore(self._stored(candidate)))

        return self._restore_newest(step, args_of, "read")["state"]

    def read_meta(self, step: int) -> dict:
        """The ``meta`` item of ``step`` alone (no arrays are read); raises CheckpointError."""
        args = ocp.args.Composite(meta=ocp.args.JsonRestore())
        try:
            meta = self._manager.restore(int(step), args=args)["meta"]
        except Exception as error:
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)}: its meta item cannot be read "
                f"({_reason(error)})"
            ) from error
        return dict(meta or {})

    def _stored(self, step: int) -> Any:
        """The saved state's structure as ShapeDtypeStructs on this process's first device: orbax
        would otherwise restore onto the devices it was saved from, which fails wherever their
        number differs (a run trained on 2 GPUs, read on a laptop)."""
        with _quiet_orbax(True), ocp.StandardCheckpointer() as reader:
            tree = reader.metadata(self.directory / str(step) / "state").item_metadata
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

        def leaf(meta):
            if hasattr(meta, "shape") and hasattr(meta, "dtype"):
                return jax.ShapeDtypeStruct(meta.shape, meta.dtype, sharding=device)
            return meta

        return jax.tree.map(leaf, dict(tree))

    def _restore_newest(self, step: int | None, args: Any, verb: str) -> Any:
        steps = [int(step)] if step is not None else sorted(self.all_steps(), reverse=True)
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        failures: list[tuple[int, Exception]] = []
        _drop_failed_read_aftermath()  # before the read: TensorStore reports from its threads at once
        for candidate in steps:
            try:
                restored = self._manager.restore(
                    candidate, args=args(candidate) if callable(args) else args
                )
            except Exception as error:  # orbax and TensorStore raise many types
                if isinstance(error, MemoryError) or "RESOURCE_EXHAUSTED" in str(error):
                    raise  # not the checkpoint's fault: an older one would not fit either
                failures.append((candidate, error))
                continue
            self.unreadable_steps = [s for s, _ in failures]
            self.restored_step = candidate
            if failures:
                bad = ", ".join(
                    f"{self.directory / str(s)} ({_cause(e)}: {_reason(e)})" for s, e in failures
                )
                print(
                    f"checkpoint {bad} could not be {verb}; using step {candidate}, the newest that "
                    f"could.",
                    file=sys.stderr,
                    flush=True,
                )
            return restored
        newest, error = failures[0]
        others = "" if len(failures) == 1 else f" (nor could the {len(failures) - 1} older step(s))"
        cause = _cause(error)
        advice = (
            "pass a --config that builds the networks of that run (its config.json), or point "
            "at the right run"
            if cause == _OTHER_NETWORKS
            else "start a fresh --workdir, or point at the right run"
        )
        raise CheckpointError(
            f"checkpoint {self.directory / str(newest)} could not be {verb}{others}: {cause} "
            f"({_reason(error)}); {advice}."
        ) from error

    def wait(self) -> None:
        """Blocks until every started save is complete on disk; raises its failure as ``check``."""
        step, self._saving = self._saving, None
        try:
            self._manager.wait_until_finished()
        except Exception as error:
            raise self._save_failed(step, error) from error

    def close(self) -> None:
        """Waits for a save in flight (raising its failure, as ``wait``), then closes."""
        try:
            self.wait()
        finally:
            with contextlib.suppress(Exception):  # the failure, if any, is the one raised
                self._manager.close()


def first_nonfinite(tree: Any) -> str | None:
    """``"params/depth/...: 12 non-finite values (NaN or infinity) of 864"`` for the first leaf of
    ``tree`` (nested dicts of arrays, on devices or the host) that holds one, or None."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        array = np.asarray(jax.device_get(leaf))
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            name = "/".join(str(getattr(k, "key", k)) for k in path)
            bad = int(array.size - np.count_nonzero(np.isfinite(array)))
            return f"{name}: {bad} non-finite values (NaN or infinity) of {array.size}"
    return None


def _reason(error: Exception) -> str:
    """The first line of an orbax / TensorStore error without the store's JSON spec."""
    return errors.first_line(error, 400).split(". See full TensorStore details")[0][:200]


_OTHER_NETWORKS = "it holds other networks or another optimiser than this config builds"
_OTHER_DEVICES = "it was written on another set of devices"
_DAMAGED = "it is truncated or damaged"


def _cause(error: Exception) -> str:
    """Why a checkpoint could not be read, in words that match the cause."""
    text = str(error)
    if "not compatible with the stored shape" in text or "tree structures do not match" in text:
        return _OTHER_NETWORKS
    if "Topology mismatch" in text or "devices are different" in text:
        return _OTHER_DEVICES
    return _DAMAGED


#: TensorStore's spelling of an OSError's errno inside its messages.
_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")
_STRERRORS = {
    "No space left on device": errno.ENOSPC,
    "Disk quota exceeded": errno.EDQUOT,
    "Read-only file system": errno.EROFS,
    "Permission denied": errno.EACCES,
}


def storage_errno(error: BaseException) -> int | None:
    """The errno of a full disk, read-only place or missing permission behind ``error`` (an
    OSError, or an orbax / TensorStore error that quotes one), or None."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if files.is_storage_error(error):
            return error.errno
        text = str(error)
        match = _OS_ERROR_CODE.search(text)
        if match and int(match.group(1)) in files.STORAGE_ERRNOS:
            return int(match.group(1))
        for words, code in _STRERRORS.items():
            if words in text:
                return code
        error = error.__cause__ or error.__context__
    return None


_QUIETED_WRITES = False


def _quiet_failed_writes() -> None:
    """Orbax logs a failed background write from each of its threads, with the traceback (200 to
    400 lines for one full disk); the failure is raised as one line by ``check`` / ``wait``, so
    those records are dropped (``--debug`` shows the chained traceback of the raised error)."""
    global _QUIETED_WRITES
    if _QUIETED_WRITES:
        return
    _QUIETED_WRITES = True

    def keep(record: logging.LogRecord) -> bool:
        from_orbax = "orbax" in (record.pathname or "")
        return not (from_orbax and record.levelno >= logging.ERROR)

    logging.getLogger("absl").addFilter(keep)


_QUIETED = False


def _drop_failed_read_aftermath() -> None:
    """When a restore fails, TensorStore completes the other reads of that restore on its own
    threads, after orbax has closed the event loop waiting for them: each reports "Event loop is
    closed" through ``sys.unraisablehook`` (thousands of traceback lines) and asyncio logs "Future
    exception was never retrieved"; the read coroutines left behind warn that they were never
    awaited. They are the aftermath of an error that the restore reports itself, so they are
    dropped for the rest of the process (other unraisable exceptions still reach the previous hook).
    Installed before the first restore: the threads report while orbax is still raising."""
    global _QUIETED
    if _QUIETED:
        return
    _QUIETED = True
    previous = sys.unraisablehook

    def hook(unraisable):
        closed_loop = (
            isinstance(unraisable.exc_value, RuntimeError)
            and str(unraisable.exc_value) == "Event loop is closed"
        )
        code = getattr(
            unraisable.object, "cr_code", None
        )  # an orbax read coroutine left unfinished
        if closed_loop or (code is not None and "orbax" in code.co_filename):
            return
        previous(unraisable)

    sys.unraisablehook = hook
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    # The read coroutines that the failure left behind, when they are collected.
    warnings.filterwarnings(
        "ignore", message=r"coroutine '.*' was never awaited", category=RuntimeWarning
    )


@contextlib.contextmanager
def _quiet_orbax(quiet: bool):
    """absl warnings off for a moment (orbax logs through absl)."""
    if not quiet:
        yield
        return
    previous = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        yield
    finally:
        absl_logging.set_verbosity(previous)


def _abstract(x: Any) -> Any:
    """A template leaf as a ShapeDtypeStruct; host arrays (no sharding) go to this process's first
    device, not to the devices the checkpoint was saved from (their number may differ)."""
    sharding = getattr(x, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
