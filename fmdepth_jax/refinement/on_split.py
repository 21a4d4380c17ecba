"""The authors' online refinement: keep training the one model on the whole test split.

``fmdepth_jax.refinement.per_sample`` follows the paper's text (docs/method.md §7: each test
sample refined alone from the trained weights). The authors' code produced the paper's starred rows differently
(``config/cfg_kitti_fm_refine.py``): it resumes the final training checkpoint and trains on the
test split for 20 more epochs with everything of training: the augmentation, BatchNorm and dropout
in training mode, gradient clipping, Adam's state resumed, the learning rate back at its base value
and halved half way (their step at epoch 50 of 40 + 20). ``continue_training`` does that with this
project's train step (``training.make_train_step``): the same objective, the same frozen or joint
FeatureNet as the run.

Adam's moments and its step count (bias correction) come from the checkpoint when it holds them;
the schedule's own count restarts at 0, as theirs restarted its lr.
"""

from __future__ import annotations

import pathlib
import time

import jax
import ml_collections
import numpy as np
import optax

from fmdepth_jax import system
from fmdepth_jax.data import make_source
from fmdepth_jax.runtime import logs, parallel
from fmdepth_jax.train import checkpointing, training


def refinement_schedule_config(
    config: ml_collections.ConfigDict, epochs: int
) -> ml_collections.ConfigDict:
    """``config`` with the optimiser of the refinement: no warm-up, the base lr halved at ``epochs / 2``."""
    refine = config.copy_and_resolve_references()
    refine.train.warmup_steps = 0
    refine.train.lr_decay_epochs = (epochs / 2,)
    refine.train.lr_decay_factor = 0.5
    return refine


def with_resumed_adam(fresh: optax.OptState, resumed: optax.OptState) -> optax.OptState:
    """``fresh`` (``tx.init``) with every Adam state (moments and step count) taken from
    ``resumed``; the other states (the schedule's count) stay fresh."""

    def is_adam(x):
        return isinstance(x, optax.ScaleByAdamState)

    return jax.tree.map(
        lambda new, old: old if is_adam(new) else new, fresh, resumed, is_leaf=is_adam
    )


def continue_training(
    config: ml_collections.ConfigDict,
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    *,
    epochs: int,
    opt_state: optax.OptState | None = None,
    progress: bool = True,
) -> tuple[dict, dict, dict]:
    """Trains ``params`` on the config's test split for ``epochs`` epochs (module docstring).

    Args:
      config: the run config (its ``data`` names the test split; ``train`` the batch, lr, clip).
      params, batch_stats: the trained variables (host or device arrays).
      opt_state: the training run's optimiser state (``training.create_state``'s structure), or None
        for a fresh Adam.
    Returns:
      ``(params, batch_stats, info)``; ``info``: ``steps``, ``epochs``, ``samples``, ``lr`` (the
      rate of each step), ``resumed_optimizer``, ``seconds`` and ``opt_state`` (the final one).
    """
    source = make_source(
        config.data, "test"
    )  # images and neighbours only: wherever depth is does not matter
    mesh = training.data_mesh(config)
    local_batch = parallel.check_batch_size(config.train.batch_size, mesh)
    spe = training.steps_per_epoch(len(source), config.train.batch_size)
    steps = int(epochs) * spe
    tx, schedule = training.make_optimizer(refinement_schedule_config(config, epochs), spe)
    # Host copies: the train step donates its state, and the caller's arrays must outlive it.
    params, batch_stats = jax.tree.map(np.array, jax.device_get((params, batch_stats)))
    state = training.create_state(
        params, batch_stats, tx, jax.random.PRNGKey(config.seed + 1), nets.feature_mode
    )
    if opt_state is not None:
        state["opt_state"] = with_resumed_adam(
            state["opt_state"], jax.tree.map(np.array, jax.device_get(opt_state))
        )
    state = jax.device_put(state, parallel.replicated(mesh))
    train_step = training.jit_train_step(training.make_train_step(nets, tx, schedule), mesh)
    data_iter = iter(training.training_dataset(config, source, local_batch, config.seed + 1))
    rates = []
    start = time.time()
    for step in range(steps):
        batch = next(data_iter)
        state, metrics = train_step(
            state, parallel.to_global(system.model_inputs(batch, nets), mesh)
        )
        rates.append(float(jax.device_get(metrics["lr"])))
        if progress:
            logs.print_progress(
                f"refining on the test split ({epochs} epochs)", step + 1, steps, start, "steps"
            )
    info = {
        "steps": steps,
        "epochs": int(epochs),
        "samples": len(source),
        "lr": np.asarray(rates),
        "resumed_optimizer": opt_state is not None,
        "seconds": time.time() - start,
        "opt_state": jax.device_get(state["opt_state"]),
    }
    return jax.device_get(state["params"]), jax.device_get(state["batch_stats"]), info


def saved_optimizer_state(
    config: ml_collections.ConfigDict, nets: system.Networks, params: dict, batch_stats: dict, path
) -> optax.OptState | None:
    """The optimiser state of a run folder's (or its checkpoints/ folder's) newest readable
    checkpoint, restored into the structure the config's optimiser has; None for other forms of
    weights (a converted or PyTorch file holds none)."""
    path = pathlib.Path(path)
    step = None
    if path.name.isdigit() and (path / "state").is_dir():  # one step folder: checkpoints/<step>
        path, step = path.parent, int(path.name)
    directory = path / "checkpoints" if (path / "checkpoints").is_dir() else path
    if not directory.is_dir() or not any(
        c.is_dir() and c.name.isdigit() for c in directory.iterdir()
    ):
        return None
    tx, _ = training.make_optimizer(config, 1)
    template = training.create_state(
        params, batch_stats, tx, jax.random.PRNGKey(0), nets.feature_mode
    )
    reader = checkpointing.Checkpointer(directory, read_only=True)
    try:
        state, _, _ = reader.restore(template, step)
    except checkpointing.CheckpointError as error:  # e.g. saved by another feature_mode's optimiser
        print(
            f"split refinement: the optimiser state of {directory} does not fit this config "
            f"({str(error)[:200]}); Adam starts fresh",
            flush=True,
        )
        return None
    finally:
        reader.close()
    return state["opt_state"]
