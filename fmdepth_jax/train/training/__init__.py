"""Training: state, optimiser and schedule, the pure train step, and the loop around it.

The state is an explicit pytree (docs/design.md §6.1)::

    {"step": int32[], "params": {"depth", "pose", "feature"}, "batch_stats": {...same keys},
     "opt_state": optax state, "rng": uint32[2], "nonfinite": int32[]}

``make_train_step`` returns one pure ``state, batch -> state, metrics`` function; the loop in
``train`` jits it once with the state replicated and the batch sharded over the ``('data',)``
mesh, and handles logging, checkpoints and signals. The networks and the batch objective live in
``fmdepth_jax.system``; the evaluation after training is ``train.py``'s
(``fmdepth_jax.train.experiment``), so this package imports nothing above it.
"""

from fmdepth_jax.train.training.compiled import (
    batch_template,
    data_mesh,
    jit_train_step,
    picture_function,
    state_template,
    train_functions,
)
from fmdepth_jax.train.training.initial import initial_variables, initial_weight_sources
from fmdepth_jax.train.training.loop import (
    NonFiniteError,
    StopRequested,
    check_first_batch,
    format_progress,
    mean_metrics,
    steps_per_epoch,
    train,
    training_dataset,
)
from fmdepth_jax.train.training.run_folder import (
    RESUMABLE_CHANGES,
    config_changes,
    identity_fields,
    latest_saved_step,
)
from fmdepth_jax.train.training.step import (
    FROZEN_NETWORKS,
    State,
    create_state,
    learning_rate_schedule,
    make_eval_step,
    make_optimizer,
    make_train_step,
    trainable_names,
)

__all__ = [
    "State",
    "learning_rate_schedule",
    "FROZEN_NETWORKS",
    "trainable_names",
    "make_optimizer",
    "create_state",
    "make_train_step",
    "make_eval_step",
    "train_functions",
    "jit_train_step",
    "data_mesh",
    "picture_function",
    "state_template",
    "batch_template",
    "RESUMABLE_CHANGES",
    "identity_fields",
    "config_changes",
    "latest_saved_step",
    "initial_weight_sources",
    "initial_variables",
    "NonFiniteError",
    "StopRequested",
    "format_progress",
    "mean_metrics",
    "steps_per_epoch",
    "train",
    "check_first_batch",
    "training_dataset",
]
