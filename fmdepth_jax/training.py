"""Training: state, optimiser and schedule, the pure train step, and the loop around it.

The state is an explicit pytree (DESIGN.md §4)::

    {"step": int32[], "params": {"depth", "pose", "feature"}, "batch_stats": {...same keys},
     "opt_state": optax state, "rng": uint32[2], "nonfinite": int32[]}

``make_train_step`` returns one pure ``state, batch -> state, metrics`` function; the loop in
``train`` jits it once with the state replicated and the batch sharded over the ``('data',)``
mesh, and handles logging, checkpoints, signals and the final evaluation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import signal
import time
from typing import Any, Callable, Iterator

import jax
import jax.flatten_util
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging

from fmdepth_jax import compiler, geometry, objective, parallel
from fmdepth_jax.models import DepthNet, FeatureNet, PoseNet

State = dict[str, Any]
Batch = dict[str, jax.Array]


# ----------------------------------------------------------------------------------------------
# Models and the forward pass shared by training, refinement and evaluation.
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Networks:
    """The three Linen modules of a run plus what the forward pass needs to know of the data."""

    depth: DepthNet
    pose: PoseNet
    feature: FeatureNet
    frame_ids: tuple
    objective_config: objective.ObjectiveConfig
    feature_mode: str  # "frozen" | "joint" | "autoencoder" (FeatureNet pre-training alone)

    @property
    def temporal_ids(self) -> tuple[int, ...]:
        return tuple(f for f in self.frame_ids[1:] if f != "s")

    @property
    def stereo(self) -> bool:
        return "s" in self.frame_ids


def _dtype(name: str):
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


def build_networks(config: ml_collections.ConfigDict) -> Networks:
    """Builds the modules and the objective configuration from a run config."""
    model, loss = config.model, config.loss
    frame_ids = tuple(config.data.frame_ids)
    stereo = "s" in frame_ids
    depth = DepthNet(num_layers=model.depth_layers, decoder=model.depth_decoder,
                     dtype=_dtype(model.dtype), **dict(model.get("depth_kwargs", {})))
    pose = PoseNet(num_layers=model.pose_layers, **dict(model.get("pose_kwargs", {})))
    feature = FeatureNet(num_layers=model.feature_layers, **dict(model.get("feature_kwargs", {})))
    automask = loss.automask if loss.automask is not None else not stereo
    obj = objective.ObjectiveConfig(
        automask=bool(automask),
        smoothness=loss.smoothness,
        smooth_orders=tuple(loss.smooth_orders),
        smooth_weight=float(loss.smooth_weight),
        fm_weight=float(loss.fm_weight),
        use_feature_metric=bool(loss.use_feature_metric),
        use_photometric=bool(loss.use_photometric),
        use_robust_l1=bool(loss.use_robust_l1),
        ssim_weight=float(loss.ssim_weight),
        stereo=stereo,
        alpha=float(loss.dis_weight),
        beta=float(loss.cvt_weight),
    )
    return Networks(depth, pose, feature, frame_ids, obj, config.train.feature_mode)


def init_variables(nets: Networks, rng: jax.Array, height: int, width: int,
                   pose_height: int, pose_width: int) -> tuple[dict, dict]:
    """Random parameters and batch statistics of the three networks: ``(params, batch_stats)``.

    The initialisers draw from an 'rbg' key derived from ``rng``: XLA compiles the init of a
    ResNet about 5x faster with it than with threefry (20 s against 95 s for the tiny config on
    a loaded 2-core CPU), and initial values need no cross-platform bit-reproducibility.
    """
    bits = jax.random.bits(rng, (4,), jnp.uint32)
    init_key = jax.random.wrap_key_data(bits, impl="rbg")
    r_depth, r_pose, r_feat = jax.random.split(init_key, 3)
    image = jnp.zeros((1, height, width, 3), jnp.float32)
    pair = jnp.zeros((1, pose_height, pose_width, 6), jnp.float32)
    variables = {
        "depth": nets.depth.init({"params": r_depth, "dropout": r_depth}, image, train=False),
        "pose": nets.pose.init(r_pose, pair, train=False),
        "feature": nets.feature.init(r_feat, image, train=False),
    }
    params = {k: v["params"] for k, v in variables.items()}
    batch_stats = {k: v.get("batch_stats", {}) for k, v in variables.items()}
    return params, batch_stats


def predict_poses(nets: Networks, params: dict, batch_stats: dict, pose_images: jax.Array, *,
                  train: bool) -> tuple[jax.Array, dict]:
    """Target->source transforms for every temporal source.

    Args:
      pose_images: [B,F,Hp,Wp,3] frames in ``frame_ids`` order (index 0 the target).
    Returns:
      (T [B,S_t,4,4] mapping target-camera points into each temporal source, new pose batch stats).
    The pose net always sees a pair in temporal order (earlier, later); for a source before the
    target its output maps source->target and is inverted (SPEC §1). All pairs go through the net
    in one call (stacked along the batch axis), so they share one set of batch statistics.
    """
    batch = pose_images.shape[0]
    pairs, inverts = [], []
    for f in nets.temporal_ids:
        source = pose_images[:, nets.frame_ids.index(f)]
        target = pose_images[:, 0]
        pairs.append(jnp.concatenate([source, target] if f < 0 else [target, source], axis=-1))
        inverts.append(f < 0)
    stacked = jnp.concatenate(pairs, axis=0)
    variables = {"params": params["pose"], "batch_stats": batch_stats["pose"]}
    if train:
        (axis_angle, translation), updates = nets.pose.apply(
            variables, stacked, train=True, mutable=["batch_stats"])
        new_stats = updates["batch_stats"]
    else:
        axis_angle, translation = nets.pose.apply(variables, stacked, train=False)
        new_stats = batch_stats["pose"]
    transforms = []
    for i, invert in enumerate(inverts):
        sl = slice(i * batch, (i + 1) * batch)
        transforms.append(geometry.pose_to_matrix(axis_angle[sl], translation[sl], invert=invert))
    return jnp.stack(transforms, axis=1), new_stats


def feature_maps(nets: Networks, params: dict, batch_stats: dict, images: jax.Array) -> jax.Array:
    """phi of every frame, [B,F,H/2,W/2,C], from FeatureNet's conv1 stage in inference mode."""
    b, f, h, w, c = images.shape
    phi = nets.feature.apply({"params": params["feature"], "batch_stats": batch_stats["feature"]},
                             images.reshape(b * f, h, w, c), method=FeatureNet.features)
    return phi.reshape((b, f) + phi.shape[1:])


