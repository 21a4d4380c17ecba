"""Which frames of a prepared sequence are targets: windows inside one segment and one part
(training or held out), with a moving camera."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fmdepth_jax.data.video.frames import PreparedSequence


def frame_differences(frames: np.ndarray, pairs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Mean absolute grey-level difference in [0,1] of each (i, j) of ``pairs`` [P,2], at a quarter
    of the resolution (fast, and blind to sensor noise that a static camera still shows)."""
    out = np.empty(len(pairs), np.float32)
    step = 4 if min(frames.shape[1:3]) >= 32 else 1
    weights = np.array([0.299, 0.587, 0.114], np.float32)
    for s in range(0, len(pairs), chunk):
        p = pairs[s : s + chunk]
        a = np.asarray(frames[p[:, 0], ::step, ::step], np.float32) @ weights
        b = np.asarray(frames[p[:, 1], ::step, ::step], np.float32) @ weights
        out[s : s + chunk] = np.abs(a - b).mean(axis=(1, 2)) / 255.0
    return out


def _temporal(frame_ids: Sequence) -> list[int]:
    return [int(f) for f in frame_ids if f != "s" and f != 0]


def window_length(frame_ids: Sequence, stride: int) -> int:
    """Frames of a sequence that one target's window spans: (-1, 0, 1) at stride 2 spans 5."""
    offsets = [0, *_temporal(frame_ids)]
    return (max(offsets) - min(offsets)) * int(stride) + 1


def split_targets(
    prepared: PreparedSequence,
    *,
    frame_ids: Sequence,
    stride: int,
    val_fraction: float,
    held_out: bool,
    frames: np.ndarray,
    static_threshold: float,
    has_partner: np.ndarray | None,
) -> tuple[dict[str, list[int]], dict[str, int], int]:
    """({"train": positions, "val": positions}, dropped counts, held-out frames) of one sequence.

    A target's window (its temporal neighbours ``f * stride``) must lie in one segment and one part;
    the last ``val_fraction`` of the frames (all of them when ``held_out``) is the validation part.
    """
    n = len(prepared)
    offsets = [f * stride for f in _temporal(frame_ids)]
    lo, hi = -min([0, *offsets]), max([0, *offsets])
    val_start = 0 if held_out else n - int(math.ceil(val_fraction * n)) if val_fraction > 0 else n
    part = np.where(np.arange(n) >= val_start, 1, 0)
    counts = {"window": 0, "static": 0, "no stereo partner": 0}
    candidates = []
    for t in range(n):
        if t - lo < 0 or t + hi >= n:
            counts["window"] += 1
            continue
        window = [t + o for o in offsets]
        if any(prepared.segments[w] != prepared.segments[t] or part[w] != part[t] for w in window):
            counts["window"] += 1
            continue
        if has_partner is not None and not has_partner[t]:
            counts["no stereo partner"] += 1
            continue
        candidates.append(t)
    if offsets and candidates and static_threshold > 0:
        pairs = np.array([(t, t + o) for t in candidates for o in offsets], np.int64)
        diffs = frame_differences(frames, pairs).reshape(len(candidates), len(offsets)).min(axis=1)
        moving = diffs >= static_threshold
        counts["static"] = int(np.count_nonzero(~moving))
        candidates = [t for t, keep in zip(candidates, moving) if keep]
    out = {
        "train": [t for t in candidates if part[t] == 0],
        "val": [t for t in candidates if part[t] == 1],
    }
    return out, counts, n - val_start
