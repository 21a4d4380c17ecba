"""The grain input pipeline: source samples -> resized, augmented, batched numpy.

Chain (docs/design.md §4.2), built on positions ``0..len(source)-1`` of a random-access source:

    process slice [process_index::process_count] -> seed -> shuffle -> repeat
    -> load (``source.load``, with substitution of unreadable samples) + resize with OpenCV
    -> augmentation (``random_map``: flip, colour jitter) -> batch (drop remainder)
    -> IterDataset (threads) -> optional multiprocessing prefetch

``fmdepth_jax.runtime.parallel.to_global`` places a batch on the devices as global arrays.

The pipeline works on positions rather than on the records themselves because substituting an
unreadable sample needs to know where its neighbour is in the source.

Batch dict (numpy; B = per-process batch size, F = len(source.frame_ids)):
  images          float32 [B,F,H,W,3]   in [0,1], flipped when ``flip`` but never colour-jittered
                                        (loss targets: they must see the same geometry as inputs)
  images_aug      float32 [B,F,H,W,3]   network inputs (flip and colour jitter)
  pose_images_aug float32 [B,F,Hp,Wp,3] pose-network inputs, same augmentation
  K               float32 [B,3,3]       pixel intrinsics at (H,W), mirrored when flipped
  stereo_T        float32 [B,4,4]       target -> stereo partner (only when 's' is a frame id)
  flip            float32 [B]           1 flipped, 0 not
  depth_gt        float32 [B,H,W]       nearest-resized (native size with keep_gt_native=True)
  poses_gt        float32 [B,F-1,4,4]   target -> source, conjugated by diag(-1,1,1,1) when flipped
  textureless     bool    [B,H,W]       as depth_gt
  index           int64   [B]           sample index reported by the source
  num_unreadable  int32   [B]           only with skip_unreadable: how many unreadable samples this
                                        one replaced (sum over batches = count of skipped samples)
The optional keys appear only when the source provides them. A batch is read-only: keys may share
one array (``pose_images_aug`` is ``images_aug`` when the pose size is the image size, and
``images_aug`` is ``images`` in a batch that no jitter drew; ``stack_batch``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import cv2
import grain
import numpy as np
from absl import logging

from fmdepth_jax.config_base import NOMINAL_STEREO_BASELINE
from fmdepth_jax.runtime import errors

# Colour-jitter ranges (docs/method.md §6).
BRIGHTNESS_RANGE = (0.8, 1.2)
CONTRAST_RANGE = (0.8, 1.2)
SATURATION_RANGE = (0.8, 1.2)
HUE_RANGE = (-0.1, 0.1)

# Luma weights of the ITU-R 601 greyscale that torchvision's ColorJitter (used by the reference) uses.
_GREY_WEIGHTS = np.array([0.2989, 0.587, 0.114], np.float32)

# How many consecutive source positions are tried before an unreadable run is treated as an error.
_MAX_SUBSTITUTIONS = 16

# Mirroring the x axis of both cameras conjugates a rigid transform by this matrix.
_MIRROR_X = np.diag(np.array([-1.0, 1.0, 1.0, 1.0], np.float32))

# OpenCV's own threads per reading process. The pipeline already reads in parallel (grain's read
# threads and worker processes, one sample each), and OpenCV's thread pool on top of them only adds
# hand-offs: on a 2-core host one thread read 13.7 samples per CPU-second at 0 workers against 11.2
# with OpenCV's default of one thread per core, and 24-29 against 24-26 once the resize and jitter
# were cheaper (bench/input_pipeline.py, docs/performance.md).
OPENCV_THREADS = 1


# ----------------------------------------------------------------------------------------------
# Resizing
# ----------------------------------------------------------------------------------------------
def interpolation_for(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> int:
    """OpenCV flag for resizing images: area averaging when shrinking, bilinear when enlarging.

    Area averaging is the alias-free choice for downsizing; for upsizing it degenerates towards
    nearest neighbour, so bilinear is used as soon as either side grows.
    """
    if dst_hw[0] <= src_hw[0] and dst_hw[1] <= src_hw[1]:
        return cv2.INTER_AREA
    return cv2.INTER_LINEAR


def resize_frames(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resizes every frame of [F,H,W,3] to [F,height,width,3] (dtype kept, e.g. uint8).

    One OpenCV call per frame: packing frames along channels is not an option because OpenCV 5
    area-resizes at most 4 channels at non-integer scales.
    """
    src_h, src_w = frames.shape[1:3]
    if (src_h, src_w) == (height, width):
        return frames.copy()
    flag = interpolation_for((src_h, src_w), (height, width))
    return np.stack([cv2.resize(frame, (width, height), interpolation=flag) for frame in frames])


