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
import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp
from absl import logging as absl_logging
from orbax.checkpoint import checkpoint_managers

_ITEMS = ("state", "data", "meta")


class CheckpointError(RuntimeError):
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

    def __init__(self, directory: str | pathlib.Path, *, keep: int = 3, keep_best: int = 1,
                 async_save: bool = True, read_only: bool = False):
        self.directory = pathlib.Path(directory).absolute()
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint folder {self.directory}")
        policies = [checkpoint_managers.LatestN(n=keep)]
        if keep_best:
            policies.append(checkpoint_managers.BestN(
                # Ascending sort keeps the last n; reversing keeps the lowest losses.
                get_metric_fn=lambda metrics: metrics["val_loss"], reverse=True, n=keep_best,
                keep_checkpoints_without_metrics=False,
            ))
        options = ocp.CheckpointManagerOptions(
            preservation_policy=checkpoint_managers.AnyPreservationPolicy(policies),
            enable_async_checkpointing=async_save and not read_only,
            save_interval_steps=0 if read_only else 1,
            cleanup_tmp_directories=not read_only,
            create=not read_only,
            read_only=read_only,
        )
        with _quiet_orbax(read_only):  # it warns that a read-only manager will not save
            self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    def latest_step(self) -> int | None:
        """The step of the newest complete checkpoint, or None when there is none."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state: Any, data_state: dict | None = None, *,
             val_loss: float | None = None, meta: dict | None = None, force: bool = False) -> bool:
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
        """Restores ``(state, data_state, meta)`` of ``step`` (default: the latest).

        ``state_template`` is a pytree of arrays (or ``jax.ShapeDtypeStruct`` with shardings) with
        the structure of the saved state; restored arrays take its shardings.
        Raises:
          CheckpointError: naming the folder, when there is no checkpoint or it cannot be read.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        abstract = jax.tree.map(_abstract, state_template)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract),
                data=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ))
        except Exception as error:  # orbax raises many types; the user needs the folder and step.
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} could not be restored ({type(error).__name__}: "
                f"{error}). It may be corrupted or from a different model/config: delete that step "
                f"folder to fall back to an earlier one, or start a fresh --workdir."
            ) from error
        return restored["state"], dict(restored["data"] or {}), dict(restored["meta"] or {})

    def restore_raw(self, step: int | None = None) -> dict:
        """The saved state as host arrays without a template (to take params from another run)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore()))
        except Exception as error:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} could not be read "
                                  f"({type(error).__name__}: {error})") from error
        return restored["state"]

    def wait(self) -> None:
        """Blocks until every started save is complete on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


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
