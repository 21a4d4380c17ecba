"""Import PyTorch weights into our Flax variables: torchvision ResNets, FeatDepth, its auto-encoder.

Layout rules (torch -> flax):
    Conv2d weight [O,I,kh,kw]        -> params .../kernel [kh,kw,I,O]
    Linear weight [O,I]              -> params .../kernel [I,O]
    bias                             -> params .../bias
    BatchNorm2d weight, bias         -> params .../scale, .../bias
    BatchNorm2d running_mean/var     -> batch_stats .../mean, .../var
    BatchNorm2d num_batches_tracked  -> (nothing: flax keeps no counter; consumed with its BN)
Module names follow the tables at the top of resnet.py, depth_net.py, feature_net.py and
pose_net.py: torchvision's `layer1.0.downsample.1` is our `layer1_0/downsample_1`, FeatDepth's
`crp4.0.1_pointwise.conv` is our `crp4/1_pointwise`, and so on.

Strictness: every tensor of a checkpoint is accounted for. A missing key, an unexpected key or a
shape that does not fit raises `ConversionError` naming the key and the expected vs got shapes.
Tensors that are unused by design (a ResNet's `fc` classifier) are dropped and logged; anything
else unexpected is an error unless `ignore_extras=True` (then it is logged and ignored).

Files: `.pth`/`.pt` need torch and are read with `weights_only=True` (no arbitrary unpickling);
`.safetensors` and `.npz` are read without torch, `.npz` by this module's own reader (numeric
arrays only: never a pickle). Every zip archive (`.npz`, torch's zip format) has its members'
declared sizes checked against `ARCHIVE_LIMITS` before anything is decompressed, so an archive that
would inflate to gigabytes is refused at once. A file that is not what its suffix says raises
`ConversionError` naming it. The CLI writes the converted variables as a flax msgpack file read
back by `load_variables`:

    python -m fmdepth_jax.weights.convert featdepth.pth featdepth.msgpack            # kind=auto
    python -m fmdepth_jax.weights.convert resnet18.pth pose_encoder.msgpack \
        --kind=torchvision --num_input_images=2
    python -m fmdepth_jax.weights.convert encoder.pth md2_depth.msgpack --depth_decoder=depth.pth
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import pathlib
import re
import sys
import warnings
import zipfile
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from fmdepth_jax.runtime import errors

log = logging.getLogger(__name__)

StateDict = dict[str, np.ndarray]
FlaxPath = tuple[
    str, ...
]  # (collection, module, ..., leaf), e.g. ('params', 'encoder', 'conv1', 'kernel')

TORCH_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin", ".tar")
#: Top-level keys of training checkpoints that hold the weights (mmcv: 'state_dict'; others 'model').
_CONTAINER_KEYS = ("state_dict", "model", "model_state_dict", "state_dict_ema")
#: Input size used to trace the Flax models for parameter shapes (nothing is computed).
_TEMPLATE_HW = 64

FORMAT_NAME = "fmdepth_jax.variables"
FORMAT_VERSION = 1


class ConversionError(errors.UserError, ValueError):
    """A checkpoint does not fit the network it is converted into (message says which key, why)."""


# ================================================================================================
# Reading and writing state dicts
# ================================================================================================


def _is_torch_tensor(value: Any) -> bool:
    return (
        type(value).__module__.startswith("torch")
        and hasattr(value, "detach")
        and hasattr(value, "numpy")
    )


def _tensor_to_numpy(value: Any) -> np.ndarray:
    t = value.detach().cpu()
    if str(t.dtype) in ("torch.bfloat16", "torch.float16"):
        t = t.float()  # numpy has no bfloat16; float16 is widened too so every import is float32
    return t.numpy()


def unwrap_state_dict(obj: Any, *, source: str = "<state dict>") -> StateDict:
    """Flat `{key: np.ndarray}` from whatever a checkpoint file held.

    Descends into `state_dict` / `model` containers (mmcv training checkpoints put the weights in
    `checkpoint['state_dict']` next to 'meta' and 'optimizer'), strips the `module.` prefix of
    DataParallel models, converts torch tensors to numpy and drops non-tensor entries (e.g. the
    'height'/'width'/'use_stereo' that Monodepth2 stores in encoder.pth), logging them.
    """
    seen = []
    while isinstance(obj, Mapping):
        inner = next((k for k in _CONTAINER_KEYS if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            break
        seen.append(inner)
        obj = obj[inner]
    if not isinstance(obj, Mapping):
        raise ConversionError(
            f"{source}: expected a mapping of tensor names to tensors (a state dict), got {type(obj).__name__}"
            + (f" under {'/'.join(seen)}" if seen else "")
        )
    out: StateDict = {}
    skipped = []
    for key, value in obj.items():
        if not isinstance(key, str):
            skipped.append(repr(key))
            continue
        if _is_torch_tensor(value):
            array = _tensor_to_numpy(value)
        elif isinstance(value, np.ndarray):
            array = value
        else:
            skipped.append(key)
            continue
        if key.startswith("module."):
            key = key[len("module.") :]
        if key in out:
            raise ConversionError(
                f"{source}: key {key!r} occurs both with and without the 'module.' prefix"
            )
        out[key] = array
    if skipped:
        log.info(
            "%s: ignored %d non-tensor entries: %s", source, len(skipped), ", ".join(skipped[:10])
        )
    if not out:
        raise ConversionError(
            f"{source}: no tensors found" + (f" under {'/'.join(seen)}" if seen else "")
        )
    return out


@dataclasses.dataclass(frozen=True)
class ArchiveLimits:
    """What a zip archive of weights may declare before it is decompressed.

    The largest real file this project reads (the authors' ResNet-50 FeatDepth checkpoint with its
    optimiser state) holds well under 1 GiB, and float weights barely compress (deflate shrinks
    them by 10 % or so), so a member that declares more than ``max_ratio`` times its compressed
    size, once above ``ratio_floor`` bytes, is a decompression bomb, not weights.
    """

    max_member_bytes: int = 4 << 30
    max_total_bytes: int = 8 << 30
    max_ratio: float = 50.0
    ratio_floor: int = 64 << 20


ARCHIVE_LIMITS = ArchiveLimits()


def _gib(size: int) -> str:
    """A byte count in words: ``3.73 GiB``, ``95.0 MiB``, ``1.2 KiB``."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20)):
        if size >= scale:
            return f"{size / scale:.{2 if unit == 'GiB' else 1}f} {unit}"
    return f"{size / 2**10:.1f} KiB"


