"""``VideoSource``: own footage as a source (docs/design.md §4.1), built by ``make_video_source``
from a config's ``data`` block, with its start-up report and optional ground-truth depth."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import warnings
from collections.abc import Sequence

import cv2
import numpy as np

from fmdepth_jax.data.video.frames import (
    PreparedSequence,
    SequenceInput,
    _images_in,
    find_sequences,
    open_frames,
    prepare_sequence,
)
from fmdepth_jax.data.video.geometry import (
    FrameGeometry,
    apply_geometry,
    plan_geometry,
    transform_intrinsics,
)
from fmdepth_jax.data.video.intrinsics import check_intrinsics, sequence_intrinsics
from fmdepth_jax.data.video.selection import split_targets, window_length
from fmdepth_jax.runtime import errors

# Frame files a source keeps mapped at once (per process; each holds a file descriptor).
_MAX_OPEN = 64


@dataclasses.dataclass
class _Sequence:
    """What the source keeps of one prepared sequence (pickled into grain workers: no arrays open)."""

    prepared: PreparedSequence
    K_norm: np.ndarray  # [3,3] intrinsics normalised by the network frames' width and height
    intrinsics_from: str
    right: PreparedSequence | None  # the stereo partner's frames (same names), when stereo
    right_index: dict[str, int] | None
    input: SequenceInput
    root: pathlib.Path

    def gt_folder(self, gt_root: str) -> pathlib.Path:
        """Where its ground-truth maps are: ``gt_root`` itself for the root's own sequence, else
        the sequence's path below it (a video's without its suffix)."""
        if self.input.path == self.root:
            return pathlib.Path(gt_root)
        name = pathlib.Path(self.input.name)
        return pathlib.Path(gt_root) / (
            name.with_suffix("") if self.input.kind == "video" else name
        )


class VideoSource:
    """Random-access source (the data contract of ``fmdepth_jax.data``) over prepared sequences.

    ``targets`` lists (sequence number, frame position) of the split's usable targets;
    ``report`` counts what was dropped and why.
    """

    def __init__(
        self,
        sequences: list[_Sequence],
        targets: list[tuple[int, int]],
        *,
        frame_ids: Sequence,
        stride: int,
        split: str,
        report: dict,
        geometry: dict[int, FrameGeometry],
        gt_root: str = "",
    ):
        self.sequences = sequences
        self.targets = targets
        self.frame_ids = tuple(frame_ids)
        self.stride = int(stride)
        self.split = split
        self.report = report
        self.geometry = geometry
        self.gt_root = str(gt_root)  # "": no depth_gt in the samples
        self.skip_unreadable = False
        self._open: dict[int, np.ndarray] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = {}
        return state

    def __len__(self) -> int:
        return len(self.targets)

    def _frames(self, key: int, right: bool = False) -> np.ndarray:
        """uint8 [N,H,W,3] of a sequence (its stereo partner with ``right``), opened once per process."""
        slot = key * 2 + int(right)
        if slot not in self._open:
            seq = self.sequences[key]
            if len(self._open) >= _MAX_OPEN:  # each map holds a file descriptor: close the oldest
                self._open.pop(next(iter(self._open)))
            self._open[slot] = open_frames(seq.right if right else seq.prepared)
        return self._open[slot]

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        key, pos = self.targets[index]
        seq = self.sequences[key]
        name = seq.prepared.names[pos]
        return {
            "index": index,
            "sequence": key,
            "position": pos,
            "line": f"{seq.prepared.name} frame {name}",
            "name": name,
        }

    def load(self, record: dict) -> dict:
        key, pos = record["sequence"], record["position"]
        seq = self.sequences[key]
        frames = self._frames(key)
        images = []
        for f in self.frame_ids:
            if f == "s":
                images.append(self._frames(key, right=True)[seq.right_index[record["name"]]])
            else:
                images.append(frames[pos + int(f) * self.stride])
        sample = {
            "images": np.stack(images),
            "K_norm": seq.K_norm.astype(np.float32),
            "side_sign": np.float32(-1.0),
            "index": np.int64(record["index"]),
        }
        if self.gt_root:
            sample["depth_gt"] = self._ground_truth(key, record["name"])
        return sample

    def _ground_truth(self, key: int, name: str) -> np.ndarray:
        """[H,W] metres (0 = invalid) of a target, through the sequence's crop and fit."""
        seq = self.sequences[key]
        path = find_ground_truth(seq.gt_folder(self.gt_root), name)
        depth = read_ground_truth(path)
        geometry = self.geometry[key]
        if depth.shape != geometry.source_hw:
            raise errors.DataError(
                f"ground truth {path} is {depth.shape[0]}x{depth.shape[1]}; its frame is "
                f"{geometry.source_hw[0]}x{geometry.source_hw[1]} (height x width; maps must be at "
                f"the frames' original size)"
            )
        return apply_geometry(depth, geometry, nearest=True).astype(np.float32)


