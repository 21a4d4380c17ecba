"""The one wrapper around orbax-checkpoint (its API moves; only this file should need to follow).

A checkpoint of a run holds three items:
- ``state``: the training-state pytree (step, params, batch_stats, opt_state, rng, counters);
- ``data``: the grain iterator state (JSON), so that a resumed run sees the same next batches;
- ``meta``: small JSON facts (the step, the validation loss, the config's fingerprint).
Saves are atomic (orbax writes into a temporary folder and renames it when complete), so a process
killed in the middle of a save leaves the previous checkpoint restorable.
"""

from __future__ import annotations

import contextlib
import logging
import pathlib
import sys
import warnings
from typing import Any

import jax
import orbax.checkpoint as ocp
from absl import logging as absl_logging
from orbax.checkpoint import checkpoint_managers

from fmdepth_jax.runtime import errors

_ITEMS = ("state", "data", "meta")


class CheckpointError(errors.UserError, RuntimeError):
    """A checkpoint directory exists but cannot be read back."""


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
        return self._manager.save(int(step), args=args, metrics=metrics, force=force)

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
        return self._restore_newest(
            step, ocp.args.Composite(state=ocp.args.StandardRestore()), "read"
        )["state"]

    def _restore_newest(self, step: int | None, args: Any, verb: str) -> Any:
        steps = [int(step)] if step is not None else sorted(self.all_steps(), reverse=True)
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        failures: list[tuple[int, Exception]] = []
        _drop_failed_read_aftermath()  # before the read: TensorStore reports from its threads at once
        for candidate in steps:
            try:
                restored = self._manager.restore(candidate, args=args)
            except Exception as error:  # orbax and TensorStore raise many types
                if isinstance(error, MemoryError) or "RESOURCE_EXHAUSTED" in str(error):
                    raise  # not the checkpoint's fault: an older one would not fit either
                failures.append((candidate, error))
                continue
            self.unreadable_steps = [s for s, _ in failures]
            self.restored_step = candidate
            if failures:
                bad = ", ".join(f"{self.directory / str(s)} ({_reason(e)})" for s, e in failures)
                print(
                    f"checkpoint {bad} could not be {verb}; using step {candidate}, the newest that could.",
                    file=sys.stderr,
                    flush=True,
                )
            return restored
        newest, error = failures[0]
        others = "" if len(failures) == 1 else f" (nor could the {len(failures) - 1} older step(s))"
        raise CheckpointError(
            f"checkpoint {self.directory / str(newest)} could not be {verb}{others}: "
            f"{_reason(error)}. It is truncated or corrupted, or was written for other "
            f"networks (another model config): start a fresh --workdir, or point at the right run."
        ) from error

    def wait(self) -> None:
        """Blocks until every started save is complete on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _reason(error: Exception) -> str:
    """The first line of an orbax / TensorStore error without the store's JSON spec."""
    return errors.first_line(error, 400).split(". See full TensorStore details")[0][:200]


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
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
