"""``train``: a run in its folder: start-up checks, the state (fresh or restored), the data, and
the loop with its logging, validation, pictures, checkpoints and signals (docs/design.md §5)."""

from __future__ import annotations

import math
import pathlib
import signal
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import logging

from fmdepth_jax import config_base
from fmdepth_jax.analysis import viz
from fmdepth_jax.data import check_files, make_source, pipeline
from fmdepth_jax.runtime import compile_watch, files, lock, logs, parallel
from fmdepth_jax.runtime.errors import ConfigError, DataError, UserError
from fmdepth_jax.system import Networks, build_networks, model_inputs
from fmdepth_jax.train import checkpointing
from fmdepth_jax.train.training.compiled import (
    batch_template,
    data_mesh,
    picture_function,
    state_template,
    train_functions,
)
from fmdepth_jax.train.training.initial import initial_variables
from fmdepth_jax.train.training.run_folder import (
    _check_resume,
    _config_json_problem,
    _restore,
    _save_config,
    _set_aside,
    identity_fields,
    latest_saved_step,
)
from fmdepth_jax.train.training.step import State, create_state


class NonFiniteError(UserError, RuntimeError):
    """Raised when too many consecutive steps had a non-finite loss or gradient."""


class StopRequested:
    """Turns SIGTERM / SIGINT into a flag the loop checks, so it can save before exiting."""

    def __init__(self):
        self.signal_name: str | None = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (e.g. inside a notebook worker)
                pass
        return self

    def _handle(self, signum, frame):
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C stops at once
        self.signal_name = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False

    def __bool__(self):
        return self.signal_name is not None


def format_progress(
    step: int, num_steps: int, metrics: dict, steps_per_s: float, images_per_s: float
) -> str:
    """One progress line: step, loss terms, lr, speed and ETA."""
    remaining = (num_steps - step) / steps_per_s if steps_per_s > 0 else float("inf")
    eta = time.strftime("%H:%M:%S", time.gmtime(remaining)) if math.isfinite(remaining) else "?"
    keys = ["total", "photometric", "smoothness", "feature_metric", "feature_rec"]
    terms = " ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)
    return (
        f"step {step}/{num_steps} {terms} lr={metrics.get('lr', float('nan')):.2e} "
        f"{steps_per_s:.2f} steps/s {images_per_s:.1f} img/s ETA {eta}"
    )


def mean_metrics(history: list[dict]) -> dict:
    return {k: float(np.mean([h[k] for h in history])) for k in history[0]} if history else {}


def steps_per_epoch(num_samples: int, global_batch_size: int) -> int:
    if num_samples < global_batch_size:
        raise ConfigError(
            f"the training split has {num_samples} samples, fewer than one batch of "
            f"{global_batch_size}; lower train.batch_size or add data."
        )
    return num_samples // global_batch_size


