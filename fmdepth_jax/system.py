"""The FeatDepth system: the three networks of a run and the forward pass they share.

DepthNet, PoseNet and FeatureNet built from a run config (``build_networks``), their random
initial variables, pose and depth prediction, FeatureNet's feature maps and the batch objective.
Training, validation, online refinement, evaluation, prediction and the landscape tools all use
these, so they optimise and evaluate the same thing; nothing here knows about optimisers, loops or
checkpoints.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmdepth_jax import geometry, objective
from fmdepth_jax.models import DepthNet, FeatureNet, PoseNet

Batch = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class Networks:
    """The three Linen modules of a run plus what the forward pass needs to know of the data."""

    depth: DepthNet
    pose: PoseNet
    feature: FeatureNet
    frame_ids: tuple
    objective_config: objective.ObjectiveConfig
    feature_mode: str  # "frozen" | "joint" | "autoencoder" (FeatureNet pre-training alone)
    pose_pairs_separate: bool = (
        False  # one PoseNet call per pair (the authors' BatchNorm statistics)
    )
    fm_trains_featurenet: bool = (
        False  # the feature-metric gradient reaches FeatureNet (joint mode)
    )

    @property
    def temporal_ids(self) -> tuple[int, ...]:
        return tuple(f for f in self.frame_ids[1:] if f != "s")

    @property
    def stereo(self) -> bool:
        return "s" in self.frame_ids


def _dtype(name: str):
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


def _apply(module, params: dict, batch_stats: dict, x: jax.Array, *, train: bool, rngs=None):
    """``(output, batch statistics)`` of one network on ``x``: in training with the batch's statistics
    and the running ones updated (and ``rngs``, e.g. dropout's), else with the running statistics,
    which come back unchanged."""
    variables = {"params": params, "batch_stats": batch_stats}
    if not train:
        return module.apply(variables, x, train=False), batch_stats
    out, updates = module.apply(variables, x, train=True, mutable=["batch_stats"], rngs=rngs)
    return out, updates["batch_stats"]


def _module_kwargs(kwargs) -> dict:
    """A ``model.*_kwargs`` group as module attributes: lists (a JSON override, or a config.json
    read back) become tuples, since Flax modules are hashed and a list is not hashable."""

    def hashable(value):
        if isinstance(value, (list, tuple)):
            return tuple(hashable(v) for v in value)
        return value

    return {key: hashable(value) for key, value in dict(kwargs).items()}


def build_networks(config: ml_collections.ConfigDict) -> Networks:
    """Builds the modules and the objective configuration from a run config."""
    model, loss = config.model, config.loss
    frame_ids = tuple(config.data.frame_ids)
    stereo = "s" in frame_ids
    depth = DepthNet(
        num_layers=model.depth_layers,
        decoder=model.depth_decoder,
        dtype=_dtype(model.dtype),
        **_module_kwargs(model.get("depth_kwargs", {})),
    )
    pose = PoseNet(num_layers=model.pose_layers, **_module_kwargs(model.get("pose_kwargs", {})))
    feature = FeatureNet(
        num_layers=model.feature_layers, **_module_kwargs(model.get("feature_kwargs", {}))
    )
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
        # As the authors: their FeatureNet pre-training resizes each reconstruction target from the
        # previous scale's, their joint model each from the full image.
        rec_targets="direct" if config.train.feature_mode == "joint" else "cascade",
    )
    return Networks(
        depth,
        pose,
        feature,
        frame_ids,
        obj,
        config.train.feature_mode,
        pose_pairs_separate=model.get("pose_pairs", "stacked") == "separate",
        fm_trains_featurenet=bool(loss.get("fm_trains_featurenet", False)),
    )


def init_variables(
    nets: Networks, rng: jax.Array, height: int, width: int, pose_height: int, pose_width: int
) -> tuple[dict, dict]:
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


def variable_shapes(nets: Networks, data: ml_collections.ConfigDict) -> tuple[dict, dict]:
    """``(params, batch_stats)`` of ``init_variables`` at the data config's sizes as
    ``jax.ShapeDtypeStruct`` leaves: traced, nothing compiled or computed."""
    return jax.eval_shape(
        lambda r: init_variables(
            nets, r, data.height, data.width, data.pose_height, data.pose_width
        ),
        jax.ShapeDtypeStruct((2,), jnp.uint32),
    )


def predict_poses(
    nets: Networks, params: dict, batch_stats: dict, pose_images: jax.Array, *, train: bool
) -> tuple[jax.Array, dict]:
    """Target->source transforms for every temporal source.

    Args:
      pose_images: [B,F,Hp,Wp,3] frames in ``frame_ids`` order (index 0 the target).
    Returns:
      (T [B,S_t,4,4] mapping target-camera points into each temporal source, new pose batch stats).
    The pose net always sees a pair in temporal order (earlier, later); for a source before the
    target its output maps source->target and is inverted (docs/method.md §2.3). All pairs go
    through the net in one call (stacked along the batch axis), so they share one set of batch statistics; with
    ``nets.pose_pairs_separate`` (training only) each pair is its own call, as in the authors'
    ``predict_poses``, and the running statistics are updated once per pair, in frame order.
    """
    pairs, inverts = [], []
    for f in nets.temporal_ids:
        source = pose_images[:, nets.frame_ids.index(f)]
        target = pose_images[:, 0]
        pairs.append(jnp.concatenate([source, target] if f < 0 else [target, source], axis=-1))
        inverts.append(f < 0)
    calls = [[p] for p in pairs] if train and nets.pose_pairs_separate else [pairs]
    stats = batch_stats["pose"]
    outputs = []
    for call in calls:
        out, stats = _apply(
            nets.pose, params["pose"], stats, jnp.concatenate(call, axis=0), train=train
        )
        outputs.append(out)
    axis_angle = jnp.concatenate([o[0] for o in outputs], axis=0)
    translation = jnp.concatenate([o[1] for o in outputs], axis=0)
    batch = pose_images.shape[0]
    transforms = []
    for i, invert in enumerate(inverts):
        sl = slice(i * batch, (i + 1) * batch)
        transforms.append(geometry.pose_to_matrix(axis_angle[sl], translation[sl], invert=invert))
    return jnp.stack(transforms, axis=1), stats


def feature_maps(nets: Networks, params: dict, batch_stats: dict, images: jax.Array) -> jax.Array:
    """phi of every frame, [B,F,H/2,W/2,C], from FeatureNet's conv1 stage in inference mode."""
    b, f, h, w, c = images.shape
    phi = nets.feature.apply(
        {"params": params["feature"], "batch_stats": batch_stats["feature"]},
        images.reshape(b * f, h, w, c),
        method=FeatureNet.features,
    )
    return phi.reshape((b, f) + phi.shape[1:])


def batch_objective(
    nets: Networks, params: dict, batch_stats: dict, batch: Batch, rng: jax.Array, *, train: bool
) -> tuple[jax.Array, tuple[dict, dict]]:
    """The full training objective of a batch: ``(total, (terms, new_batch_stats))``.

    Shared by the train step, validation and online refinement, so the three optimise the same
    thing. ``train`` selects batch statistics + dropout (training) or running statistics.
    """
    if nets.feature_mode == "autoencoder":
        return _autoencoder_batch_objective(nets, params, batch_stats, batch, train=train)
    r_drop, r_noise = jax.random.split(rng)
    disparities, depth_stats = _apply(
        nets.depth,
        params["depth"],
        batch_stats["depth"],
        batch["images_aug"][:, 0],
        train=train,
        rngs={"dropout": r_drop},
    )

    transforms, pose_stats = predict_poses(
        nets, params, batch_stats, batch["pose_images_aug"], train=train
    )
    if nets.stereo:
        transforms = jnp.concatenate([transforms, batch["stereo_T"][:, None]], axis=1)

    images = batch["images"]
    phi_target = phi_sources = None
    if nets.objective_config.use_feature_metric:
        # The feature-metric term trains depth and pose only: FeatureNet learns from its own losses
        # (joint mode) or not at all (frozen), never from the term it defines, unless
        # loss.fm_trains_featurenet asks for the authors' joint model.
        phi_params = params if nets.fm_trains_featurenet else jax.lax.stop_gradient(params)
        phi = feature_maps(nets, phi_params, batch_stats, images)
        phi_target, phi_sources = phi[:, 0], phi[:, 1:]
    total, terms = objective.featdepth_objective(
        disparities,
        images[:, 0],
        images[:, 1:],
        transforms,
        batch["K"],
        phi_target,
        phi_sources,
        config=nets.objective_config,
        rng=r_noise,
    )
    terms = dict(terms)

    feature_stats = batch_stats["feature"]
    if nets.feature_mode == "joint":
        (features, recs), feature_stats = _apply(
            nets.feature, params["feature"], feature_stats, images[:, 0], train=train
        )
        ae_total, ae_terms = objective.autoencoder_objective(
            recs, images[:, 0], features, config=nets.objective_config
        )
        total = total + ae_total
        terms.update({f"feature_{k}": v for k, v in ae_terms.items()})
    terms["total"] = total
    new_stats = {"depth": depth_stats, "pose": pose_stats, "feature": feature_stats}
    return total, (terms, new_stats)


def _autoencoder_batch_objective(
    nets: Networks, params: dict, batch_stats: dict, batch: Batch, *, train: bool
) -> tuple[jax.Array, tuple[dict, dict]]:
    """FeatureNet pre-training (docs/method.md §5.2): L_rec + L_dis + L_cvt on every frame alone.

    The auto-encoder sees and reconstructs the un-jittered frames (flipped with the sample), as the
    authors' ``mono_autoencoder`` does with ``("color", 0, 0)``: its features are then those of the
    images that the feature-metric term compares.
    """
    images = batch["images"]
    b, f, h, w, c = images.shape
    # Each frame of a sample is an independent training image for the auto-encoder.
    flat = images.reshape(b * f, h, w, c)
    (features, recs), feature_stats = _apply(
        nets.feature, params["feature"], batch_stats["feature"], flat, train=train
    )
    total, terms = objective.autoencoder_objective(
        recs, flat, features, config=nets.objective_config
    )
    terms = {f"feature_{k}": v for k, v in terms.items()}
    terms["total"] = total
    return total, (terms, dict(batch_stats, feature=feature_stats))


def _resize_linear(x: jax.Array, height: int, width: int) -> jax.Array:
    return jax.image.resize(x, (x.shape[0], height, width), "linear", antialias=False)


def predict_disparity(
    nets: Networks,
    params: dict,
    batch_stats: dict,
    images: jax.Array,
    *,
    upsample: Callable[[jax.Array, int, int], jax.Array] = _resize_linear,
) -> tuple[jax.Array, jax.Array]:
    """(disparity, depth), both [B,H,W] at the input resolution: DepthNet's finest sigmoid
    disparity upsampled by ``upsample(x [B,h,w], H, W)`` (bilinear, half-pixel), and its depth.
    ``export`` passes an equal upsampling that ONNX converters take."""
    disparities = nets.depth.apply(
        {"params": params["depth"], "batch_stats": batch_stats["depth"]}, images, train=False
    )
    finest = disparities[0][..., 0].astype(jnp.float32)
    _, h, w, _ = images.shape
    disparity = upsample(finest, h, w)
    _, depth = geometry.disp_to_depth(
        disparity, nets.objective_config.min_depth, nets.objective_config.max_depth
    )
    return disparity, depth


def predict_depth(nets: Networks, params: dict, batch_stats: dict, images: jax.Array) -> jax.Array:
    """Depth [B,H,W] at the input resolution (finest disparity upsampled bilinearly, half-pixel)."""
    return predict_disparity(nets, params, batch_stats, images)[1]


MODEL_INPUT_KEYS = ("images", "images_aug", "pose_images_aug", "K", "stereo_T")


def model_inputs(batch: dict, nets: Networks) -> dict:
    """The keys of a pipeline batch that the train step consumes (ground truth stays on the host)."""
    keys = [k for k in MODEL_INPUT_KEYS if k != "stereo_T" or nets.stereo]
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(
            f"batch lacks {missing}; it has {sorted(batch)}. Is data.frame_ids "
            f"{nets.frame_ids} consistent with the data source?"
        )
    return {k: np.asarray(batch[k], np.float32) for k in keys}