def batch_objective(nets: Networks, params: dict, batch_stats: dict, batch: Batch, rng: jax.Array,
                    *, train: bool) -> tuple[jax.Array, tuple[dict, dict]]:
    """The full training objective of a batch: ``(total, (terms, new_batch_stats))``.

    Shared by the train step, validation and online refinement, so the three optimise the same
    thing. ``train`` selects batch statistics + dropout (training) or running statistics.
    """
    if nets.feature_mode == "autoencoder":
        return _autoencoder_batch_objective(nets, params, batch_stats, batch, train=train)
    r_drop, r_noise = jax.random.split(rng)
    depth_vars = {"params": params["depth"], "batch_stats": batch_stats["depth"]}
    target_input = batch["images_aug"][:, 0]
    if train:
        disparities, updates = nets.depth.apply(depth_vars, target_input, train=True,
                                                mutable=["batch_stats"], rngs={"dropout": r_drop})
        depth_stats = updates["batch_stats"]
    else:
        disparities = nets.depth.apply(depth_vars, target_input, train=False)
        depth_stats = batch_stats["depth"]

    transforms, pose_stats = predict_poses(nets, params, batch_stats, batch["pose_images_aug"], train=train)
    if nets.stereo:
        transforms = jnp.concatenate([transforms, batch["stereo_T"][:, None]], axis=1)

    images = batch["images"]
    phi_target = phi_sources = None
    if nets.objective_config.use_feature_metric:
        # The feature-metric term trains depth and pose only: FeatureNet learns from its own losses
        # (joint mode) or not at all (frozen), never from the term it defines.
        frozen_params = jax.lax.stop_gradient(params)
        phi = feature_maps(nets, frozen_params, batch_stats, images)
        phi_target, phi_sources = phi[:, 0], phi[:, 1:]
    total, terms = objective.featdepth_objective(
        disparities, images[:, 0], images[:, 1:], transforms, batch["K"], phi_target, phi_sources,
        config=nets.objective_config, rng=r_noise)
    terms = dict(terms)

    feature_stats = batch_stats["feature"]
    if nets.feature_mode == "joint":
        feat_vars = {"params": params["feature"], "batch_stats": batch_stats["feature"]}
        if train:
            (features, recs), updates = nets.feature.apply(feat_vars, images[:, 0], train=True,
                                                           mutable=["batch_stats"])
            feature_stats = updates["batch_stats"]
        else:
            features, recs = nets.feature.apply(feat_vars, images[:, 0], train=False)
        ae_total, ae_terms = objective.autoencoder_objective(recs, images[:, 0], features,
                                                             config=nets.objective_config)
        total = total + ae_total
        terms.update({f"feature_{k}": v for k, v in ae_terms.items()})
    terms["total"] = total
    new_stats = {"depth": depth_stats, "pose": pose_stats, "feature": feature_stats}
    return total, (terms, new_stats)


