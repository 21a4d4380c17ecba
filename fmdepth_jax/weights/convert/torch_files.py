"""PyTorch state-dict files: read without unpickling anything but tensors (``.pth`` through torch's
``weights_only``, ``.safetensors``, ``.npz``), zip archives checked before they are decompressed,
and written back as ``.safetensors`` / ``.npz``."""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import warnings
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np

from fmdepth_jax.runtime import errors

log = logging.getLogger(__name__)


StateDict = dict[str, np.ndarray]


TORCH_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin", ".tar")
#: Top-level keys of training checkpoints that hold the weights (mmcv: 'state_dict'; others 'model').
_CONTAINER_KEYS = ("state_dict", "model", "model_state_dict", "state_dict_ema")


class ConversionError(errors.UserError, ValueError):
    """A checkpoint does not fit the network it is converted into (message says which key, why)."""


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
    from safetensors.numpy import load_file  # optional (the test extra): .safetensors only

    try:
        return load_file(str(path))
    except Exception as error:  # safetensors raises its own SafetensorError, and OSError
        raise ConversionError(
            f"{path}: not a readable .safetensors file ({errors.first_line(error)}); it is "
            f"damaged or of another kind"
        ) from error


def _torch_load(path: pathlib.Path) -> Any:
    try:
        import torch  # optional (the parity extra): .pth and the like only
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
        from safetensors.numpy import save_file  # optional, as in _read_safetensors

        save_file(arrays, str(path))
    elif suffix == ".npz":
        np.savez(path, **arrays)
    else:
        raise ConversionError(
            f"{path}: write_state_dict writes .safetensors or .npz, not {path.suffix!r}"
        )