def find_ground_truth(folder: pathlib.Path, name: str) -> pathlib.Path:
    for ext in (".npy", ".png"):
        if (folder / f"{name}{ext}").is_file():
            return folder / f"{name}{ext}"
    raise errors.DataError(
        f"no ground-truth depth for frame {name}: looked for {folder / (name + '.npy')} and "
        f"{folder / (name + '.png')} (eval.gt_root: .npy in metres or 16-bit png of metres x 256)"
    )


def read_ground_truth(path: pathlib.Path) -> np.ndarray:
    """[H,W] float32 metres of a ``.npy`` (metres) or a 16-bit ``.png`` (metres x 256, KITTI's)."""
    if path.suffix == ".npy":
        depth = np.load(path)
        if depth.ndim != 2:
            raise errors.DataError(
                f"ground truth {path} has shape {depth.shape}; expected [H,W] metres"
            )
        return np.asarray(depth, np.float32)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        what = "unreadable" if raw is None else f"{raw.dtype} {raw.shape}"
        raise errors.DataError(
            f"ground truth {path} is {what}; a png must be 16-bit single-channel, metres x 256"
        )
    return raw.astype(np.float32) / 256.0


class NoHeldOutTargets(FileNotFoundError):
    """The footage has no usable validation / test target: training runs without validation, and
    ``train.py`` skips its final evaluation (``experiment``)."""


# Prepared sources per process, so that train, validation and evaluation decode and report once.
_SOURCES: dict[str, dict] = {}


def make_video_source(data, split: str, *, gt_root: str = "", progress: bool = True) -> VideoSource:
    """The ``split`` ("train" | "val" | "test"; test is the validation part) of ``data.root``.

    Prints the start-up report (sequences, usable targets, resolution, intrinsics, what was
    dropped and why) the first time a process builds a source of this data block.
    """
    frame_ids = tuple(data.frame_ids)
    stride = int(data.frame_stride)
    stereo = "s" in frame_ids
    if gt_root and pathlib.Path(data.root).is_dir():
        inside = pathlib.Path(gt_root).resolve()
        if (
            inside == pathlib.Path(data.root).resolve()
            or pathlib.Path(data.root).resolve() in inside.parents
        ):
            raise errors.ConfigError(
                f"eval.gt_root={gt_root} lies inside data.root={data.root}: training reads "
                f"every image below data.root as frames; move the depth maps elsewhere"
            )
    key = json.dumps(
        [
            str(data.root),
            data.height,
            data.width,
            list(data.crop),
            data.fit,
            list(frame_ids),
            stride,
            data.val_fraction,
            list(data.val_sequences),
            data.static_threshold,
            str(data.intrinsics),
            data.fov_deg,
            data.stereo_root,
            str(data.cache_dir),
        ]
    )
    if key not in _SOURCES:
        _SOURCES[key] = _build(data, frame_ids, stride, stereo, progress)
        print(format_report(_SOURCES[key]["report"]), flush=True)
    built = _SOURCES[key]
    part = "train" if split == "train" else "val"
    targets = built["targets"][part]
    if not targets:
        r = built["report"]
        if part == "val" and not r["val_frames"]:
            raise NoHeldOutTargets(
                f"data.root {data.root} has no validation part: data.val_fraction=0 and no "
                f"data.val_sequences"
            )
        if part == "val":  # training goes on without validation; an evaluation says so in one line
            raise NoHeldOutTargets(
                f"data.root {data.root}: the held-out part ({r['val_frames']} frames) has no usable target "
                f"({_dropped_text(r)}); a target needs {r['window']} moving frames of one part: raise "
                f"data.val_fraction, or hold out whole sequences with data.val_sequences"
            )
        raise errors.DataError(
            f"data.root {data.root}: no usable training targets of {r['frames']} frames in "
            f"{len(r['sequences'])} sequence(s) ({_dropped_text(r)}); lower data.frame_stride, "
            f"data.static_threshold or data.val_fraction, or add footage"
        )
    return VideoSource(
        built["sequences"],
        targets,
        frame_ids=frame_ids,
        stride=stride,
        split=split,
        report=built["report"],
        geometry=built["geometry"],
        gt_root=gt_root,
    )


