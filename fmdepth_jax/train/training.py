"""Training: state, optimiser and schedule, the pure train step, and the loop around it.

The state is an explicit pytree (docs/design.md §6.1)::

    {"step": int32[], "params": {"depth", "pose", "feature"}, "batch_stats": {...same keys},
     "opt_state": optax state, "rng": uint32[2], "nonfinite": int32[]}

``make_train_step`` returns one pure ``state, batch -> state, metrics`` function; the loop in
``train`` jits it once with the state replicated and the batch sharded over the ``('data',)``
mesh, and handles logging, checkpoints and signals. The networks and the batch objective live in
``fmdepth_jax.system`` (re-exported here); the evaluation after training is ``train.py``'s
(``fmdepth_jax.train.experiment``), so this module imports nothing above it.
"""

from __future__ import annotations

import collections
import math
import pathlib
import shutil
import signal
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging

from fmdepth_jax.runtime import compile_watch, compiler, files, parallel
from fmdepth_jax.runtime.errors import ConfigError, DataError, UserError

# The system's names stay importable from here (older notebooks import them from this module).
from fmdepth_jax.system import (  # noqa: F401
    MODEL_INPUT_KEYS,
    Batch,
    Networks,
    batch_objective,
    build_networks,
    feature_maps,
    init_variables,
    model_inputs,
    predict_depth,
    predict_poses,
    variable_shapes,
)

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


# ----------------------------------------------------------------------------------------------
# The jitted functions of train(), kept for the next call in the same process. jax caches a trace
# and its compilation per function object, and train() would build new ones each call: a notebook,
# a resumed run or a test calling train() again would trace the step anew (5-10 s for the tiny test
# model, more for the paper's) and reload it from the persistent cache. The key is everything the
# functions depend on, so a changed config gets new ones.
# ----------------------------------------------------------------------------------------------
_KEPT_FUNCTIONS: collections.OrderedDict = collections.OrderedDict()
_KEPT_FUNCTIONS_MAX = 4


def _trace_settings() -> tuple:
    """What else a trace depends on: the library's compiler options and convolution paths."""
    from fmdepth_jax.models.ops import conv

    return tuple(sorted(compiler.options().items())), conv.fast_paths_enabled()


def _kept(key: tuple, build: Callable[[], Any]) -> Any:
    key = key + _trace_settings()
    if key in _KEPT_FUNCTIONS:
        _KEPT_FUNCTIONS.move_to_end(key)
        return _KEPT_FUNCTIONS[key]
    value = _KEPT_FUNCTIONS[key] = build()
    while len(_KEPT_FUNCTIONS) > _KEPT_FUNCTIONS_MAX:
        _KEPT_FUNCTIONS.popitem(last=False)
    return value


def train_functions(
    config: ml_collections.ConfigDict, nets: Networks, steps_per_epoch: int, mesh: jax.sharding.Mesh
) -> tuple[optax.GradientTransformation, Callable, Callable]:
    """``(tx, train_step, eval_step)`` as train() runs them: the optimiser, the jitted train step
    (``jit_train_step``) and the jitted validation step, the same objects for the same networks,
    optimiser settings and mesh within a process (see above)."""
    key = ("steps", nets, mesh, int(steps_per_epoch)) + _optimizer_settings(config)

    def build():
        tx, schedule = make_optimizer(config, steps_per_epoch)
        train_step = jit_train_step(make_train_step(nets, tx, schedule), mesh)
        eval_step = parallel.compile_then_sync(compiler.jit(make_eval_step(nets)), "eval step")
        return tx, train_step, eval_step

    return _kept(key, build)


def jit_train_step(train_step: Callable, mesh: jax.sharding.Mesh) -> Callable:
    """Jits the train step once: state replicated and donated, batch sharded over ``data``."""
    jitted = compiler.jit(
        train_step,
        in_shardings=(parallel.replicated(mesh), parallel.batch_sharded(mesh)),
        out_shardings=(parallel.replicated(mesh), parallel.replicated(mesh)),
        donate_argnums=(0,),
    )
    return parallel.compile_then_sync(jitted, "train step")


# ----------------------------------------------------------------------------------------------
# Host-side helpers of the loop.
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# The loop.
# ----------------------------------------------------------------------------------------------
def steps_per_epoch(num_samples: int, global_batch_size: int) -> int:
    if num_samples < global_batch_size:
        raise ConfigError(
            f"the training split has {num_samples} samples, fewer than one batch of "
            f"{global_batch_size}; lower train.batch_size or add data."
        )
    return num_samples // global_batch_size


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
    import json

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
    from fmdepth_jax.train import checkpointing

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
    import json

    from fmdepth_jax.runtime.errors import first_line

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