def check_archive(path: pathlib.Path, limits: ArchiveLimits = ARCHIVE_LIMITS) -> None:
    """Refuses a zip archive whose members declare more than ``limits`` allow; reads only the
    archive's directory (zipfile then never inflates a member past its declared size)."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as error:
        raise ConversionError(
            f"{path}: a damaged zip archive ({errors.first_line(error)}); fetch the file again"
        ) from error
    total = 0
    for info in members:
        total += info.file_size
        ratio = info.file_size / max(info.compress_size, 1)
        too_big = info.file_size > limits.max_member_bytes
        bomb = info.file_size > limits.ratio_floor and ratio > limits.max_ratio
        if too_big or bomb or total > limits.max_total_bytes:
            why = (
                f"{info.filename!r} declares {_gib(info.file_size)} from "
                f"{_gib(info.compress_size)} compressed ({ratio:.0f}x)"
                if bomb
                else f"{info.filename!r} declares {_gib(info.file_size)}"
                if too_big
                else f"its members declare {_gib(total)} together"
            )
            raise ConversionError(
                f"{path}: refused without decompressing: {why}, more than weights of this "
                f"project hold (fmdepth_jax.weights.convert.ARCHIVE_LIMITS); it is not a weights "
                f"file, or a damaged one"
            )


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    """The arrays of an .npz, read member by member without numpy's pickle path: every member must
    be an .npy of a numeric dtype whose header's shape accounts for exactly its bytes."""
    if not zipfile.is_zipfile(path):
        raise ConversionError(
            f"{path}: not an .npz archive (no zip structure in it): the file is damaged or of "
            f"another kind"
        )
    check_archive(path)
    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if info.is_dir():
                    continue
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with archive.open(info) as member:
                    arrays[key] = _read_npy_member(path, key, member, info.file_size)
    except ConversionError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as error:
        raise ConversionError(
            f"{path}: a damaged .npz archive ({errors.first_line(error)}); fetch the file again"
        ) from error
    return arrays