def _build(data, frame_ids, stride, stereo, progress) -> dict:
    root = pathlib.Path(data.root)
    if not str(data.root):
        raise errors.ConfigError(
            "data.name='video' needs --config.data.root=<a video, a folder of frames, or a "
            "folder of them>"
        )
    out_hw = (int(data.height), int(data.width))
    inputs = find_sequences(root, exclude=(data.stereo_root,))
    if stereo:
        if not str(data.stereo_root):
            raise errors.ConfigError(
                "frame_ids has 's' (stereo) but data.stereo_root is empty: point it at the "
                "right camera's frames (same folder layout and names)"
            )
        stereo_root = pathlib.Path(data.stereo_root)
    held = set(data.val_sequences)
    unknown = held - {s.name for s in inputs}
    if unknown:
        raise errors.ConfigError(
            f"data.val_sequences names {sorted(unknown)}, not sequences of {root}; they are: "
            f"{', '.join(s.name for s in inputs)}"
        )
    sequences, geometry = [], {}
    targets = {"train": [], "val": []}
    report = {
        "root": str(root),
        "out_hw": out_hw,
        "fit": data.fit,
        "crop": tuple(data.crop),
        "stride": stride,
        "window": window_length(frame_ids, stride),
        "sequences": [],
        "frames": 0,
        "val_frames": 0,
        "dropped_frames": {"unreadable": 0, "other size": 0},
        "dropped_targets": {"window": 0, "static": 0, "no stereo partner": 0},
        "short_sequences": [],
        "first_dropped": {},
    }
    for seq in inputs:
        prepared = prepare_sequence(
            seq,
            out_hw,
            crop=tuple(data.crop),
            fit=data.fit,
            cache_dir=str(data.cache_dir) or None,
            progress=progress,
        )
        for reason, names in prepared.dropped.items():
            report["dropped_frames"][reason] += len(names)
            if names:
                report["first_dropped"].setdefault(reason, f"{seq.name}, frame {names[0]}")
        geo = plan_geometry(prepared.source_hw, tuple(data.crop), out_hw, data.fit)
        K, how = sequence_intrinsics(
            seq, root, prepared.source_hw, setting=str(data.intrinsics), fov_deg=float(data.fov_deg)
        )
        check_intrinsics(K, prepared.source_hw, f"sequence {seq.name} (intrinsics from {how})")
        if how.startswith("data.fov_deg"):
            warnings.warn(
                f"sequence {seq.name}: intrinsics from {how}; depth and pose will be off by what the "
                f"guess is off. Measure them (README 'Train on your own video').",
                stacklevel=2,
            )
        K_net = transform_intrinsics(K, geo)
        K_norm = K_net.copy()
        K_norm[0] /= out_hw[1]
        K_norm[1] /= out_hw[0]
        right, right_index, has_partner = None, None, None
        if stereo:
            right_input = _partner_sequence(seq, root, stereo_root)
            right = prepare_sequence(
                right_input,
                out_hw,
                crop=tuple(data.crop),
                fit=data.fit,
                cache_dir=str(data.cache_dir) or None,
                progress=progress,
            )
            if right.source_hw != prepared.source_hw:
                raise errors.DataError(
                    f"the stereo partner {right_input.path} has frames of "
                    f"{right.source_hw[0]}x{right.source_hw[1]}, its left sequence "
                    f"{prepared.source_hw[0]}x{prepared.source_hw[1]} (height x width)"
                )
            right_index = {n: i for i, n in enumerate(right.names)}
            has_partner = np.array([n in right_index for n in prepared.names])
        key = len(sequences)
        sequences.append(_Sequence(prepared, K_norm, how, right, right_index, seq, root))
        geometry[key] = geo
        frames = open_frames(prepared)
        parts, counts, held_out_frames = split_targets(
            prepared,
            frame_ids=frame_ids,
            stride=stride,
            val_fraction=float(data.val_fraction),
            held_out=seq.name in held,
            frames=frames,
            static_threshold=float(data.static_threshold),
            has_partner=has_partner,
        )
        for reason, count in counts.items():
            report["dropped_targets"][reason] += count
        if len(prepared) < report["window"]:
            report["short_sequences"].append(f"{seq.name} ({len(prepared)} frames)")
        for part in ("train", "val"):
            targets[part].extend((key, t) for t in parts[part])
        report["frames"] += len(prepared)
        report["val_frames"] += held_out_frames
        report["sequences"].append(
            {
                "name": seq.name,
                "kind": seq.kind,
                "frames": len(prepared),
                "source_hw": prepared.source_hw,
                "intrinsics_from": how,
                "K": [
                    round(float(K_net[0, 0]), 2),
                    round(float(K_net[1, 1]), 2),
                    round(float(K_net[0, 2]), 2),
                    round(float(K_net[1, 2]), 2),
                ],
                "train": len(parts["train"]),
                "val": len(parts["val"]),
            }
        )
    if not targets["train"] and not targets["val"]:
        raise errors.DataError(
            f"data.root {root}: none of its {report['frames']} frames can be a target "
            f"({_dropped_text(report)}); a target needs {report['window']} frames of one "
            f"sequence (frame_ids {tuple(frame_ids)} at data.frame_stride={stride})"
        )
    return {"sequences": sequences, "targets": targets, "report": report, "geometry": geometry}


