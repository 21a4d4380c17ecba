"""The per-network converters: a torchvision ResNet, a FeatDepth training checkpoint, its
auto-encoder and Monodepth2's release files into the variables of our networks, each checked
against the parameter shapes of the network it fills."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fmdepth_jax.models.depth_net import DepthNet
from fmdepth_jax.models.feature_net import FeatureNet
from fmdepth_jax.models.pose_net import PoseNet
from fmdepth_jax.models.resnet import ResNetEncoder
from fmdepth_jax.weights.convert.mapping import (
    _check_layout,
    _decoder_kind,
    _encoder_prefix,
    _find_resnet,
    autoencoder_decoder_module_name,
    featdepth_decoder_module_name,
    load_into,
    mapping_for,
    monodepth2_decoder_module_name,
    pose_decoder_module_name,
    resnet_layout,
    resnet_module_name,
)
from fmdepth_jax.weights.convert.torch_files import ConversionError, StateDict

log = logging.getLogger(__name__)


#: Input size used to trace the Flax models for parameter shapes (nothing is computed).
_TEMPLATE_HW = 64


# ================================================================================================
# Templates (parameter shapes of our models, traced without computing anything)
# ================================================================================================


def _template(model, channels: int) -> dict[str, Any]:
    x = jax.ShapeDtypeStruct((1, _TEMPLATE_HW, _TEMPLATE_HW, channels), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.PRNGKey(0), x, train=False), x)
    return {k: v for k, v in dict(variables).items()}


def encoder_template(num_layers: int, num_input_images: int = 1) -> dict[str, Any]:
    return _template(ResNetEncoder(num_layers, num_input_images), 3 * num_input_images)


def depth_template(num_layers: int, decoder: str) -> dict[str, Any]:
    return _template(DepthNet(num_layers=num_layers, decoder=decoder), 3)


def pose_template(num_layers: int, num_input_images: int) -> dict[str, Any]:
    return _template(
        PoseNet(num_layers=num_layers, num_input_images=num_input_images), 3 * num_input_images
    )


def feature_template(num_layers: int) -> dict[str, Any]:
    return _template(FeatureNet(num_layers=num_layers), 3)


def _is_fc(prefix: str) -> Callable[[str], bool]:
    return lambda key: key.startswith(prefix + "fc.")


def _tile_conv1(state_dict: StateDict, key: str, num_input_images: int) -> StateDict:
    """ImageNet conv1 [64,3,7,7] -> [64,3n,7,7]: tiled along input channels, divided by n, so that n
    identical images give the ImageNet response (the reference pose encoder's initialisation)."""
    out = dict(state_dict)
    out[key] = np.concatenate([state_dict[key]] * num_input_images, axis=1) / num_input_images
    log.info(
        "tiled %s %s along input channels x%d and divided by %d",
        key,
        tuple(state_dict[key].shape),
        num_input_images,
        num_input_images,
    )
    return out


# ================================================================================================
# Converters
# ================================================================================================


def torchvision_resnet_to_flax(
    state_dict: Mapping[str, np.ndarray],
    *,
    num_layers: int | None = None,
    num_input_images: int = 1,
    prefix: str | None = None,
    ignore_extras: bool = False,
    source: str = "<state dict>",
) -> dict[str, Any]:
    """torchvision-layout ResNet (ImageNet weights, or a reference encoder) -> ResNetEncoder variables.

    Returns {'params': ..., 'batch_stats': ...} of `ResNetEncoder(num_layers, num_input_images)`
    (the subtree that goes under a net's `encoder`). num_layers=None: taken from the checkpoint.
    A 3-channel conv1 with num_input_images > 1 is tiled n times and divided by n; a conv1 that
    already has 3n channels is used as is. prefix: key prefix of the ResNet; None finds '',
    'encoder.' (Monodepth2's encoder.pth) automatically. `fc.*` is dropped (unused by design).
    """
    state_dict = dict(state_dict)
    if prefix is None:
        prefix = _encoder_prefix(state_dict, "") or ""
    layout = resnet_layout(state_dict, prefix)
    if layout is None:
        raise ConversionError(
            f"{source}: no ResNet found (no key {prefix}conv1.weight); first keys: "
            f"{', '.join(list(state_dict)[:6])}"
        )
    depth = _check_layout(layout, num_layers, (3, 3 * num_input_images), "the ResNet", source)
    if num_input_images > 1 and layout.in_channels == 3:
        state_dict = _tile_conv1(state_dict, prefix + "conv1.weight", num_input_images)
    template = encoder_template(depth, num_input_images)
    mapping = mapping_for(template, {"": (prefix, resnet_module_name)})
    return load_into(
        template,
        state_dict,
        mapping,
        ignore_extras=ignore_extras,
        drop=_is_fc(prefix),
        source=source,
    )


def _split_groups(
    state_dict: Mapping[str, np.ndarray], groups: Iterable[str]
) -> tuple[dict[str, StateDict], StateDict]:
    """Keys by top-level module name ('DepthEncoder.x' -> group 'DepthEncoder'); rest separately."""
    groups = tuple(groups)
    out: dict[str, StateDict] = {g: {} for g in groups}
    rest: StateDict = {}
    for key, value in state_dict.items():
        head = key.split(".", 1)[0]
        (out[head] if head in out else rest)[key] = value
    return {g: sd for g, sd in out.items() if sd}, rest


def _convert_net(
    group_sd: StateDict,
    template: Mapping[str, Any],
    rules: Mapping[str, tuple[str, Callable[[tuple[str, ...]], str]]],
    *,
    fc_prefix: str,
    ignore_extras: bool,
    source: str,
) -> dict[str, Any]:
    return load_into(
        template,
        group_sd,
        mapping_for(template, rules),
        ignore_extras=ignore_extras,
        drop=_is_fc(fc_prefix),
        source=source,
    )


def featdepth_checkpoint_to_flax(
    state_dict: Mapping[str, np.ndarray],
    *,
    depth_num_layers: int | None = None,
    pose_num_layers: int | None = None,
    ignore_extras: bool = False,
    source: str = "<state dict>",
) -> dict[str, dict[str, Any]]:
    """FeatDepth training checkpoint (mono_fm / mono_fm_joint / Monodepth2-style baseline) -> variables.

    state_dict: the checkpoint's `state_dict` (see `read_state_dict`), keys `DepthEncoder.*`,
      `DepthDecoder.*`, `PoseEncoder.*`, `PoseDecoder.*`, optionally `extractor.*` (the frozen
      FeatureNet encoder of mono_fm) or `Encoder.*` + `Decoder.*` (the jointly trained auto-encoder).
    Returns a dict with (present parts only):
      'depth': DepthNet(num_layers, decoder='featdepth' or 'monodepth2') variables,
      'pose': PoseNet(num_layers, num_input_images) variables,
      'extractor': {'params': {'encoder': ...}, 'batch_stats': {'encoder': ...}} for
        `FeatureNet.apply(..., method=FeatureNet.features)` (mono_fm keeps no decoder),
      'feature': full FeatureNet variables (mono_fm_joint).
    depth_num_layers / pose_num_layers: None = from the checkpoint; a different value is an error.
    """
    groups, rest = _split_groups(
        state_dict,
        (
            "DepthEncoder",
            "DepthDecoder",
            "PoseEncoder",
            "PoseDecoder",
            "extractor",
            "Encoder",
            "Decoder",
        ),
    )
    if "DepthEncoder" not in groups or "DepthDecoder" not in groups:
        heads = sorted({k.split(".", 1)[0] for k in state_dict})
        hint = (
            " It looks like an auto-encoder checkpoint: use autoencoder_checkpoint_to_flax (--kind=autoencoder)."
            if {"Encoder", "Decoder"} <= set(heads)
            else ""
        )
        raise ConversionError(
            f"{source}: not a FeatDepth training checkpoint: expected DepthEncoder.* and "
            f"DepthDecoder.* keys, found top-level modules {heads}.{hint}"
        )
    if rest:
        extras = sorted(rest)
        msg = f"{source}: {len(extras)} tensors outside the known FeatDepth modules: {', '.join(extras[:8])}"
        if not ignore_extras:
            raise ConversionError(msg + " (pass ignore_extras=True / --ignore_extras to skip them)")
        log.warning("%s (ignored)", msg)
    out: dict[str, dict[str, Any]] = {}

    enc_prefix, layout = _find_resnet(groups["DepthEncoder"], "DepthEncoder", source)
    depth = _check_layout(layout, depth_num_layers, (3,), "DepthEncoder", source)
    decoder = _decoder_kind(groups["DepthDecoder"], "DepthDecoder.")
    if decoder is None:
        raise ConversionError(
            f"{source}: DepthDecoder is neither FeatDepth's (DepthDecoder.reduce4.conv.weight) "
            "nor Monodepth2's (DepthDecoder.decoder.0.conv.conv.weight)"
        )
    dec_rule = (
        featdepth_decoder_module_name if decoder == "featdepth" else monodepth2_decoder_module_name
    )
    out["depth"] = _convert_net(
        {**groups["DepthEncoder"], **groups["DepthDecoder"]},
        depth_template(depth, decoder),
        {"encoder": (enc_prefix, resnet_module_name), "decoder": ("DepthDecoder.", dec_rule)},
        fc_prefix=enc_prefix,
        ignore_extras=ignore_extras,
        source=f"{source} [depth]",
    )
    log.info("%s: depth net ResNet-%d + %s decoder", source, depth, decoder)

    if "PoseEncoder" in groups or "PoseDecoder" in groups:
        pose_sd = {**groups.get("PoseEncoder", {}), **groups.get("PoseDecoder", {})}
        pose_prefix, layout = _find_resnet(pose_sd, "PoseEncoder", source)
        if layout.in_channels % 3:
            raise ConversionError(
                f"{source}: PoseEncoder conv1 takes {layout.in_channels} channels, not a multiple of 3"
            )
        n_images = layout.in_channels // 3
        pose_depth = _check_layout(layout, pose_num_layers, (3 * n_images,), "PoseEncoder", source)
        out["pose"] = _convert_net(
            pose_sd,
            pose_template(pose_depth, n_images),
            {
                "encoder": (pose_prefix, resnet_module_name),
                "decoder": ("PoseDecoder.", pose_decoder_module_name),
            },
            fc_prefix=pose_prefix,
            ignore_extras=ignore_extras,
            source=f"{source} [pose]",
        )
        log.info("%s: pose net ResNet-%d on %d images", source, pose_depth, n_images)

    if "extractor" in groups:
        ex_prefix, layout = _find_resnet(groups["extractor"], "extractor", source)
        ex_depth = _check_layout(layout, None, (3,), "extractor", source)
        template = feature_template(ex_depth)
        template = {c: {"encoder": v["encoder"]} for c, v in template.items() if "encoder" in v}
        out["extractor"] = _convert_net(
            groups["extractor"],
            template,
            {"encoder": (ex_prefix, resnet_module_name)},
            fc_prefix=ex_prefix,
            ignore_extras=ignore_extras,
            source=f"{source} [extractor]",
        )
    if "Encoder" in groups or "Decoder" in groups:
        out["feature"] = autoencoder_checkpoint_to_flax(
            {**groups.get("Encoder", {}), **groups.get("Decoder", {})},
            ignore_extras=ignore_extras,
            source=f"{source} [feature]",
        )
    return out


def autoencoder_checkpoint_to_flax(
    state_dict: Mapping[str, np.ndarray],
    *,
    num_layers: int | None = None,
    ignore_extras: bool = False,
    source: str = "<state dict>",
) -> dict[str, Any]:
    """FeatDepth auto-encoder checkpoint (keys `Encoder.*`, `Decoder.*`) -> FeatureNet variables."""
    groups, rest = _split_groups(state_dict, ("Encoder", "Decoder"))
    if "Encoder" not in groups or "Decoder" not in groups:
        heads = sorted({k.split(".", 1)[0] for k in state_dict})
        hint = (
            " It looks like a FeatDepth training checkpoint: use featdepth_checkpoint_to_flax (--kind=featdepth)."
            if "DepthEncoder" in heads
            else ""
        )
        raise ConversionError(
            f"{source}: not an auto-encoder checkpoint: expected Encoder.* and Decoder.* keys, "
            f"found top-level modules {heads}.{hint}"
        )
    if rest:
        msg = (
            f"{source}: {len(rest)} tensors outside Encoder/Decoder: {', '.join(sorted(rest)[:8])}"
        )
        if not ignore_extras:
            raise ConversionError(msg + " (pass ignore_extras=True / --ignore_extras to skip them)")
        log.warning("%s (ignored)", msg)
    enc_prefix, layout = _find_resnet(groups["Encoder"], "Encoder", source)
    depth = _check_layout(layout, num_layers, (3,), "Encoder", source)
    return _convert_net(
        {**groups["Encoder"], **groups["Decoder"]},
        feature_template(depth),
        {
            "encoder": (enc_prefix, resnet_module_name),
            "decoder": ("Decoder.", autoencoder_decoder_module_name),
        },
        fc_prefix=enc_prefix,
        ignore_extras=ignore_extras,
        source=source,
    )


def monodepth2_depth_to_flax(
    encoder_state_dict: Mapping[str, np.ndarray],
    decoder_state_dict: Mapping[str, np.ndarray],
    *,
    num_layers: int | None = None,
    ignore_extras: bool = False,
    source: str = "<monodepth2 files>",
) -> dict[str, Any]:
    """Monodepth2 release files (encoder.pth: `encoder.*`; depth.pth: `decoder.*`) -> DepthNet variables
    for `DepthNet(num_layers, decoder='monodepth2')`.

    The two state dicts are filed under the reference names DepthEncoder. / DepthDecoder., which is
    how keys appear in error messages. ('height', 'width', 'use_stereo' in encoder.pth are not
    tensors and are dropped by `read_state_dict`.)
    """
    merged = {f"DepthEncoder.{k}": v for k, v in encoder_state_dict.items()}
    merged.update({f"DepthDecoder.{k}": v for k, v in decoder_state_dict.items()})
    if _decoder_kind(merged, "DepthDecoder.") != "monodepth2":
        raise ConversionError(
            f"{source}: the decoder file has no Monodepth2 depth decoder "
            "(expected the key decoder.0.conv.conv.weight)"
        )
    return featdepth_checkpoint_to_flax(
        merged, depth_num_layers=num_layers, ignore_extras=ignore_extras, source=source
    )["depth"]


KINDS = ("auto", "torchvision", "featdepth", "autoencoder", "monodepth2")


def detect_kind(state_dict: Mapping[str, Any], source: str = "<state dict>") -> str:
    """'featdepth', 'autoencoder' or 'torchvision' from the key names."""
    heads = {k.split(".", 1)[0] for k in state_dict}
    if {"DepthEncoder", "DepthDecoder"} & heads:
        return "featdepth"
    if {"Encoder", "Decoder"} <= heads:
        return "autoencoder"
    if _encoder_prefix(state_dict, "") is not None:
        return "torchvision"
    raise ConversionError(
        f"{source}: cannot tell what this checkpoint is (top-level modules {sorted(heads)[:10]}); "
        "expected a FeatDepth training checkpoint (DepthEncoder.*), an auto-encoder one "
        "(Encoder.*, Decoder.*) or a torchvision ResNet (conv1.weight, layer1.0...)"
    )


def convert_state_dict(
    state_dict: Mapping[str, np.ndarray],
    *,
    kind: str = "auto",
    num_layers: int | None = None,
    pose_num_layers: int | None = None,
    num_input_images: int = 1,
    ignore_extras: bool = False,
    source: str = "<state dict>",
) -> tuple[str, dict[str, Any]]:
    """Dispatch on `kind` (auto-detected when 'auto'); returns (kind, variables)."""
    if kind not in KINDS:
        raise ConversionError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "auto":
        kind = detect_kind(state_dict, source)
    if kind == "featdepth":
        return kind, featdepth_checkpoint_to_flax(
            state_dict,
            depth_num_layers=num_layers,
            pose_num_layers=pose_num_layers,
            ignore_extras=ignore_extras,
            source=source,
        )
    if kind == "monodepth2":
        raise ConversionError(
            "kind 'monodepth2' takes two files: use monodepth2_depth_to_flax(encoder_sd, decoder_sd) "
            "or the CLI with --depth_decoder=depth.pth"
        )
    if kind == "autoencoder":
        return kind, autoencoder_checkpoint_to_flax(
            state_dict, num_layers=num_layers, ignore_extras=ignore_extras, source=source
        )
    return kind, torchvision_resnet_to_flax(
        state_dict,
        num_layers=num_layers,
        num_input_images=num_input_images,
        ignore_extras=ignore_extras,
        source=source,
    )