def _autoencoder_batch_objective(nets: Networks, params: dict, batch_stats: dict, batch: Batch, *,
                                 train: bool) -> tuple[jax.Array, tuple[dict, dict]]:
    """FeatureNet pre-training (SPEC §3, single view): L_rec + L_dis + L_cvt on every frame."""
    images = batch["images_aug"]
    b, f, h, w, c = images.shape
    # Each frame of a sample is an independent training image for the auto-encoder.
    flat = images.reshape(b * f, h, w, c)
    feat_vars = {"params": params["feature"], "batch_stats": batch_stats["feature"]}
    if train:
        (features, recs), updates = nets.feature.apply(feat_vars, flat, train=True,
                                                       mutable=["batch_stats"])
        feature_stats = updates["batch_stats"]
    else:
        features, recs = nets.feature.apply(feat_vars, flat, train=False)
        feature_stats = batch_stats["feature"]
    total, terms = objective.autoencoder_objective(recs, flat, features, config=nets.objective_config)
    terms = {f"feature_{k}": v for k, v in terms.items()}
    terms["total"] = total
    return total, (terms, dict(batch_stats, feature=feature_stats))


def predict_depth(nets: Networks, params: dict, batch_stats: dict, images: jax.Array) -> jax.Array:
    """Depth [B,H,W] at the input resolution (finest disparity upsampled bilinearly, half-pixel)."""
    disparities = nets.depth.apply({"params": params["depth"], "batch_stats": batch_stats["depth"]},
                                   images, train=False)
    finest = disparities[0][..., 0].astype(jnp.float32)
    b, h, w, _ = images.shape
    finest = jax.image.resize(finest, (b, h, w), "linear", antialias=False)
    _, depth = geometry.disp_to_depth(finest, nets.objective_config.min_depth,
                                      nets.objective_config.max_depth)
    return depth


# ----------------------------------------------------------------------------------------------
# Optimiser and schedule.
# ----------------------------------------------------------------------------------------------
def learning_rate_schedule(base_lr: float, steps_per_epoch: int, *, warmup_steps: int = 500,
                           decay_epochs: tuple[int, ...] = (20, 30), decay_factor: float = 0.5
                           ) -> optax.Schedule:
    """SPEC §4: linear warm-up from lr/3 over ``warmup_steps``, then halved at each decay epoch."""
    # Boundaries past int32 can never be reached (and would overflow the step counter's dtype).
    boundaries = {int(e * steps_per_epoch): decay_factor for e in decay_epochs
                  if e * steps_per_epoch < 2**31 - 1}
    decay = optax.piecewise_constant_schedule(base_lr, boundaries)
    if warmup_steps <= 0:
        return decay
    warmup = optax.linear_schedule(base_lr / 3.0, base_lr, warmup_steps)
    return lambda step: jnp.where(step < warmup_steps, warmup(step), decay(step))


FROZEN_NETWORKS = {"frozen": ("feature",), "joint": (), "autoencoder": ("depth", "pose")}


def trainable_names(feature_mode: str) -> tuple[str, ...]:
    """The networks that the optimiser updates in a feature mode (the others stay fixed)."""
    if feature_mode not in FROZEN_NETWORKS:
        raise ValueError(f"train.feature_mode={feature_mode!r}; use one of {sorted(FROZEN_NETWORKS)}")
    return tuple(n for n in ("depth", "pose", "feature") if n not in FROZEN_NETWORKS[feature_mode])


def _flatten(tree: Any) -> tuple[jax.Array, Callable]:
    flat, unravel = jax.flatten_util.ravel_pytree(tree)
    return flat, unravel