def _read_npy_member(path: pathlib.Path, key: str, member, size: int) -> np.ndarray:
    """One .npy member of an archive: header checked (numeric dtype, shape matching the bytes)."""
    fmt = np.lib.format
    version = fmt.read_magic(member)
    if version == (1, 0):
        shape, fortran, dtype = fmt.read_array_header_1_0(member)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = fmt.read_array_header_2_0(member)
    else:
        raise ConversionError(f"{path}: array {key!r} has an unknown .npy version {version}")
    if dtype.hasobject or dtype.kind not in "biufc":
        raise ConversionError(
            f"{path}: array {key!r} holds {dtype} values, not numbers; weights files hold "
            f"numeric arrays only (Python objects are never unpickled): re-save it with numeric "
            f"arrays"
        )
    expected = math.prod(shape) * dtype.itemsize
    header = member.tell()
    if header + expected != size:
        raise ConversionError(
            f"{path}: array {key!r} declares shape {tuple(shape)} of {dtype} ({expected} bytes) "
            f"but its member holds {size - header}; the file is damaged"
        )
    array = np.empty(shape, dtype, order="F" if fortran else "C")
    view = memoryview(array.reshape(-1, order="A")).cast("B") if expected else memoryview(b"")
    done = 0
    while done < expected:
        count = member.readinto(view[done:])
        if not count:
            raise ConversionError(f"{path}: array {key!r} is cut short; the file is damaged")
        done += count
    return array