def resize_nearest(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of a [H,W] map (depth or mask) to [height,width], dtype kept.

    INTER_NEAREST_EXACT samples at pixel centres (source row floor((r + 0.5) * H / height));
    plain INTER_NEAREST is shifted by half a pixel. Booleans go through uint8 (OpenCV has no bool).
    """
    if array.shape == (height, width):
        return array.copy()
    as_bool = array.dtype == np.bool_
    src = array.astype(np.uint8) if as_bool else array
    out = cv2.resize(src, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    return out.astype(np.bool_) if as_bool else out


# ----------------------------------------------------------------------------------------------
# Geometry of a sample (numpy: per-sample host work, no device round trip)
# ----------------------------------------------------------------------------------------------
def pixel_intrinsics(K_norm: np.ndarray, height: int, width: int) -> np.ndarray:
    """Normalised [3,3] intrinsics -> pixel intrinsics at (height, width): row 0 x width, row 1 x height."""
    K = np.array(K_norm, np.float32, copy=True)
    K[0] *= width
    K[1] *= height
    return K


def mirror_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics [3,3] of the horizontally mirrored image of width ``width``.

    Mirroring maps column u to W-1-u (pixel centres at integers), i.e. u' = fx (-X)/Z + (W-1-cx):
    the camera of the mirrored image has the same focal length and cx' = W-1-cx.
    """
    K = np.array(K, np.float32, copy=True)
    K[0, 2] = width - 1 - K[0, 2]
    return K


def mirror_poses(poses: np.ndarray) -> np.ndarray:
    """[...,4,4] rigid transforms expressed in x-mirrored camera frames: M T M, M = diag(-1,1,1,1)."""
    return (_MIRROR_X @ np.asarray(poses, np.float32) @ _MIRROR_X).astype(np.float32)


def stereo_transform_np(
    side_sign: float, flip_sign: float, baseline: float = NOMINAL_STEREO_BASELINE
) -> np.ndarray:
    """[4,4] target -> stereo-partner transform, a pure x translation (docs/method.md §2.5).

    T = I with T[0,3] = side_sign * flip_sign * baseline; side_sign is -1 for a left-camera target,
    flip_sign is -1 for a flipped sample. Numpy twin of ``fmdepth_jax.geometry.stereo_transform``.
    """
    T = np.eye(4, dtype=np.float32)
    T[0, 3] = np.float32(side_sign) * np.float32(flip_sign) * np.float32(baseline)
    return T


# ----------------------------------------------------------------------------------------------
# Colour jitter (numpy/OpenCV; same semantics as torchvision's ColorJitter on float images)
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class JitterParams:
    """One draw of colour-jitter parameters; ``order`` is a permutation of (0,1,2,3) naming the
    sequence in which brightness (0), contrast (1), saturation (2) and hue (3) are applied, drawn
    at random like the reference's ColorJitter."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[int, ...] = (0, 1, 2, 3)


def greyscale(images: np.ndarray) -> np.ndarray:
    """[...,3] RGB -> [...] luma with the ITU-R 601 weights."""
    return images @ _GREY_WEIGHTS


def _frames(images: np.ndarray) -> np.ndarray:
    """[...,H,W,3] -> a C-contiguous float32 [N,H,W,3] view (a copy only when it must)."""
    return np.ascontiguousarray(images, np.float32).reshape(-1, *images.shape[-3:])


def _clip_unit(x: np.ndarray) -> np.ndarray:
    """Clips ``x`` to [0,1] in place (no second array of the size of a sample) and returns it."""
    return np.clip(x, 0.0, 1.0, out=x)


def adjust_brightness(images: np.ndarray, factor: float) -> np.ndarray:
    """[...,H,W,3] in [0,1]: multiply by ``factor``, clip to [0,1]."""
    return _clip_unit(np.multiply(images, np.float32(factor), dtype=np.float32))


def adjust_contrast(images: np.ndarray, factor: float) -> np.ndarray:
    """[F,H,W,3] in [0,1]: blend each frame with the mean of its own greyscale image, clip.

    The greyscale mean is the luma of the channel means (the mean is linear), which spares a
    greyscale image; the blend is one 3x4 ``cv2.transform`` per frame (f I and the frame's offset),
    a single pass where numpy's broadcasts take three.
    """
    frames = _frames(images)
    f = np.float32(factor)
    out = np.empty_like(frames)
    for frame, dst in zip(frames, out):
        mean = float(np.dot(_GREY_WEIGHTS, cv2.mean(frame)[:3]))
        m = np.zeros((3, 4), np.float32)
        m[:, :3] = np.eye(3, dtype=np.float32) * f
        m[:, 3] = (1.0 - f) * mean
        cv2.transform(frame, m, dst=dst)
    return _clip_unit(out).reshape(images.shape)


def _saturation_matrix(factor: float) -> np.ndarray:
    """[3,3] float32: row c is f e_c + (1 - f) w, i.e. f x + (1 - f) grey(x) as one product."""
    f = np.float32(factor)
    return (f * np.eye(3, dtype=np.float32) + (1.0 - f) * _GREY_WEIGHTS[None, :]).astype(np.float32)


def adjust_saturation(images: np.ndarray, factor: float) -> np.ndarray:
    """[...,H,W,3] in [0,1]: blend each pixel with its greyscale value, clip.

    One 3x3 ``cv2.transform``: numpy's greyscale product over [...,3] and the two broadcasts cost
    about 10x as much on a sample's frames.
    """
    frames = _frames(images)
    tall = frames.reshape(-1, frames.shape[-2], 3)
    out = cv2.transform(tall, _saturation_matrix(factor))
    return _clip_unit(out).reshape(images.shape)


def adjust_hue(images: np.ndarray, shift: float) -> np.ndarray:
    """[...,H,W,3] in [0,1]: rotate the HSV hue by ``shift`` turns (shift in [-0.5, 0.5]).

    OpenCV converts float RGB to H in degrees [0,360), S and V in [0,1]; the pixels of every frame
    are stacked into one tall image so that one conversion handles them all. The shifted hue lies
    in [-180, 540), so a wrap by one turn, in one direction only, is ``mod(h, 360)``: the same
    float32 results (h - 360 is exact there, h + 360 is rounded as mod rounds it) without
    ``np.mod``'s floating remainder, which took most of this function's time.
    """
    shape = images.shape
    tall = _frames(images).reshape(-1, shape[-2], 3)
    hsv = cv2.cvtColor(tall, cv2.COLOR_RGB2HSV)
    hue = hsv[..., 0]
    hue += np.float32(shift * 360.0)
    turn = np.float32(360.0)
    if shift > 0:
        np.subtract(hue, turn, out=hue, where=hue >= turn)
    elif shift < 0:
        np.add(hue, turn, out=hue, where=hue < 0)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return _clip_unit(rgb).reshape(shape)


def color_jitter(images: np.ndarray, params: JitterParams) -> np.ndarray:
    """Applies one parameter draw identically to every frame of [F,H,W,3] float32 in [0,1].

    Returns a new array: every operation writes a fresh one, so ``images`` is never modified.
    """
    ops = (
        lambda x: adjust_brightness(x, params.brightness),
        lambda x: adjust_contrast(x, params.contrast),
        lambda x: adjust_saturation(x, params.saturation),
        lambda x: adjust_hue(x, params.hue),
    )
    out = np.asarray(images, np.float32)
    for i in params.order:
        out = ops[i](out)
    return out if out is not images else out.copy()


def draw_augmentation(
    rng: np.random.Generator, flip_prob: float = 0.5, jitter_prob: float = 0.5
) -> tuple[bool, JitterParams | None]:
    """One draw for a sample: (flip?, jitter parameters or None).

    Every number is always drawn, in a fixed order, so that changing a probability does not shift
    the random stream of the other decisions.
    """
    u_flip, u_jitter = rng.random(2)
    params = JitterParams(
        brightness=float(rng.uniform(*BRIGHTNESS_RANGE)),
        contrast=float(rng.uniform(*CONTRAST_RANGE)),
        saturation=float(rng.uniform(*SATURATION_RANGE)),
        hue=float(rng.uniform(*HUE_RANGE)),
        order=tuple(int(i) for i in rng.permutation(4)),
    )
    return bool(u_flip < flip_prob), (params if u_jitter < jitter_prob else None)


# ----------------------------------------------------------------------------------------------
# Per-sample stages
# ----------------------------------------------------------------------------------------------
def _check_sample(sample: dict[str, Any], num_frames: int, record: Any) -> None:
    """Raises a ValueError naming the key and shape when a source returns a malformed sample."""
    images = np.asarray(sample.get("images"))
    if (
        images.ndim != 4
        or images.shape[0] != num_frames
        or images.shape[-1] != 3
        or images.dtype != np.uint8
    ):
        raise ValueError(
            f"source.load({record!r}) returned 'images' {images.dtype} {images.shape}; expected uint8 "
            f"[F={num_frames},H,W,3] in the order of source.frame_ids (docs/design.md §4.1)."
        )
    for key in ("K_norm", "side_sign"):
        if key not in sample:
            raise ValueError(
                f"source.load({record!r}) returned no '{key}' (required: docs/design.md §4.1)."
            )
    if np.shape(sample["K_norm"]) != (3, 3):
        raise ValueError(
            f"source.load({record!r}) returned 'K_norm' of shape {np.shape(sample['K_norm'])}; expected [3,3]."
        )
    if "poses_gt" in sample and np.shape(sample["poses_gt"]) != (num_frames - 1, 4, 4):
        raise ValueError(
            f"source.load({record!r}) returned 'poses_gt' of shape {np.shape(sample['poses_gt'])}; "
            f"expected [F-1={num_frames - 1},4,4] (target -> source for frame_ids[1:])."
        )


class TooManyUnreadable(errors.DataError, RuntimeError):
    """A run of unreadable samples longer than substitution may bridge."""


_REPORTED: set = set()


def _first_time(key) -> bool:
    """Whether ``key`` is new to this process: an unreadable file is met again in every epoch and
    by every sample that reads it, and one warning of it is enough."""
    if key in _REPORTED:
        return False
    _REPORTED.add(key)
    return True


def load_sample(
    source: Any, position: int, *, skip_unreadable: bool, load_options: dict | None = None
) -> tuple[dict[str, Any], int]:
    """Loads the sample at ``position``; returns (sample, number of unreadable samples replaced).

    An unreadable sample (``load`` returns None or raises OSError) is an error unless
    ``skip_unreadable``, in which case the next positions of the source are tried in turn, so that
    batches keep their size and the stream stays deterministic and independent of worker count.
    ``load_options`` are keyword arguments of ``source.load``.
    """
    n = len(source)
    for attempt in range(_MAX_SUBSTITUTIONS if skip_unreadable else 1):
        pos = (position + attempt) % n
        record = pos
        try:
            record = source[pos]  # building the record reads calibration and pinned ground truth
            sample = source.load(record, **(load_options or {}))
            error = None
        except (OSError, errors.DataError) as e:  # missing or truncated file
            if not skip_unreadable:
                raise
            sample, error = None, e
        if sample is not None:
            if attempt and _first_time(("replaced", pos)):
                logging.warning(
                    "pipeline: replaced %d unreadable sample(s) before position %d", attempt, pos
                )
            return sample, attempt
        if not skip_unreadable:
            raise ValueError(
                f"source.load({record!r}) at position {pos} returned None (unreadable sample); fix the "
                "file or pass skip_unreadable=True to replace it by the next readable sample."
            )
        # A source that returned None has said why itself; an error is said once per process.
        if error is not None and _first_time(("error", str(error))):
            logging.warning("pipeline: unreadable sample at position %d: %s", pos, error)
    raise TooManyUnreadable(
        f"{_MAX_SUBSTITUTIONS} consecutive samples from position {position} of the source are unreadable; "
        "the data folder is probably incomplete or the source points at the wrong place."
    )


@dataclasses.dataclass(frozen=True)
class LoadAndResize(grain.transforms.Map):
    """position -> sample with uint8 frames resized to the loss and pose resolutions.

    ``pose_images`` is present only when the pose size differs from the image size: at the same
    size it would be the same resize of the same frames, i.e. ``images`` again (``finalize_sample``
    then takes the pose inputs from ``images``).

    ``half_size_jpeg``: a source with ``decodes_reduced`` (``KittiRawSource``) is asked for frames
    that will be shrunk to the larger of the two sizes, and decodes JPEGs at half size when both
    sizes are at most half its native size (``PipelineOptions.half_size_jpeg``).
    """

    source: Any
    height: int
    width: int
    pose_height: int
    pose_width: int
    keep_gt_native: bool = False
    skip_unreadable: bool = False
    drop_unreadable: bool = False
    half_size_jpeg: bool = False

    def _load_options(self) -> dict | None:
        if not (self.half_size_jpeg and getattr(self.source, "decodes_reduced", False)):
            return None
        return {"shrink_to": (max(self.height, self.pose_height), max(self.width, self.pose_width))}

    def map(self, position: int) -> dict[str, Any]:
        frame_ids = tuple(self.source.frame_ids)
        if self.drop_unreadable:
            sample, why = load_or_why(self.source, int(position), self._load_options())
            if sample is None:  # evaluation leaves it out (and counts it) rather than substituting
                return {"unreadable": np.array(why), "index": np.int64(position)}
            num_replaced = 0
        else:
            sample, num_replaced = load_sample(
                self.source,
                int(position),
                skip_unreadable=self.skip_unreadable,
                load_options=self._load_options(),
            )
        _check_sample(sample, len(frame_ids), position)
        native = np.asarray(sample["images"])
        out = {
            "images": resize_frames(native, self.height, self.width),
            "K": pixel_intrinsics(sample["K_norm"], self.height, self.width),
            "side_sign": np.float32(sample["side_sign"]),
            "index": np.int64(sample.get("index", position)),
        }
        for key in ("depth_gt", "textureless"):
            if key in sample and sample[key] is not None:
                value = np.asarray(sample[key], np.float32 if key == "depth_gt" else np.bool_)
                out[key] = (
                    value.copy()
                    if self.keep_gt_native
                    else resize_nearest(value, self.height, self.width)
                )
        if "poses_gt" in sample and sample["poses_gt"] is not None:
            out["poses_gt"] = np.asarray(sample["poses_gt"], np.float32)
        if self.skip_unreadable:
            out["num_unreadable"] = np.int32(num_replaced)
        if "s" in frame_ids:
            out["has_stereo"] = True
        if (self.pose_height, self.pose_width) != (self.height, self.width):
            out["pose_images"] = resize_frames(native, self.pose_height, self.pose_width)
        return out


def load_or_why(
    source: Any, position: int, load_options: dict | None = None
) -> tuple[dict[str, Any] | None, str]:
    """``(sample, "")``, or ``(None, why)`` when the sample at ``position`` cannot be read."""
    record = position
    try:
        record = source[position]
        sample = source.load(record, **(load_options or {}))
    except (OSError, ValueError) as error:
        return None, str(error)
    if sample is None:
        return None, getattr(
            source, "last_skip_message", None
        ) or f"source.load({record!r}) returned None"
    return sample, ""


def unit_frames(frames: np.ndarray, flip: bool) -> np.ndarray:
    """uint8 [F,H,W,3] -> float32 [F,H,W,3] in [0,1], mirrored left-right when ``flip``.

    The mirror is taken of the uint8 frames (``cv2.flip``, a quarter of the bytes of a float copy
    and about 10x faster than numpy's reversed-stride copy), and the conversion is one pass whose
    values are exactly ``frames.astype(float32) / 255``.
    """
    if flip:
        mirrored = np.empty_like(frames)
        for frame, dst in zip(frames, mirrored):
            cv2.flip(frame, 1, dst=dst)
        frames = mirrored
    return np.divide(frames, np.float32(255.0), dtype=np.float32)


def finalize_sample(
    element: dict[str, Any], flip: bool, jitter: JitterParams | None
) -> dict[str, Any]:
    """Applies one augmentation decision to a resized sample and builds its batch entry.

    The flip mirrors every frame, the ground truth and the geometry (K, stereo sign, poses), and
    applies to both ``images`` and the network inputs; the colour jitter only to the inputs. Without
    ``pose_images`` in ``element`` (pose size = image size) the pose inputs are ``images_aug``
    itself, jittered once. Arrays of the entry may be shared between keys (``images_aug`` is
    ``images`` when not jittered): ``stack_batch`` copies them into the batch.
    """
    images = unit_frames(element["images"], flip)
    K = element["K"]
    out: dict[str, Any] = {}
    if flip:
        K = mirror_intrinsics(K, images.shape[2])
    for key in ("depth_gt", "textureless"):
        if key in element:
            out[key] = np.ascontiguousarray(element[key][:, ::-1]) if flip else element[key]
    if "poses_gt" in element:
        out["poses_gt"] = mirror_poses(element["poses_gt"]) if flip else element["poses_gt"]
    out["images"] = images
    out["images_aug"] = color_jitter(images, jitter) if jitter is not None else images
    if "pose_images" in element:
        pose_images = unit_frames(element["pose_images"], flip)
        out["pose_images_aug"] = (
            color_jitter(pose_images, jitter) if jitter is not None else pose_images
        )
    else:
        out["pose_images_aug"] = out["images_aug"]
    out["K"] = K.astype(np.float32)
    flip_sign = -1.0 if flip else 1.0
    if element.get("has_stereo", False):
        out["stereo_T"] = stereo_transform_np(element["side_sign"], flip_sign)
    out["flip"] = np.float32(1.0 if flip else 0.0)
    out["index"] = element["index"]
    if "num_unreadable" in element:
        out["num_unreadable"] = element["num_unreadable"]
    return out


@dataclasses.dataclass(frozen=True)
class Augment(grain.transforms.RandomMap):
    """Random flip and colour jitter (docs/method.md §6), one draw per sample from grain's rng."""

    flip_prob: float = 0.5
    jitter_prob: float = 0.5

    def random_map(self, element: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        flip, jitter = draw_augmentation(rng, self.flip_prob, self.jitter_prob)
        return finalize_sample(element, flip, jitter)


class NoAugment(grain.transforms.Map):
    """Evaluation path: the same batch entry without flip or jitter (an unreadable-sample marker of
    ``drop_unreadable`` passes through)."""

    def map(self, element: dict[str, Any]) -> dict[str, Any]:
        return element if "unreadable" in element else finalize_sample(element, False, None)


def stack_batch(samples: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Stacks per-sample dicts into a batch dict, naming the key whose shapes disagree.

    Keys whose per-sample arrays are the very same arrays in every sample (``pose_images_aug`` is
    ``images_aug`` when the pose size is the image size; ``images_aug`` is ``images`` in a batch
    without jitter) share one stacked array: the frames of a batch are tens of MB, and each copy
    saved is a pass over them here and in a worker's transfer. Batches are read-only.
    """
    batch = {}
    stacked: dict[tuple[int, ...], np.ndarray] = {}  # ids of the per-sample arrays -> their stack
    for key in samples[0]:
        values = [s[key] for s in samples]
        ids = tuple(id(v) for v in values)
        if ids in stacked:  # the samples hold them, so the ids cannot have been reused
            batch[key] = stacked[ids]
            continue
        shapes = {np.shape(v) for v in values}
        if len(shapes) > 1:
            raise ValueError(
                f"batch key '{key}' has different shapes {sorted(shapes)} within one batch; native-size "
                "ground truth (keep_gt_native=True) of a source with mixed image sizes needs batch_size=1."
            )
        batch[key] = np.stack(values)
        if all(isinstance(v, np.ndarray) and v.ndim for v in values):
            stacked[ids] = batch[key]
    return batch


# ----------------------------------------------------------------------------------------------
# Datasets
# ----------------------------------------------------------------------------------------------
def process_seed(seed: int, process_index: int) -> int:
    """Seed of one process's pipeline: distinct per process so that augmentation draws of the same
    position in different process slices are independent."""
    return int(np.random.SeedSequence([int(seed), int(process_index)]).generate_state(1)[0])


@dataclasses.dataclass(frozen=True)
class PipelineOptions:
    """What ``make_dataset`` makes of a source, for one process.

    A run's pipelines come from its config's ``data`` block: ``training`` (shuffled, repeated,
    augmented as ``data.augment`` says) and ``one_pass`` (every sample once, in order, as read);
    ``from_data`` takes the block's sizes and any other field by keyword.

    Fields:
      height, width: resolution of ``images``/``images_aug``/``K`` (losses and depth network).
      pose_height, pose_width: resolution of ``pose_images_aug``.
      batch_size: per-process batch size; incomplete batches are dropped.
      seed: pipeline seed (shuffle and augmentation); combined with ``process_index``.
      shuffle, repeat, num_epochs: epoch handling (``num_epochs=None`` repeats forever).
      augment: flip and colour jitter (docs/method.md §6) with ``flip_prob``, ``jitter_prob``.
      process_index, process_count: this process's slice ``[process_index::process_count]``.
      skip_unreadable: replace unreadable samples by the next readable ones (counted in
        ``num_unreadable``) instead of failing.
      keep_gt_native: keep ``depth_gt``/``textureless`` at the source's size (evaluation).
      drop_unreadable: (evaluation, batch_size=1, no augmentation) an unreadable sample becomes the
        batch ``{"unreadable": [why], "index": [position]}`` instead of an error or a substitute.
      num_workers: grain worker processes (0 = threads of this process only).
      read_threads, prefetch_batches: threads and batch buffer of each reading process.
      half_size_jpeg: decode JPEG frames at half size when both sizes are at most half the
        source's (a KITTI raw source; ``LoadAndResize``). Faster (at 96x320 from KITTI's 375x1242
        about half the CPU of decoding and resizing), and not the same pixels: off by default.
      opencv_threads: ``cv2.setNumThreads`` of every reading process (``make_dataset`` sets it in
        this process too, for all of its OpenCV calls): see ``OPENCV_THREADS``.
    """

    height: int
    width: int
    pose_height: int
    pose_width: int
    batch_size: int
    seed: int = 0
    shuffle: bool = True
    repeat: bool = True
    num_epochs: int | None = None
    augment: bool = True
    flip_prob: float = 0.5
    jitter_prob: float = 0.5
    process_index: int = 0
    process_count: int = 1
    skip_unreadable: bool = False
    keep_gt_native: bool = False
    drop_unreadable: bool = False
    num_workers: int = 0
    read_threads: int = 2
    prefetch_batches: int = 4
    half_size_jpeg: bool = False
    opencv_threads: int = OPENCV_THREADS

    @classmethod
    def from_data(cls, data: Any, *, batch_size: int, **fields: Any) -> PipelineOptions:
        """The sizes of a config's ``data`` block (``height``, ``width``, ``pose_height``,
        ``pose_width``), then ``fields``."""
        return cls(
            height=data.height,
            width=data.width,
            pose_height=data.pose_height,
            pose_width=data.pose_width,
            batch_size=batch_size,
            **fields,
        )

    @classmethod
    def training(
        cls,
        data: Any,
        *,
        batch_size: int,
        seed: int,
        process_index: int = 0,
        process_count: int = 1,
    ) -> PipelineOptions:
        """A run's training stream: shuffled, repeated, ``data.augment``, ``data.num_workers``
        reading processes, ``data.skip_unreadable``, this process's slice."""
        return cls.from_data(
            data,
            batch_size=batch_size,
            seed=seed,
            augment=data.augment,
            process_index=process_index,
            process_count=process_count,
            num_workers=data.num_workers,
            skip_unreadable=data.skip_unreadable,
        )

    @classmethod
    def one_pass(cls, data: Any, *, batch_size: int, **fields: Any) -> PipelineOptions:
        """Every sample once, in order, not augmented (validation, evaluation); ``fields`` as in
        ``from_data``."""
        return cls.from_data(
            data, batch_size=batch_size, shuffle=False, repeat=False, augment=False, **fields
        )


def make_map_dataset(source: Any, options: PipelineOptions) -> grain.MapDataset:
    """Random-access dataset of batches (element i = batch i of this process); see ``make_dataset``."""
    o = options
    if not 0 <= o.process_index < o.process_count:
        raise ValueError(
            f"process_index={o.process_index} must lie in [0, process_count={o.process_count})."
        )
    if o.batch_size < 1:
        raise ValueError(
            f"batch_size={o.batch_size} must be positive (it is the per-process batch size)."
        )
    if o.drop_unreadable and (o.batch_size != 1 or o.augment):
        raise ValueError("drop_unreadable (evaluation) needs batch_size=1 and augment=False")
    local = len(range(o.process_index, len(source), o.process_count))
    if local == 0:
        raise ValueError(
            f"the source has {len(source)} samples, too few for process {o.process_index} of {o.process_count}."
        )
    if not o.repeat and local < o.batch_size:
        raise ValueError(
            f"process {o.process_index} holds {local} samples, fewer than batch_size={o.batch_size}; with "
            "drop_remainder and repeat=False it would yield no batch. Lower batch_size or set repeat=True."
        )
    ds = grain.MapDataset.range(len(source))[o.process_index :: o.process_count]
    ds = ds.seed(process_seed(o.seed, o.process_index))
    if o.shuffle:
        ds = ds.shuffle()
    if o.repeat:
        ds = ds.repeat(o.num_epochs)
    ds = ds.map(
        LoadAndResize(
            source=source,
            height=o.height,
            width=o.width,
            pose_height=o.pose_height,
            pose_width=o.pose_width,
            keep_gt_native=o.keep_gt_native,
            skip_unreadable=o.skip_unreadable,
            drop_unreadable=o.drop_unreadable,
            half_size_jpeg=o.half_size_jpeg,
        )
    )
    ds = ds.random_map(Augment(o.flip_prob, o.jitter_prob)) if o.augment else ds.map(NoAugment())
    return ds.batch(o.batch_size, drop_remainder=True, batch_fn=stack_batch)


def _worker_init(worker_index: int, worker_count: int, *, opencv_threads: int) -> None:
    """Grain worker start-up: OpenCV's threads of the worker process (``OPENCV_THREADS``)."""
    del worker_index, worker_count
    cv2.setNumThreads(opencv_threads)


def make_dataset(source: Any, options: PipelineOptions) -> grain.IterDataset:
    """Iterable dataset of batch dicts (module docstring) of ``source`` (``__len__``,
    ``__getitem__``, ``load``, ``frame_ids``) for one process, as ``options`` says.

    Returns a ``grain.IterDataset``; ``iter(ds)`` has ``get_state()``/``set_state(state)``, and a
    restored iterator yields exactly the batches that followed the saved state.
    """
    cv2.setNumThreads(options.opencv_threads)  # the read threads of this process
    it_ds = make_map_dataset(source, options).to_iter_dataset(
        grain.ReadOptions(
            num_threads=options.read_threads,
            prefetch_buffer_size=max(options.prefetch_batches, options.read_threads),
        )
    )
    if options.num_workers > 0:
        it_ds = it_ds.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=options.num_workers,
                per_worker_buffer_size=max(1, options.prefetch_batches // options.num_workers),
            ),
            worker_init_fn=functools.partial(_worker_init, opencv_threads=options.opencv_threads),
        )
    return it_ds
