"""The pure train step and its state (docs/design.md §5, §6.1): the optimiser and its schedule,
the state pytree, ``make_train_step`` and the validation objective ``make_eval_step``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import ml_collections
import optax

from fmdepth_jax.runtime.errors import ConfigError
from fmdepth_jax.system import Batch, Networks, batch_objective

State = dict[str, Any]


# ----------------------------------------------------------------------------------------------
# Optimiser and schedule.
# ----------------------------------------------------------------------------------------------
def learning_rate_schedule(
    base_lr: float,
    steps_per_epoch: int,
    *,
    warmup_steps: int = 500,
    decay_epochs: tuple[int, ...] = (20, 30),
    decay_factor: float = 0.5,
) -> optax.Schedule:
    """The schedule of docs/method.md §6: linear warm-up from lr/3 over ``warmup_steps``, then
    halved at each decay epoch."""
    # Boundaries past int32 can never be reached (and would overflow the step counter's dtype).
    boundaries = {
        int(e * steps_per_epoch): decay_factor
        for e in decay_epochs
        if e * steps_per_epoch < 2**31 - 1
    }
    decay = optax.piecewise_constant_schedule(base_lr, boundaries)
    if warmup_steps <= 0:
        return decay
    warmup = optax.linear_schedule(base_lr / 3.0, base_lr, warmup_steps)
    return lambda step: jnp.where(step < warmup_steps, warmup(step), decay(step))


FROZEN_NETWORKS = {"frozen": ("feature",), "joint": (), "autoencoder": ("depth", "pose")}


def trainable_names(feature_mode: str) -> tuple[str, ...]:
    """The networks that the optimiser updates in a feature mode (the others stay fixed)."""
    if feature_mode not in FROZEN_NETWORKS:
        raise ConfigError(
            f"train.feature_mode={feature_mode!r}; use one of {sorted(FROZEN_NETWORKS)}"
        )
    return tuple(n for n in ("depth", "pose", "feature") if n not in FROZEN_NETWORKS[feature_mode])


def _flatten(tree: Any) -> tuple[jax.Array, Callable]:
    flat, unravel = jax.flatten_util.ravel_pytree(tree)
    return flat, unravel


def make_optimizer(
    config: ml_collections.ConfigDict, steps_per_epoch: int, params: dict | None = None
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Adam (no weight decay) with global-norm clipping, acting on the trainable parameters
    flattened into one vector (see ``make_train_step``)."""
    lr, warmup_steps, decay_epochs, decay_factor, grad_clip = _optimizer_settings(config)
    schedule = learning_rate_schedule(
        lr,
        steps_per_epoch,
        warmup_steps=warmup_steps,
        decay_epochs=decay_epochs,
        decay_factor=decay_factor,
    )
    tx = optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(schedule))
    return tx, schedule


def _optimizer_settings(config: ml_collections.ConfigDict) -> tuple:
    """Every config value ``make_optimizer`` reads (hashable: ``train_functions`` keys on it)."""
    t = config.train
    return (
        float(t.lr),
        int(t.warmup_steps),
        tuple(float(e) for e in t.lr_decay_epochs),
        float(t.lr_decay_factor),
        float(t.grad_clip),
    )


def create_state(
    params: dict,
    batch_stats: dict,
    tx: optax.GradientTransformation,
    rng: jax.Array,
    feature_mode: str = "joint",
) -> State:
    trainable = {n: params[n] for n in trainable_names(feature_mode)}
    return {
        "step": jnp.zeros((), jnp.int32),
        "params": params,
        "batch_stats": batch_stats,
        "opt_state": tx.init(_flatten(trainable)[0]),
        "rng": jnp.asarray(
            jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng,
            jnp.uint32,
        ),
        "nonfinite": jnp.zeros((), jnp.int32),
    }


def make_train_step(
    nets: Networks, tx: optax.GradientTransformation, schedule: optax.Schedule
) -> Callable[[State, Batch], tuple[State, dict]]:
    """The pure train step. A non-finite loss or gradient leaves the state as it was (but the step
    advances) and adds one to ``state["nonfinite"]``; metrics report ``skipped``.

    The optimiser, the finiteness check and the keep-or-update selection run on the trainable
    parameters raveled into one vector: per-leaf optimiser arithmetic over a few hundred leaves
    compiles to as many small kernels, which cost XLA's CPU backend minutes to compile (196 s for
    the tiny config's update alone on a loaded 2-core CPU) for no run-time benefit.
    """
    names = trainable_names(nets.feature_mode)

    def train_step(state: State, batch: Batch) -> tuple[State, dict]:
        rng = jax.random.fold_in(state["rng"], state["step"])
        params = state["params"]
        trainable = {n: params[n] for n in names}

        def loss_fn(trainable_params):
            merged = dict(params, **trainable_params)
            return batch_objective(nets, merged, state["batch_stats"], batch, rng, train=True)

        (loss, (terms, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
        flat_params, unravel = _flatten(trainable)
        flat_grads, _ = _flatten(grads)
        finite = jnp.isfinite(loss) & jnp.all(jnp.isfinite(flat_grads))
        # Zeroed gradients keep NaNs out of Adam's moments; the selects below keep the old state.
        flat_grads = jnp.where(finite, flat_grads, 0.0)
        updates, new_opt = tx.update(flat_grads, state["opt_state"], flat_params)
        new_flat = jnp.where(finite, optax.apply_updates(flat_params, updates), flat_params)
        flat_stats, unravel_stats = _flatten(state["batch_stats"])
        new_flat_stats = jnp.where(finite, _flatten(new_stats)[0], flat_stats)
        new_state = {
            "step": state["step"] + 1,
            "params": dict(params, **unravel(new_flat)),
            "batch_stats": unravel_stats(new_flat_stats),
            "opt_state": jax.tree.map(
                lambda a, b: jnp.where(finite, a, b), new_opt, state["opt_state"]
            ),
            "rng": state["rng"],
            "nonfinite": state["nonfinite"] + jnp.where(finite, 0, 1).astype(jnp.int32),
        }
        metrics = {k: v.astype(jnp.float32) for k, v in terms.items() if jnp.ndim(v) == 0}
        metrics["grad_norm"] = jnp.sqrt(jnp.sum(flat_grads * flat_grads))
        metrics["lr"] = jnp.asarray(schedule(state["step"]), jnp.float32)
        metrics["skipped"] = jnp.where(finite, 0.0, 1.0)
        return new_state, metrics

    return train_step


def make_eval_step(nets: Networks) -> Callable[[State, Batch], dict]:
    """Validation objective of a batch with running statistics and no dropout."""

    def eval_step(state: State, batch: Batch) -> dict:
        rng = jax.random.fold_in(state["rng"], 2**31 - 1)  # a stream no train step uses
        _, (terms, _) = batch_objective(
            nets, state["params"], state["batch_stats"], batch, rng, train=False
        )
        return {k: v for k, v in terms.items() if jnp.ndim(v) == 0}

    return eval_step