def make_optimizer(config: ml_collections.ConfigDict, steps_per_epoch: int, params: dict | None = None
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Adam (no weight decay) with global-norm clipping, acting on the trainable parameters
    flattened into one vector (see ``make_train_step``)."""
    train = config.train
    schedule = learning_rate_schedule(train.lr, steps_per_epoch, warmup_steps=train.warmup_steps,
                                      decay_epochs=tuple(train.lr_decay_epochs),
                                      decay_factor=train.lr_decay_factor)
    tx = optax.chain(optax.clip_by_global_norm(train.grad_clip), optax.adam(schedule))
    return tx, schedule


def create_state(params: dict, batch_stats: dict, tx: optax.GradientTransformation, rng: jax.Array,
                 feature_mode: str = "joint") -> State:
    trainable = {n: params[n] for n in trainable_names(feature_mode)}
    return {
        "step": jnp.zeros((), jnp.int32),
        "params": params,
        "batch_stats": batch_stats,
        "opt_state": tx.init(_flatten(trainable)[0]),
        "rng": jnp.asarray(jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key)
                           else rng, jnp.uint32),
        "nonfinite": jnp.zeros((), jnp.int32),
    }


def make_train_step(nets: Networks, tx: optax.GradientTransformation, schedule: optax.Schedule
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
            "opt_state": jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_opt, state["opt_state"]),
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
        _, (terms, _) = batch_objective(nets, state["params"], state["batch_stats"], batch, rng,
                                        train=False)
        return {k: v for k, v in terms.items() if jnp.ndim(v) == 0}

    return eval_step


def jit_train_step(train_step: Callable, mesh: jax.sharding.Mesh) -> Callable:
    """Jits the train step once: state replicated and donated, batch sharded over ``data``."""
    jitted = compiler.jit(train_step, in_shardings=(parallel.replicated(mesh), parallel.batch_sharded(mesh)),
                     out_shardings=(parallel.replicated(mesh), parallel.replicated(mesh)),
                     donate_argnums=(0,))
    return parallel.compile_then_sync(jitted, "train step")


# ----------------------------------------------------------------------------------------------
# Host-side helpers of the loop.
# ----------------------------------------------------------------------------------------------
class NonFiniteError(RuntimeError):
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


def format_progress(step: int, num_steps: int, metrics: dict, steps_per_s: float,
                    images_per_s: float) -> str:
    """One progress line: step, loss terms, lr, speed and ETA."""
    remaining = (num_steps - step) / steps_per_s if steps_per_s > 0 else float("inf")
    eta = time.strftime("%H:%M:%S", time.gmtime(remaining)) if math.isfinite(remaining) else "?"
    keys = ["total", "photometric", "smoothness", "feature_metric", "feature_rec"]
    terms = " ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)
    return (f"step {step}/{num_steps} {terms} lr={metrics.get('lr', float('nan')):.2e} "
            f"{steps_per_s:.2f} steps/s {images_per_s:.1f} img/s ETA {eta}")


def mean_metrics(history: list[dict]) -> dict:
    return {k: float(np.mean([h[k] for h in history])) for k in history[0]} if history else {}


# ----------------------------------------------------------------------------------------------
# The loop.
# ----------------------------------------------------------------------------------------------
MODEL_INPUT_KEYS = ("images", "images_aug", "pose_images_aug", "K", "stereo_T")


def model_inputs(batch: dict, nets: Networks) -> dict:
    """The keys of a pipeline batch that the train step consumes (ground truth stays on the host)."""
    keys = [k for k in MODEL_INPUT_KEYS if k != "stereo_T" or nets.stereo]
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"batch lacks {missing}; it has {sorted(batch)}. Is data.frame_ids "
                       f"{nets.frame_ids} consistent with the data source?")
    return {k: np.asarray(batch[k], np.float32) for k in keys}


def steps_per_epoch(num_samples: int, global_batch_size: int) -> int:
    if num_samples < global_batch_size:
        raise ValueError(f"the training split has {num_samples} samples, fewer than one batch of "
                         f"{global_batch_size}; lower train.batch_size or add data.")
    return num_samples // global_batch_size


def _save_config(config: ml_collections.ConfigDict, workdir: pathlib.Path) -> None:
    if jax.process_index() != 0:
        return
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2, sort_keys=True))


def _load_params_from(path: str, params: dict, batch_stats: dict) -> tuple[dict, dict]:
    """Initialises matching networks from another run's checkpoint or a converted .msgpack file."""
    from fmdepth_jax import checkpointing

    path_obj = pathlib.Path(path)
    if path_obj.suffix == ".msgpack":
        from fmdepth_jax.models import convert

        loaded = convert.load_variables(path_obj)
    else:
        directory = path_obj / "checkpoints" if (path_obj / "checkpoints").is_dir() else path_obj
        if not directory.is_dir():
            raise FileNotFoundError(f"init_from={path!r}: neither a .msgpack file nor a run folder")
        loaded = checkpointing.Checkpointer(directory, async_save=False).restore_raw()
    new_params, new_stats = dict(params), dict(batch_stats)
    for name in params:
        if name in loaded.get("params", {}):
            new_params[name] = loaded["params"][name]
            new_stats[name] = loaded.get("batch_stats", {}).get(name, batch_stats[name])
            logging.info("init_from %s: loaded %s", path, name)
    return new_params, new_stats


def train(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """Trains (resuming from ``workdir`` when it holds a checkpoint) and returns the final metrics.

    Also evaluates on the test split at the end when ``config.eval.at_end``.
    """
    from fmdepth_jax import checkpointing, logs
    from fmdepth_jax.data import make_source, pipeline

    workdir = pathlib.Path(workdir)
    parallel.maybe_initialize_distributed(True if config.distributed else None)
    mesh = parallel.make_data_mesh(jax.devices()[:config.num_devices] if config.num_devices else None)
    local_batch = parallel.check_batch_size(config.train.batch_size, mesh)
    _save_config(config, workdir)

    # --- Data -----------------------------------------------------------------------------
    nets = build_networks(config)
    source = make_source(config.data, "train")
    spe = steps_per_epoch(len(source), config.train.batch_size)
    num_steps = int(config.train.num_steps)
    d = config.data
    dataset = pipeline.make_dataset(
        source, height=d.height, width=d.width, pose_height=d.pose_height, pose_width=d.pose_width,
        batch_size=local_batch, seed=config.seed, shuffle=True, repeat=True, augment=d.augment,
        process_index=jax.process_index(), process_count=jax.process_count(),
        num_workers=d.num_workers, skip_unreadable=d.skip_unreadable)
    data_iter = iter(dataset)
    val_batches = _validation_batches(config, nets)

    # --- State: fresh, or resumed from the workdir (priority), or initialised from elsewhere ----
    rng = jax.random.PRNGKey(config.seed)
    params, batch_stats = compiler.jit(
        lambda r: init_variables(nets, r, d.height, d.width, d.pose_height, d.pose_width))(rng)
    if config.train.feature_mode == "frozen" and config.train.feature_init:
        params, batch_stats = _load_params_from(config.train.feature_init, params, batch_stats)
    if config.init_from:
        params, batch_stats = _load_params_from(config.init_from, params, batch_stats)
    tx, schedule = make_optimizer(config, spe, params)
    state = jax.device_put(create_state(params, batch_stats, tx, rng, config.train.feature_mode),
                           parallel.replicated(mesh))

    ckpt = checkpointing.Checkpointer(workdir / "checkpoints", keep=config.train.keep_checkpoints,
                                      keep_best=config.train.keep_best,
                                      async_save=config.train.async_checkpoints)
    if ckpt.latest_step() is not None:
        state, data_state, meta = ckpt.restore(state)
        if data_state:
            data_iter.set_state(data_state)
        logging.info("resumed from %s at step %d", ckpt.directory, int(state["step"]))
        print(f"Resumed from {ckpt.directory} at step {int(state['step'])}.", flush=True)

    train_step = jit_train_step(make_train_step(nets, tx, schedule), mesh)
    eval_step = parallel.compile_then_sync(compiler.jit(make_eval_step(nets)), "eval step")
    writer = logs.MetricWriter(workdir)
    n_params = sum(x.size for x in jax.tree.leaves(state["params"]))
    print(f"Training {num_steps} steps ({num_steps / spe:.2f} epochs of {len(source)} samples), "
          f"global batch {config.train.batch_size} on {mesh.devices.size} device(s), "
          f"{n_params / 1e6:.1f} M parameters; workdir {workdir}", flush=True)

    # --- Loop -------------------------------------------------------------------------------
    start_step = int(state["step"])
    history: list[dict] = []
    consecutive_nonfinite = 0
    t_last, step_last = time.time(), start_step
    step = start_step
    last_val = None
    with StopRequested() as stop:
        for step in range(start_step, num_steps):
            batch = next(data_iter)
            state, metrics = train_step(state, parallel.to_global(model_inputs(batch, nets), mesh))
            metrics = jax.device_get(metrics)
            history.append(metrics)
            consecutive_nonfinite = consecutive_nonfinite + 1 if metrics["skipped"] else 0
            if consecutive_nonfinite >= config.train.max_consecutive_nonfinite:
                ckpt.close()
                raise NonFiniteError(
                    f"{consecutive_nonfinite} consecutive steps (up to step {step + 1}) had a non-finite "
                    f"loss or gradient; the updates were skipped ({int(state['nonfinite'])} in all). "
                    f"Lower train.lr, check the data for NaNs, or raise "
                    f"train.max_consecutive_nonfinite.")
            done = step + 1
            if done % config.train.log_every == 0 or done == num_steps:
                now = time.time()
                rate = (done - step_last) / max(now - t_last, 1e-9)
                means = mean_metrics(history)
                means["nonfinite_total"] = float(int(state["nonfinite"]))
                print(format_progress(done, num_steps, means, rate, rate * config.train.batch_size),
                      flush=True)
                writer.scalars(done, means)
                history, t_last, step_last = [], now, done
            if val_batches and (done % config.train.val_every == 0 or done == num_steps):
                last_val = _validate(eval_step, state, val_batches)
                writer.scalars(done, last_val, prefix="val")
            if done % config.train.image_every == 0:
                writer.images(done, _picture_row(nets, state, batch))
            if done % config.train.checkpoint_every == 0 and done != num_steps:
                ckpt.save(done, state, data_iter.get_state(),
                          val_loss=last_val["total"] if last_val else None)
            if stop:
                print(f"{stop.signal_name} received: saving a checkpoint at step {done} and stopping.",
                      flush=True)
                break
        else:
            done = num_steps
    done = int(state["step"])
    ckpt.save(done, state, data_iter.get_state(), val_loss=last_val["total"] if last_val else None,
              force=True)
    ckpt.close()
    writer.flush()
    result = {"step": done, "stopped_by": stop.signal_name, "val": last_val}
    if stop:
        writer.close()
        return result
    if config.eval.at_end:
        from fmdepth_jax.evaluation import run as eval_run

        result["eval"] = eval_run.evaluate_checkpoint(config, workdir, nets=nets, state=state)
    writer.close()
    return result


def _validation_batches(config: ml_collections.ConfigDict, nets: Networks) -> list[dict]:
    """A fixed, un-augmented set of validation batches (empty when there is no validation split)."""
    from fmdepth_jax.data import make_source, pipeline

    if config.train.val_batches <= 0:
        return []
    try:
        source = make_source(config.data, "val")
    except FileNotFoundError as error:
        logging.warning("no validation split (%s): best-checkpoint tracking is off", error)
        return []
    d = config.data
    bs = min(config.train.batch_size, len(source))
    dataset = pipeline.make_dataset(
        source, height=d.height, width=d.width, pose_height=d.pose_height, pose_width=d.pose_width,
        batch_size=bs, seed=config.seed, shuffle=False, repeat=False, augment=False)
    batches = []
    for batch in dataset:
        batches.append(model_inputs(batch, nets))
        if len(batches) >= config.train.val_batches:
            break
    return batches


def _validate(eval_step: Callable, state: State, batches: list[dict]) -> dict:
    results = [jax.device_get(eval_step(state, b)) for b in batches]
    return {k: float(np.mean([r[k] for r in results])) for k in results[0]}


def _picture_row(nets: Networks, state: State, batch: dict) -> dict:
    """Target, predicted disparity (magma-like) and, when FeatureNet is trained, its reconstruction."""
    from fmdepth_jax import viz

    image = np.asarray(batch["images"][:1, 0], np.float32)
    params, stats = jax.device_get(state["params"]), jax.device_get(state["batch_stats"])
    depth = np.asarray(predict_depth(nets, params, stats, jnp.asarray(image)))[0]
    pictures = {"target": image[0], "disparity": viz.colorize_disparity(1.0 / depth)}
    if nets.feature_mode == "joint":
        _, recs = nets.feature.apply({"params": params["feature"], "batch_stats": stats["feature"]},
                                     jnp.asarray(image), train=False)
        pictures["reconstruction"] = np.asarray(recs[0][0])
    return pictures
