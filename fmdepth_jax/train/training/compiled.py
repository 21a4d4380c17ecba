"""The programs ``train`` compiles: the jitted train and validation steps, the TensorBoard
picture, and the shapes (state, batch) they are compiled for ahead of the first step, on the
``('data',)`` mesh of a config."""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax

from fmdepth_jax.models.ops import conv
from fmdepth_jax.runtime import compiler, parallel
from fmdepth_jax.runtime.errors import ConfigError
from fmdepth_jax.system import MODEL_INPUT_KEYS, Networks, predict_depth, variable_shapes
from fmdepth_jax.train.training.step import (
    State,
    _optimizer_settings,
    create_state,
    make_eval_step,
    make_optimizer,
    make_train_step,
)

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