def initial_weight_sources(
    config: ml_collections.ConfigDict,
) -> list[tuple[str, str, list | None, tuple]]:
    """``(field, path, targets, encoder_only_ok)`` of every configured weight source, in the order
    they are applied (later ones overwrite earlier ones): the ImageNet encoders (``init.*``), the
    pre-trained FeatureNet (``train.feature_init``), then ``init_from`` (every network it holds)."""
    frozen = ("feature",) if config.train.feature_mode == "frozen" else ()
    sources = [
        (f"init.{net}_encoder", config.init.get(f"{net}_encoder", ""), [(net, "encoder")], ())
        for net in ("depth", "pose", "feature")
    ]
    sources.append(("train.feature_init", config.train.feature_init, [("feature",)], frozen))
    sources.append(("init_from", config.init_from, None, frozen))
    return [s for s in sources if s[1]]


def initial_variables(
    config: ml_collections.ConfigDict, nets: Networks, *, sources: bool = True
) -> tuple[dict, dict]:
    """The starting ``(params, batch_stats)`` of a fresh run: random (from ``config.seed``), then
    every configured source (``sources=False``: random only, the template a resumed run restores into).

    Every source is read and checked against the parameter shapes (traced, not compiled) first,
    so a missing, wrong-kind or wrong-architecture file fails before anything is compiled; each
    print one line of what it filled (``fmdepth_jax.weights``).
    """
    from fmdepth_jax import weights as weights_lib

    d = config.data
    sizes = (int(d.height), int(d.width), int(d.pose_height), int(d.pose_width))

    def init(r):
        return init_variables(nets, r, *sizes)

    params, batch_stats = _kept(("shapes", nets) + sizes, lambda: variable_shapes(nets, d))
    lines = []
    for field, path, targets, encoder_only_ok in initial_weight_sources(config) if sources else ():
        params, batch_stats, line = weights_lib.fill(
            params,
            batch_stats,
            weights_lib.read(path),
            targets,
            what=field,
            encoder_only_ok=encoder_only_ok,
            announce=False,
        )
        lines.append(line)
    if sources:
        _warn_about_the_start(config, params)
    for line in lines:
        print(line, flush=True)
    if not any(
        isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves((params, batch_stats))
    ):
        return params, batch_stats
    fresh = _kept(("init", nets) + sizes, lambda: compiler.jit(init))(
        jax.random.PRNGKey(config.seed)
    )
    return jax.tree.map(
        lambda mine, new: new if isinstance(mine, jax.ShapeDtypeStruct) else mine,
        (params, batch_stats),
        fresh,
    )


def _warn_about_the_start(config: ml_collections.ConfigDict, params: dict) -> None:
    """One warning line for a start that is allowed but rarely meant: KITTI from scratch, or a frozen
    FeatureNet that nothing initialised (the feature-metric term would measure random features)."""

    def random_leaves(tree):
        return any(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves(tree))

    if config.data.name.startswith("kitti") and config.train.feature_mode != "autoencoder":
        scratch = [n for n in ("depth", "pose") if random_leaves(params[n]["encoder"])]
        if scratch:
            logging.warning(
                "%s encoder(s) start from random weights (no init.*_encoder or init_from): the "
                "paper starts from ImageNet ResNets (docs/data.md says where to get them).",
                " and ".join(scratch),
            )
    elif config.data.name.startswith("kitti") and random_leaves(params["feature"]["encoder"]):
        logging.warning(
            "FeatureNet's encoder starts from random weights (init.feature_encoder is empty): "
            "the paper starts it from an ImageNet ResNet-50 (docs/data.md)."
        )
    if (
        config.train.feature_mode == "frozen"
        and config.loss.use_feature_metric
        and random_leaves(params["feature"]["encoder"])
    ):
        logging.warning(
            "FeatureNet is frozen at its random initialisation (train.feature_init and init_from "
            "give none): the feature-metric term will compare random features. Pass a stage-1 "
            "run as --config.train.feature_init (README: 'The two stages')."
        )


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
    from fmdepth_jax import config_base
    from fmdepth_jax.runtime import lock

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
    from fmdepth_jax.data import check_files, make_source
    from fmdepth_jax.runtime import logs
    from fmdepth_jax.train import checkpointing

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


def data_mesh(config: ml_collections.ConfigDict) -> jax.sharding.Mesh:
    """The ``('data',)`` mesh over ``config.num_devices`` devices (0: all of them)."""
    if config.num_devices > len(jax.devices()):
        raise ConfigError(
            f"num_devices={config.num_devices}, but there are {len(jax.devices())} "
            f"device(s); use 0 (all of them) or at most {len(jax.devices())}"
        )
    return parallel.make_data_mesh(
        jax.devices()[: config.num_devices] if config.num_devices else None
    )