def _partner_sequence(
    seq: SequenceInput, root: pathlib.Path, stereo_root: pathlib.Path
) -> SequenceInput:
    """The right camera's sequence of a left one: the same path below data.stereo_root."""
    own = seq.path == root  # the root is the sequence: its partner is data.stereo_root itself
    if seq.kind == "video":
        path = stereo_root if own else stereo_root / seq.name
        if not path.is_file():
            raise errors.DataError(
                f"no stereo partner for {seq.path}: {path} does not exist (data.stereo_root "
                f"mirrors data.root's layout)"
            )
        return SequenceInput(seq.name, "video", path)
    folder = stereo_root if own else stereo_root / seq.name
    if not folder.is_dir():
        raise errors.DataError(
            f"no stereo partner for {seq.path}: {folder} does not exist (data.stereo_root "
            f"mirrors data.root's layout, with the same frame names)"
        )
    by_stem = {p.stem: p for p in _images_in(folder)}
    frames = tuple(by_stem[p.stem] for p in seq.frames if p.stem in by_stem)
    return SequenceInput(seq.name, "frames", folder, frames)


def _dropped_text(report: dict) -> str:
    f, t = report["dropped_frames"], report["dropped_targets"]
    parts = [
        f"{f['unreadable']} unreadable frames",
        f"{f['other size']} frames of another size",
        f"{t['static']} static targets (camera not moving)",
        f"{t['window']} targets whose window leaves the sequence or its part",
    ]
    if t["no stereo partner"]:
        parts.append(f"{t['no stereo partner']} targets without a stereo partner")
    if report["short_sequences"]:
        parts.append(
            f"{len(report['short_sequences'])} sequences shorter than the {report['window']}-frame "
            f"window: {', '.join(report['short_sequences'][:3])}"
        )
    return "; ".join(parts)


def format_report(report: dict) -> str:
    """The start-up report of a video source: one line per sequence, then what was dropped."""
    h, w = report["out_hw"]
    train = sum(s["train"] for s in report["sequences"])
    val = sum(s["val"] for s in report["sequences"])
    lines = [
        f"video data {report['root']}: {len(report['sequences'])} sequence(s), {report['frames']} frames, "
        f"{train} training and {val} validation targets at {h}x{w} (sizes are height x width; fit "
        f"{report['fit']}, crop {report['crop']} top/bottom/left/right, frame stride {report['stride']})"
    ]
    for s in report["sequences"][:20]:
        fx, fy, cx, cy = s["K"]
        lines.append(
            f"  {s['name']} ({s['kind']}, {s['source_hw'][0]}x{s['source_hw'][1]}): {s['frames']} frames, "
            f"{s['train']} train / {s['val']} val targets; fx {fx} fy {fy} cx {cx} cy {cy} at {h}x{w} "
            f"from {s['intrinsics_from']}"
        )
    if len(report["sequences"]) > 20:
        lines.append(f"  ... and {len(report['sequences']) - 20} more sequences")
    lines.append(f"  dropped: {_dropped_text(report)}")
    for reason, where in report["first_dropped"].items():
        lines.append(f"  first {reason} frame: {where}")
    return "\n".join(lines)
