"""Which torch key goes to which flax leaf: the naming rules between our modules and the
reference's, the checked fill of a variables template from a state dict, and what a state dict's
keys say about its ResNet."""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from fmdepth_jax.models.resnet import STAGE_SIZES
from fmdepth_jax.weights.convert.torch_files import ConversionError

log = logging.getLogger(__name__)


FlaxPath = tuple[
    str, ...
]  # (collection, module, ..., leaf), e.g. ('params', 'encoder', 'conv1', 'kernel')


@dataclasses.dataclass(frozen=True)
class Target:
    """Where one torch tensor goes: flax path (collection first) and how its layout changes.

    transform: 'conv' (OIHW -> HWIO), 'linear' ([O,I] -> [I,O]) or 'copy'.
    """

    path: FlaxPath
    transform: str = "copy"


def _apply_transform(array: np.ndarray, transform: str) -> np.ndarray:
    if transform == "conv" and array.ndim == 4:
        return np.transpose(array, (2, 3, 1, 0))
    if transform == "linear" and array.ndim == 2:
        return array.T
    return array  # 'copy', or a wrong rank that the shape check below reports


def _torch_shape(flax_shape: tuple[int, ...], transform: str) -> tuple[int, ...]:
    """The torch shape that becomes `flax_shape` under `transform` (for error messages)."""
    if transform == "conv" and len(flax_shape) == 4:
        kh, kw, i, o = flax_shape
        return (o, i, kh, kw)
    if transform == "linear" and len(flax_shape) == 2:
        return tuple(reversed(flax_shape))
    return tuple(flax_shape)