def _read_safetensors(path: pathlib.Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    try:
        return load_file(str(path))
    except Exception as error:  # safetensors raises its own SafetensorError, and OSError
        raise ConversionError(
            f"{path}: not a readable .safetensors file ({errors.first_line(error)}); it is "
            f"damaged or of another kind"
        ) from error


def _torch_load(path: pathlib.Path) -> Any:
    try:
        import torch
    except ImportError as e:
        raise ConversionError(
            f"{path}: reading a PyTorch checkpoint ({path.suffix}) needs torch, which is not installed. "
            "Install it (pip install torch, the CPU build is enough) or convert the file to .safetensors "
            "or .npz on a machine that has torch; those formats are read without torch."
        ) from e
    if zipfile.is_zipfile(path):  # torch's own format is a zip archive: its sizes first
        check_archive(path)
    try:
        with warnings.catch_warnings():  # torch warns of the pickle protocol of random bytes
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError (or RuntimeError) for non-tensor payloads
        raise ConversionError(
            f"{path}: torch.load(weights_only=True) refused the file ({_torch_reason(e)}). "
            "It is damaged, not a PyTorch file, or holds objects other than tensors and plain "
            "containers; we never unpickle arbitrary objects. If you trust the file, re-save only "
            "its state dict with torch (e.g. torch.save(ckpt['state_dict'], 'weights.pth')) or "
            "export it to .safetensors."
        ) from e


def _torch_reason(error: Exception) -> str:
    """The line of torch's refusal that says what it met (its first lines are about defaults)."""
    text = str(error)
    if "WeightsUnpickler error:" in text:
        detail = text.split("WeightsUnpickler error:", 1)[1].strip().splitlines()
        if detail and detail[0].strip():
            return f"{type(error).__name__}: {detail[0].strip()[:200]}"
    return errors.first_line(error, 200)


def read_state_dict(path: str | pathlib.Path) -> StateDict:
    """Reads a checkpoint file into a flat `{key: np.ndarray}` (see `unwrap_state_dict`).

    .pth/.pt/.ckpt/.bin/.tar via torch (weights_only); .safetensors and .npz without torch.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConversionError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        raw = _read_safetensors(path)
    elif suffix == ".npz":
        raw = _read_npz(path)
    elif suffix in TORCH_SUFFIXES:
        raw = _torch_load(path)
    else:
        raise ConversionError(
            f"{path}: unknown checkpoint suffix {path.suffix!r}; expected one of "
            f"{', '.join(TORCH_SUFFIXES)}, .safetensors or .npz"
        )
    return unwrap_state_dict(raw, source=str(path))


def write_state_dict(state_dict: Mapping[str, Any], path: str | pathlib.Path) -> None:
    """Writes a flat state dict as .safetensors or .npz (torch-free formats `read_state_dict` reads)."""
    path = pathlib.Path(path)
    arrays = {
        k: np.ascontiguousarray(_tensor_to_numpy(v) if _is_torch_tensor(v) else np.asarray(v))
        for k, v in state_dict.items()
    }
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.numpy import save_file

        save_file(arrays, str(path))
    elif suffix == ".npz":
        np.savez(path, **arrays)
    else:
        raise ConversionError(
            f"{path}: write_state_dict writes .safetensors or .npz, not {path.suffix!r}"
        )


# ================================================================================================
# Generic loading: a mapping torch key -> flax leaf, checked against a variables template
# ================================================================================================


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
    from fmdepth_jax.models.resnet import STAGE_SIZES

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


# ================================================================================================
# Templates (parameter shapes of our models, traced without computing anything)
# ================================================================================================


def _template(model, channels: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    x = jax.ShapeDtypeStruct((1, _TEMPLATE_HW, _TEMPLATE_HW, channels), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.PRNGKey(0), x, train=False), x)
    return {k: v for k, v in dict(variables).items()}


def encoder_template(num_layers: int, num_input_images: int = 1) -> dict[str, Any]:
    from fmdepth_jax.models.resnet import ResNetEncoder

    return _template(ResNetEncoder(num_layers, num_input_images), 3 * num_input_images)


def depth_template(num_layers: int, decoder: str) -> dict[str, Any]:
    from fmdepth_jax.models.depth_net import DepthNet

    return _template(DepthNet(num_layers=num_layers, decoder=decoder), 3)


def pose_template(num_layers: int, num_input_images: int) -> dict[str, Any]:
    from fmdepth_jax.models.pose_net import PoseNet

    return _template(
        PoseNet(num_layers=num_layers, num_input_images=num_input_images), 3 * num_input_images
    )


def feature_template(num_layers: int) -> dict[str, Any]:
    from fmdepth_jax.models.feature_net import FeatureNet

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


# ================================================================================================
# Converted files
# ================================================================================================


def save_variables(
    path: str | pathlib.Path, variables: Mapping[str, Any], *, meta: Mapping[str, Any] | None = None
) -> None:
    """Writes variables (nested dicts of arrays) as a flax msgpack file with a small header."""
    from flax import serialization

    tree = _numpy_tree(variables)
    payload = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "meta": dict(meta or {}),
        "variables": tree,
    }
    pathlib.Path(path).write_bytes(serialization.msgpack_serialize(payload))


def load_variables(path: str | pathlib.Path, *, with_meta: bool = False):
    """Reads a file written by `save_variables` / the CLI: variables (and meta if with_meta)."""
    from flax import serialization

    path = pathlib.Path(path)
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except (OSError, MemoryError):
        raise
    except Exception as error:  # msgpack and flax raise many types for bytes that are not theirs
        raise ConversionError(
            f"{path}: not a readable .msgpack file ({errors.first_line(error, 200)}); it is "
            f"damaged, or not written by `python -m fmdepth_jax.weights.convert IN OUT`"
        ) from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise ConversionError(
            f"{path}: not a {FORMAT_NAME} file (write it with "
            "`python -m fmdepth_jax.weights.convert IN OUT`)"
        )
    if payload.get("version") != FORMAT_VERSION:
        raise ConversionError(
            f"{path}: format version {payload.get('version')}, this code reads {FORMAT_VERSION}"
        )
    variables = payload["variables"]
    return (variables, payload.get("meta", {})) if with_meta else variables


def _numpy_tree(tree: Any) -> Any:
    """Nested mappings of arrays (jax or numpy) -> plain dicts of numpy arrays."""
    if isinstance(tree, Mapping):
        return {str(k): _numpy_tree(v) for k, v in tree.items()}
    return np.asarray(tree)


def summarize(variables: Mapping[str, Any]) -> dict[str, dict[str, int]]:
    """Per network (or for one variables tree): tensor and scalar counts per collection."""

    def counts(tree):
        flat = _flatten(tree)
        return {
            "tensors": len(flat),
            "params": int(sum(np.size(v) for p, v in flat.items() if p[0] == "params")),
            "batch_stats": int(sum(np.size(v) for p, v in flat.items() if p[0] == "batch_stats")),
        }

    if "params" in variables:
        return {"variables": counts(variables)}
    return {name: counts(tree) for name, tree in variables.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fmdepth_jax.weights.convert",
        description="Convert a PyTorch checkpoint (.pth/.pt via torch, .safetensors/.npz without) into a flax "
        "msgpack variables file (read it with fmdepth_jax.weights.convert.load_variables).",
    )
    parser.add_argument("input", type=pathlib.Path)
    parser.add_argument("output", type=pathlib.Path)
    parser.add_argument(
        "--kind",
        choices=KINDS,
        default="auto",
        help="torchvision: a ResNet -> encoder variables; featdepth: training checkpoint -> "
        "depth/pose(/extractor/feature); autoencoder: -> FeatureNet; monodepth2: "
        "encoder.pth (+ --depth_decoder=depth.pth) -> DepthNet(decoder='monodepth2')",
    )
    parser.add_argument(
        "--num_layers",
        type=int,
        default=None,
        help="expected ResNet depth (depth net / auto-encoder / torchvision); default: from the file",
    )
    parser.add_argument(
        "--pose_num_layers", type=int, default=None, help="expected pose ResNet depth"
    )
    parser.add_argument(
        "--num_input_images",
        type=int,
        default=1,
        help="torchvision kind: images stacked along channels (2 for a pose encoder)",
    )
    parser.add_argument(
        "--depth_decoder",
        type=pathlib.Path,
        default=None,
        help="monodepth2 kind: the depth.pth that goes with INPUT = encoder.pth",
    )
    parser.add_argument(
        "--ignore_extras", action="store_true", help="log and skip unexpected tensors"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        state_dict = read_state_dict(args.input)
        if args.depth_decoder is not None or args.kind == "monodepth2":
            if args.kind not in ("auto", "monodepth2") or args.depth_decoder is None:
                raise ConversionError(
                    "--depth_decoder=depth.pth together with --kind=monodepth2 (or auto) "
                    "converts a Monodepth2 encoder.pth + depth.pth pair"
                )
            kind = "monodepth2"
            variables = monodepth2_depth_to_flax(
                state_dict,
                read_state_dict(args.depth_decoder),
                num_layers=args.num_layers,
                ignore_extras=args.ignore_extras,
                source=f"{args.input} + {args.depth_decoder}",
            )
        else:
            kind, variables = convert_state_dict(
                state_dict,
                kind=args.kind,
                num_layers=args.num_layers,
                pose_num_layers=args.pose_num_layers,
                num_input_images=args.num_input_images,
                ignore_extras=args.ignore_extras,
                source=str(args.input),
            )
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = {"kind": kind, "source": args.input.name, "num_input_images": args.num_input_images}
    save_variables(args.output, variables, meta=meta)
    print(f"{args.input} ({len(state_dict)} tensors, kind={kind}) -> {args.output}")
    for name, c in summarize(variables).items():
        print(
            f"  {name}: {c['tensors']} tensors, {c['params']:,} params, {c['batch_stats']:,} batch-stat values"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