def training_dataset(config: ml_collections.ConfigDict, source, local_batch: int, seed: int):
    """The training pipeline over ``source``: shuffled, repeated, augmented as ``config.data`` says,
    this process's slice (``pipeline.make_dataset``)."""
    from fmdepth_jax.data import pipeline

    d = config.data
    return pipeline.make_dataset(
        source,
        height=d.height,
        width=d.width,
        pose_height=d.pose_height,
        pose_width=d.pose_width,
        batch_size=local_batch,
        seed=seed,
        shuffle=True,
        repeat=True,
        augment=d.augment,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        num_workers=d.num_workers,
        skip_unreadable=d.skip_unreadable,
    )


def latest_saved_step(workdir: pathlib.Path) -> int | None:
    """The newest complete checkpoint step of a run folder, or None (read-only: nothing is created)."""
    from fmdepth_jax.train import checkpointing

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


def _validation_source(config: ml_collections.ConfigDict):
    """The validation split's source, or None (validation off, or no split: a warning says so)."""
    from fmdepth_jax.data import make_source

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
    from fmdepth_jax.data import pipeline

    if source is None:
        return []
    d = config.data
    bs = min(config.train.batch_size, len(source))
    dataset = pipeline.make_dataset(
        source,
        height=d.height,
        width=d.width,
        pose_height=d.pose_height,
        pose_width=d.pose_width,
        batch_size=bs,
        seed=config.seed,
        shuffle=False,
        repeat=False,
        augment=False,
        skip_unreadable=d.skip_unreadable,
    )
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


def picture_function(nets: Networks) -> Callable:
    """``(params, batch_stats, image [1,H,W,3]) -> {"depth" [1,H,W], "reconstruction" (joint
    FeatureNet only) [1,H,W,3]}``, jitted once per networks: one program instead of an eager
    operation at a time."""

    def picture(params, batch_stats, image):
        out = {"depth": predict_depth(nets, params, batch_stats, image)}
        if nets.feature_mode == "joint":
            _, recs = nets.feature.apply(
                {"params": params["feature"], "batch_stats": batch_stats["feature"]},
                image,
                train=False,
            )
            out["reconstruction"] = recs[0]
        return out

    return _kept(("picture", nets), lambda: compiler.jit(picture))


def _picture_row(nets: Networks, state: State, batch: dict) -> dict:
    """Target, predicted disparity (magma-like) and, when FeatureNet is trained, its reconstruction."""
    from fmdepth_jax.analysis import viz

    image = np.asarray(batch["images"][:1, 0], np.float32)
    out = jax.device_get(picture_function(nets)(state["params"], state["batch_stats"], image))
    pictures = {"target": image[0], "disparity": viz.colorize_disparity(1.0 / out["depth"][0])}
    if "reconstruction" in out:
        pictures["reconstruction"] = np.asarray(out["reconstruction"][0])
    return pictures


def state_template(
    config: ml_collections.ConfigDict,
    nets: Networks,
    tx: optax.GradientTransformation,
    rng: jax.Array,
    mesh: jax.sharding.Mesh,
) -> State:
    """``create_state``'s shapes as ``jax.ShapeDtypeStruct`` leaves, replicated on ``mesh``: what a
    checkpoint is restored into, traced without compiling anything."""
    d = config.data
    sizes = (int(d.height), int(d.width), int(d.pose_height), int(d.pose_width))
    params, batch_stats = _kept(("shapes", nets) + sizes, lambda: variable_shapes(nets, d))
    shapes = jax.eval_shape(
        lambda p, b, r: create_state(p, b, tx, r, config.train.feature_mode),
        params,
        batch_stats,
        rng,
    )
    sharding = parallel.replicated(mesh)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)


def batch_template(
    config: ml_collections.ConfigDict, nets: Networks, source, mesh: jax.sharding.Mesh
) -> dict:
    """``model_inputs`` of one global batch as ``jax.ShapeDtypeStruct`` (the data pipeline's
    shapes: F = len(source.frame_ids) frames, the batch across every process), sharded as
    ``parallel.to_global`` places it: a program compiled for other shardings is not the one that
    jax's call of the train step looks up."""
    d, b, f = config.data, int(config.train.batch_size), len(source.frame_ids)
    shapes = {
        "images": (b, f, d.height, d.width, 3),
        "images_aug": (b, f, d.height, d.width, 3),
        "pose_images_aug": (b, f, d.pose_height, d.pose_width, 3),
        "K": (b, 3, 3),
        "stereo_T": (b, 4, 4),
    }
    keys = [k for k in MODEL_INPUT_KEYS if k != "stereo_T" or nets.stereo]
    sharding = parallel.batch_sharded(mesh)
    return {k: jax.ShapeDtypeStruct(shapes[k], jnp.float32, sharding=sharding) for k in keys}