def _flatten(tree: Mapping[str, Any], prefix: FlaxPath = ()) -> dict[FlaxPath, Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def _unflatten(flat: Mapping[FlaxPath, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, v in flat.items():
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = v
    return out


def _bn_counter_of(key: str) -> str | None:
    """'layer1.0.bn1.num_batches_tracked' -> 'layer1.0.bn1.' (the BN module prefix), else None."""
    return key[: -len("num_batches_tracked")] if key.endswith("num_batches_tracked") else None


def _fmt(path: FlaxPath) -> str:
    return "/".join(path)


def _problem_list(title: str, items: list[str], note: str = "", limit: int = 12) -> str:
    shown = "\n    ".join(items[:limit])
    more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
    return f"  {title} ({len(items)}{note}):\n    {shown}{more}"


def load_into(
    variables_template: Mapping[str, Any],
    state_dict: Mapping[str, np.ndarray],
    mapping: Mapping[str, Target],
    *,
    ignore_extras: bool = False,
    drop: Callable[[str], bool] | None = None,
    source: str = "<state dict>",
) -> dict[str, Any]:
    """Fills a variables tree from a torch state dict; returns `{collection: nested dict of np arrays}`.

    variables_template: e.g. `jax.eval_shape(model.init, ...)`; leaves need `.shape` (and `.dtype`).
    mapping: torch key -> Target, covering every template leaf exactly once (see `mapping_for`).
    drop: predicate for keys unused by design (e.g. a ResNet's `fc.*`): dropped and logged.
    ignore_extras: log and ignore other unexpected keys instead of raising.
    Each mapped BatchNorm's `num_batches_tracked` is consumed silently (flax keeps no counter).
    Raises ConversionError listing every missing, unexpected and mis-shaped key at once.
    """
    template = _flatten(variables_template)
    covered = {t.path for t in mapping.values()}
    uncovered = sorted(_fmt(p) for p in template if p not in covered)
    unknown_targets = sorted(_fmt(t.path) for t in mapping.values() if t.path not in template)
    if uncovered or unknown_targets:
        # A bug in the mapping (our code), not in the checkpoint: say so plainly.
        parts = []
        if uncovered:
            parts.append(_problem_list("flax leaves with no torch key", uncovered))
        if unknown_targets:
            parts.append(_problem_list("mapping targets absent from the model", unknown_targets))
        raise ConversionError(
            "internal: the torch->flax mapping does not match the Flax model\n" + "\n".join(parts)
        )

    bn_modules = {k[: -len("running_mean")] for k in mapping if k.endswith("running_mean")}
    missing, mismatched, extras, dropped = [], [], [], []
    out: dict[FlaxPath, np.ndarray] = {}
    for key, target in mapping.items():
        leaf = template[target.path]
        if key not in state_dict:
            missing.append(
                f"{key}  (expected torch shape {_torch_shape(tuple(leaf.shape), target.transform)}, "
                f"for flax {_fmt(target.path)})"
            )
            continue
        array = _apply_transform(np.asarray(state_dict[key]), target.transform)
        if tuple(array.shape) != tuple(leaf.shape):
            expected = _torch_shape(tuple(leaf.shape), target.transform)
            mismatched.append(
                f"{key}: expected torch shape {expected} (flax {_fmt(target.path)} "
                f"{tuple(leaf.shape)}), got {tuple(np.shape(state_dict[key]))}"
            )
            continue
        out[target.path] = np.asarray(array, dtype=getattr(leaf, "dtype", np.float32))
    for key in state_dict:
        if key in mapping:
            continue
        if _bn_counter_of(key) in bn_modules:
            continue  # the step counter of a BatchNorm we loaded: flax has no such variable
        if drop is not None and drop(key):
            dropped.append(key)
        else:
            extras.append(f"{key} {tuple(np.shape(state_dict[key]))}")
    if dropped:
        log.info(
            "%s: dropped %d tensors unused by design: %s",
            source,
            len(dropped),
            ", ".join(dropped[:8]),
        )
    if extras and ignore_extras:
        log.warning(
            "%s: ignored %d unexpected tensors (ignore_extras=True): %s",
            source,
            len(extras),
            ", ".join(extras[:8]),
        )
    problems = []
    if missing:
        problems.append(_problem_list("missing keys", missing))
    if mismatched:
        problems.append(_problem_list("shape mismatches", mismatched))
    if extras and not ignore_extras:
        problems.append(
            _problem_list(
                "unexpected keys",
                extras,
                note="; pass ignore_extras=True / --ignore_extras to skip them",
            )
        )
    if problems:
        hint = _architecture_hint(state_dict, mapping, template)
        raise ConversionError(
            f"{source}: checkpoint does not fit the model{hint}\n" + "\n".join(problems)
        )
    return _unflatten(out)


def _architecture_hint(
    state_dict: Mapping[str, Any], mapping: Mapping[str, Target], template: Mapping[FlaxPath, Any]
) -> str:
    """' (it looks like ResNet-18 ..., the model is ResNet-50 ...)' when a ResNet of the wrong depth
    or input width is the reason for a flood of missing/mismatched keys; '' otherwise."""
    expected_sd = {
        k: _ShapeOnly(_torch_shape(tuple(template[t.path].shape), t.transform))
        for k, t in mapping.items()
    }
    hints = []
    for key in mapping:
        if (
            not key.endswith("conv1.weight")
            or (key[: -len("conv1.weight")] + "layer1.0.conv1.weight") not in mapping
        ):
            continue
        prefix = key[: -len("conv1.weight")]
        want, got = resnet_layout(expected_sd, prefix), resnet_layout(state_dict, prefix)
        if got is not None and got != want:
            hints.append(
                f"{prefix or 'the ResNet'} looks like {got.describe()}, the model has {want.describe()}"
            )
    return f" ({'; '.join(hints)})" if hints else ""


@dataclasses.dataclass(frozen=True)
class _ShapeOnly:
    shape: tuple[int, ...]


# ------------------------------------------------------------------------------------------------
# Naming rules: flax module path -> torch module name


def _leaf_rule(collection: str, leaf: str, ndim: int) -> tuple[str, str]:
    """(torch leaf name, transform) for one flax leaf."""
    if collection == "params":
        if leaf == "kernel":
            return "weight", {4: "conv", 2: "linear"}.get(ndim, "copy")
        if leaf == "scale":
            return "weight", "copy"
        if leaf == "bias":
            return "bias", "copy"
    if collection == "batch_stats":
        if leaf == "mean":
            return "running_mean", "copy"
        if leaf == "var":
            return "running_var", "copy"
    raise ConversionError(f"internal: no torch counterpart for flax leaf {collection}/.../{leaf}")


_RESNET_BLOCK = re.compile(r"^(layer\d+)_(\d+)$")
_RESNET_DOWNSAMPLE = re.compile(r"^downsample_(\d+)$")


def resnet_module_name(path: tuple[str, ...]) -> str:
    """('layer1_0', 'downsample_1') -> 'layer1.0.downsample.1'; ('conv1',) -> 'conv1'."""
    parts = []
    for seg in path:
        m = _RESNET_BLOCK.match(seg) or _RESNET_DOWNSAMPLE.match(seg)
        parts.append(seg.replace("_", ".") if m else seg)
    return ".".join(parts)


def featdepth_decoder_module_name(path: tuple[str, ...]) -> str:
    """FeatDepth depth decoder: reduce4 -> reduce4.conv, crp4/1_pointwise -> crp4.0.1_pointwise.conv,
    disp4 -> disp4.0.conv (Sequential(Conv3x3, Sigmoid)); iconv/merge -> <name>.conv."""
    head = path[0]
    if head.startswith("crp") and len(path) == 2:
        return f"{head}.0.{path[1]}.conv"
    if head.startswith("disp") and len(path) == 1:
        return f"{head}.0.conv"
    if len(path) == 1:
        return f"{head}.conv"
    raise ConversionError(f"internal: unexpected FeatDepth decoder module {_fmt(path)}")


_MD2_UPCONV = re.compile(r"^upconv_(\d)_(\d)$")
_MD2_DISPCONV = re.compile(r"^dispconv_(\d)$")


def monodepth2_decoder_module_name(path: tuple[str, ...]) -> str:
    """Monodepth2 ModuleList: upconv_{i}_{j} -> decoder.{2*(4-i)+j}.conv.conv, dispconv_{s} -> decoder.{10+s}.conv."""
    m = _MD2_UPCONV.match(path[0]) if len(path) == 1 else None
    if m:
        i, j = int(m.group(1)), int(m.group(2))
        return f"decoder.{2 * (4 - i) + j}.conv.conv"
    m = _MD2_DISPCONV.match(path[0]) if len(path) == 1 else None
    if m:
        return f"decoder.{10 + int(m.group(1))}.conv"
    raise ConversionError(f"internal: unexpected Monodepth2 decoder module {_fmt(path)}")


def autoencoder_decoder_module_name(path: tuple[str, ...]) -> str:
    """Auto-encoder decoder: upconv{k}/iconv{k} (ConvBlock) -> <name>.conv.conv; disp{s} (Conv3x3) -> disp{s}.conv."""
    if len(path) == 1 and (path[0].startswith("upconv") or path[0].startswith("iconv")):
        return f"{path[0]}.conv.conv"
    if len(path) == 1 and path[0].startswith("disp"):
        return f"{path[0]}.conv"
    raise ConversionError(f"internal: unexpected auto-encoder decoder module {_fmt(path)}")


def pose_decoder_module_name(path: tuple[str, ...]) -> str:
    """FeatDepth pose decoder: plain nn.Conv2d attributes reduce, conv1, conv2, conv3."""
    if len(path) == 1:
        return path[0]
    raise ConversionError(f"internal: unexpected pose decoder module {_fmt(path)}")


def mapping_for(
    variables_template: Mapping[str, Any],
    rules: Mapping[str, tuple[str, Callable[[tuple[str, ...]], str]]],
) -> dict[str, Target]:
    """torch key -> Target for every leaf of a template.

    rules: top-level flax submodule (e.g. 'encoder') -> (torch key prefix, module-name rule), e.g.
    {'encoder': ('DepthEncoder.encoder.', resnet_module_name)}. The key '' applies to a template
    whose collections hold the modules directly (a bare encoder).
    """
    mapping: dict[str, Target] = {}
    for path, leaf in _flatten(variables_template).items():
        collection, modules, leaf_name = path[0], path[1:-1], path[-1]
        if "" in rules:
            prefix, rule = rules[""]
            inner = modules
        else:
            if not modules or modules[0] not in rules:
                raise ConversionError(f"internal: no naming rule for flax leaf {_fmt(path)}")
            prefix, rule = rules[modules[0]]
            inner = modules[1:]
        torch_leaf, transform = _leaf_rule(collection, leaf_name, len(leaf.shape))
        key = f"{prefix}{rule(inner)}.{torch_leaf}"
        if key in mapping:
            raise ConversionError(
                f"internal: torch key {key} maps to both {_fmt(mapping[key].path)} and {_fmt(path)}"
            )
        mapping[key] = Target(path, transform)
    return mapping


# ================================================================================================
# Recognising architectures
# ================================================================================================


_RESNET_DEPTHS = {
    ("basic", (2, 2, 2, 2)): 18,
    ("basic", (3, 4, 6, 3)): 34,
    ("bottleneck", (3, 4, 6, 3)): 50,
    ("bottleneck", (3, 4, 23, 3)): 101,
    ("bottleneck", (3, 8, 36, 3)): 152,
}


@dataclasses.dataclass(frozen=True)
class ResNetLayout:
    """What a torchvision-layout ResNet state dict is: block type, blocks per stage, input channels."""

    block: str
    stage_sizes: tuple[int, ...]
    in_channels: int
    width: int

    @property
    def num_layers(self) -> int | None:
        return _RESNET_DEPTHS.get((self.block, self.stage_sizes))

    def describe(self) -> str:
        name = f"ResNet-{self.num_layers}" if self.num_layers else "a non-standard ResNet"
        return (
            f"{name} ({self.block} blocks {'-'.join(map(str, self.stage_sizes))}, width {self.width}, "
            f"{self.in_channels} input channels)"
        )


def resnet_layout(state_dict: Mapping[str, Any], prefix: str = "") -> ResNetLayout | None:
    """Recognises the ResNet under `prefix` (e.g. 'DepthEncoder.encoder.'); None if there is none."""
    conv1 = state_dict.get(prefix + "conv1.weight")
    shape = tuple(conv1.shape) if hasattr(conv1, "shape") else None
    if shape is None or len(shape) != 4:
        return None
    blocks: dict[int, set[int]] = {}
    pattern = re.compile(re.escape(prefix) + r"layer(\d+)\.(\d+)\.")
    bottleneck = False
    for key in state_dict:
        m = pattern.match(key)
        if m:
            blocks.setdefault(int(m.group(1)), set()).add(int(m.group(2)))
            bottleneck |= key[m.end() :].startswith("conv3.")
    sizes = tuple(len(blocks.get(i, ())) for i in range(1, 5))
    return ResNetLayout(
        "bottleneck" if bottleneck else "basic", sizes, int(shape[1]), int(shape[0])
    )


def _encoder_prefix(state_dict: Mapping[str, Any], base: str) -> str | None:
    """'X.encoder.' (reference wrappers keep the ResNet in `.encoder`) or 'X.' or None."""
    for candidate in (f"{base}encoder.", base):
        if candidate + "conv1.weight" in state_dict:
            return candidate
    return None


def _find_resnet(
    state_dict: Mapping[str, Any], module: str, source: str
) -> tuple[str, ResNetLayout]:
    """(key prefix, layout) of the ResNet inside reference module `module` (e.g. 'DepthEncoder')."""
    prefix = _encoder_prefix(state_dict, module + ".")
    if prefix is None:
        raise ConversionError(
            f"{source}: {module} has no ResNet (expected the key {module}.encoder.conv1.weight)"
        )
    return prefix, resnet_layout(state_dict, prefix)


def _check_layout(
    layout: ResNetLayout,
    num_layers: int | None,
    in_channels: tuple[int, ...],
    where: str,
    source: str,
) -> int:
    """Returns the depth to build; raises when the checkpoint is another architecture."""
    found = layout.num_layers
    if found is None or layout.width != 64:
        raise ConversionError(
            f"{source}: {where} looks like {layout.describe()}, which is not a torchvision ResNet-18/34/50/101"
        )
    if num_layers is not None and num_layers != found:
        raise ConversionError(
            f"{source}: {where} looks like {layout.describe()}, but a ResNet-{num_layers} was expected; "
            f"pass num_layers={found} (CLI: --num_layers={found}) or use a ResNet-{num_layers} checkpoint"
        )
    if found not in STAGE_SIZES:
        raise ConversionError(
            f"{source}: {where} is {layout.describe()}; we build only ResNet-"
            f"{'/'.join(map(str, sorted(STAGE_SIZES)))}"
        )
    if layout.in_channels not in in_channels:
        raise ConversionError(
            f"{source}: {where} conv1 takes {layout.in_channels} input channels, expected "
            f"{' or '.join(map(str, in_channels))}"
        )
    return found


def _decoder_kind(state_dict: Mapping[str, Any], prefix: str) -> str | None:
    if prefix + "reduce4.conv.weight" in state_dict:
        return "featdepth"
    if prefix + "decoder.0.conv.conv.weight" in state_dict:
        return "monodepth2"
    return None