def train(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """Trains (resuming from ``workdir`` when it holds a checkpoint) and returns
    ``{"step", "stopped_by" (a signal name or None), "val" (the last validation terms or None),
    "finished_before" (True when the workdir's run had already reached train.num_steps)}``.

    Nothing in ``workdir`` is written before the config has been checked (its numbers, and against
    the run's saved ``config.json``), every file of the training split has been found and the
    checkpoint has been restored; a signal at any moment leaves a run that the same call finishes.
    The evaluation on the test split after training is ``experiment.train_and_evaluate``'s.

    One process at a time trains in a ``workdir`` (``runtime.lock``): another one stops at once
    with ``WorkdirInUse`` naming the holder (the lock file is the one thing written early; it goes,
    with any folder it made, when start-up fails). A folder that cannot hold a run (an empty path, a link
    to nothing, another run's checkpoints, a ``checkpoints`` that is a file, no write access) is
    refused before anything is written.
    """
    files.check_run_folder(workdir, "--workdir")
    workdir = pathlib.Path(workdir)
    files.check_own_run_folder(workdir, "--workdir")
    config_base.check(config)
    parallel.maybe_initialize_distributed(True if config.distributed else None)
    writer = jax.process_index() == 0  # the other processes of a multi-host run write nothing
    if writer:
        files.check_writable(workdir, "--workdir")
    with lock.held(workdir, "train.py", active=writer), files.storage_errors():
        return _train(config, workdir)


def _train(config: ml_collections.ConfigDict, workdir: pathlib.Path) -> dict:
    """``train`` in a checked run folder that this process holds."""
    mesh = data_mesh(config)
    local_batch = parallel.check_batch_size(config.train.batch_size, mesh)
    num_steps = int(config.train.num_steps)
    saved_step = latest_saved_step(workdir)
    changes = _check_resume(config, workdir, saved_step) if saved_step is not None else []
    # Every file the splits name, then the weight files (a fresh run only), before any compile.
    d = config.data
    source = make_source(d, "train")
    check_files(source, "train", skip_unreadable=d.skip_unreadable)
    spe = steps_per_epoch(len(source), config.train.batch_size)
    val_source = _validation_source(config)
    if val_source is not None:
        check_files(val_source, "val", skip_unreadable=d.skip_unreadable)
    nets = build_networks(config)
    rng = jax.random.PRNGKey(config.seed)
    tx, train_step, eval_step = train_functions(config, nets, spe, mesh)

    # --- State: fresh, or restored from the workdir ------------------------------------------
    history: list[dict] = []
    resumed_step = None
    if saved_step is None:
        params, batch_stats = initial_variables(config, nets)
        state = jax.device_put(
            create_state(params, batch_stats, tx, rng, config.train.feature_mode),
            parallel.replicated(mesh),
        )
    else:  # restored into shapes alone: a resumed or finished run compiles no initialisation
        template = state_template(config, nets, tx, rng, mesh)
        state, data_state, meta, unreadable = _restore(checkpointing, workdir, template)
        resumed_step = int(state["step"])
        if (
            resumed_step >= num_steps
        ):  # the newest *readable* checkpoint: an unreadable last one trains on
            print(
                f"The run in {workdir} is already trained: its latest checkpoint is step {resumed_step} "
                f"and train.num_steps={num_steps}; nothing to train (raise train.num_steps to go on).",
                flush=True,
            )
            if _config_json_problem(workdir / "config.json")[1] is not None or changes:
                # _check_resume has said config.json is written again (missing, unreadable or
                # replaced on purpose): a finished run keeps that promise too.
                _save_config(config, workdir, resumed_step, changed=bool(changes))
            return {"step": resumed_step, "stopped_by": None, "val": None, "finished_before": True}

    # --- Data -----------------------------------------------------------------------------
    data_iter = iter(training_dataset(config, source, local_batch, config.seed))
    val_batches = _validation_batches(config, nets, val_source)
    if resumed_step is not None:
        history = list(meta.get("partial_history") or [])  # the steps since the last progress line
        if data_state:
            data_iter.set_state(data_state)
    check_first_batch(data_iter, int(state["step"]))
    if resumed_step is not None:
        _set_aside(workdir, unreadable)
        print(f"Resumed from {workdir / 'checkpoints'} at step {resumed_step}.", flush=True)

    n_params = sum(x.size for x in jax.tree.leaves(state["params"]))
    print(
        f"Training {num_steps} steps ({num_steps / spe:.2f} epochs of {len(source)} samples), "
        f"global batch {config.train.batch_size} on {mesh.devices.size} device(s), "
        f"{n_params / 1e6:.1f} M parameters; workdir {workdir}",
        flush=True,
    )
    # Every program the loop runs is compiled before anything is written: Ctrl-C during a compile
    # (compile_watch) leaves the folder as it was, and the loop's speed and ETA count steps only.
    compile_watch.compile_ahead(
        train_step, state, batch_template(config, nets, source, mesh), label="the train step"
    )
    if val_batches:
        compile_watch.compile_ahead(eval_step, state, val_batches[0], label="the validation step")
    if _writes_a_picture(config, int(state["step"])):
        compile_watch.compile_ahead(
            picture_function(nets),
            state["params"],
            state["batch_stats"],
            jax.ShapeDtypeStruct((1, d.height, d.width, 3), jnp.float32),
            label="the TensorBoard picture",
        )
    _save_config(config, workdir, resumed_step, changed=bool(changes))

    # --- Loop -------------------------------------------------------------------------------
    start_step = int(state["step"])
    last_saved = resumed_step
    last_val = None
    consecutive_nonfinite = 0
    step_seconds, step_last = 0.0, start_step  # the ETA's clock runs during steps only

    identity = checkpointing.config_identity(identity_fields(config))  # checked on resume

    def save(step: int, data_state: dict, force: bool = False) -> None:
        nonlocal last_saved
        meta = {
            "partial_history": [{k: float(v) for k, v in h.items()} for h in history],
            **identity,
        }
        if ckpt.save(
            step,
            state,
            data_state,
            val_loss=last_val["total"] if last_val else None,
            meta=meta,
            force=force,
        ):
            last_saved = step

    with StopRequested() as stop:  # from here a signal saves a checkpoint and stops the loop
        ckpt = checkpointing.Checkpointer(
            workdir / "checkpoints",
            keep=config.train.keep_checkpoints,
            keep_best=config.train.keep_best,
            async_save=config.train.async_checkpoints,
        )
        writer = logs.MetricWriter(workdir, resume_step=resumed_step or 0)
        try:
            for step in range(start_step, num_steps):
                step_start = time.time()
                data_state = data_iter.get_state()
                try:
                    batch = next(data_iter)
                except (DataError, OSError, ValueError) as error:
                    if last_saved != step:
                        save(step, data_state, force=True)
                    raise DataError(
                        f"reading the batch of step {step + 1} failed: {error}. A checkpoint of step "
                        f"{step} is saved: fix or remove that file (or set data.skip_unreadable=True) "
                        f"and run the same command to go on."
                    ) from error
                state, metrics = train_step(
                    state, parallel.to_global(model_inputs(batch, nets), mesh)
                )
                metrics = jax.device_get(metrics)
                ckpt.check()  # an asynchronous save that failed stops the run at the next step
                step_seconds += time.time() - step_start
                history.append(metrics)
                consecutive_nonfinite = consecutive_nonfinite + 1 if metrics["skipped"] else 0
                if consecutive_nonfinite >= config.train.max_consecutive_nonfinite:
                    raise NonFiniteError(
                        f"{consecutive_nonfinite} consecutive steps (up to step {step + 1}) had a "
                        f"non-finite loss or gradient; the updates were skipped "
                        f"({int(state['nonfinite'])} in all). Lower train.lr, check the data for "
                        f"NaNs, or raise train.max_consecutive_nonfinite."
                    )
                done = step + 1
                if done % config.train.log_every == 0 or done == num_steps:
                    rate = (done - step_last) / max(step_seconds, 1e-9)
                    means = mean_metrics(history)
                    means["nonfinite_total"] = float(int(state["nonfinite"]))
                    print(
                        format_progress(
                            done, num_steps, means, rate, rate * config.train.batch_size
                        ),
                        flush=True,
                    )
                    writer.scalars(done, means)
                    history, step_seconds, step_last = [], 0.0, done
                if val_batches and (done % config.train.val_every == 0 or done == num_steps):
                    last_val = _validate(eval_step, state, val_batches)
                    writer.scalars(done, last_val, prefix="val")
                if done % config.train.image_every == 0:
                    writer.images(done, _picture_row(nets, state, batch))
                if done % config.train.checkpoint_every == 0 and done != num_steps:
                    save(done, data_iter.get_state())
                if stop:
                    print(
                        f"{stop.signal_name} received: saving a checkpoint at step {done} and "
                        f"stopping; run the same command to go on.",
                        flush=True,
                    )
                    break
            done = int(state["step"])
            if last_saved != done:  # a signal during the periodic save of this step: it is saved
                save(done, data_iter.get_state(), force=True)
        finally:
            ckpt.close()  # waits for an asynchronous save to be on disk
            writer.close()
    return {"step": done, "stopped_by": stop.signal_name, "val": last_val, "finished_before": False}


def check_first_batch(data_iter, step: int) -> None:
    """Reads the next batch once and puts the iterator back: a NaN or infinity in it (images,
    intrinsics, poses) raises DataError naming the field before anything is written or trained;
    non-finite inputs would only make every step a skipped one."""
    state = data_iter.get_state()
    try:
        batch = next(data_iter)
    except StopIteration:
        return
    except (DataError, OSError, ValueError):
        data_iter.set_state(state)  # the loop reads it again and reports it with its step
        return
    data_iter.set_state(state)
    for key, value in batch.items():
        array = np.asarray(value)
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            bad = int(array.size - np.count_nonzero(np.isfinite(array)))
            raise DataError(
                f"the batch of step {step + 1} holds {bad} non-finite values (NaN or infinity) in "
                f"{key!r} {tuple(array.shape)}; check what it is made from (the images, and the "
                f"calibration or intrinsics files of its samples)"
            )


def training_dataset(config: ml_collections.ConfigDict, source, local_batch: int, seed: int):
    """The training pipeline over ``source``: shuffled, repeated, augmented as ``config.data`` says,
    this process's slice (``pipeline.make_dataset``)."""
    options = pipeline.PipelineOptions.training(
        config.data,
        batch_size=local_batch,
        seed=seed,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )
    return pipeline.make_dataset(source, options)


def _validation_source(config: ml_collections.ConfigDict):
    """The validation split's source, or None (validation off, or no split: a warning says so)."""
    if config.train.val_batches <= 0:
        return None
    try:
        return make_source(config.data, "val")
    except FileNotFoundError as error:
        logging.warning("no validation split (%s): best-checkpoint tracking is off", error)
        return None


def _validation_batches(config: ml_collections.ConfigDict, nets: Networks, source) -> list[dict]:
    """A fixed, un-augmented set of validation batches of ``source`` (``_validation_source``;
    empty when that is None)."""
    if source is None:
        return []
    d = config.data
    bs = min(config.train.batch_size, len(source))
    options = pipeline.PipelineOptions.one_pass(
        d, batch_size=bs, seed=config.seed, skip_unreadable=d.skip_unreadable
    )
    dataset = pipeline.make_dataset(source, options)
    batches = []
    for batch in dataset:
        batches.append(model_inputs(batch, nets))
        if len(batches) >= config.train.val_batches:
            break
    return batches


def _validate(eval_step: Callable, state: State, batches: list[dict]) -> dict:
    results = [jax.device_get(eval_step(state, b)) for b in batches]
    return {k: float(np.mean([r[k] for r in results])) for k in results[0]}


def _writes_a_picture(config: ml_collections.ConfigDict, start_step: int) -> bool:
    """Whether a step after ``start_step`` up to ``train.num_steps`` is a multiple of
    ``train.image_every`` (the loop then writes a TensorBoard picture)."""
    every = int(config.train.image_every)
    return every > 0 and (start_step // every + 1) * every <= int(config.train.num_steps)


def _picture_row(nets: Networks, state: State, batch: dict) -> dict:
    """Target, predicted disparity (magma-like) and, when FeatureNet is trained, its reconstruction."""
    image = np.asarray(batch["images"][:1, 0], np.float32)
    out = jax.device_get(picture_function(nets)(state["params"], state["batch_stats"], image))
    pictures = {"target": image[0], "disparity": viz.colorize_disparity(1.0 / out["depth"][0])}
    if "reconstruction" in out:
        pictures["reconstruction"] = np.asarray(out["reconstruction"][0])
    return pictures
