"""Odometry evaluation: trajectories, scale alignment, the KITTI devkit metric, snippet ATE.

The protocols are those of docs/method.md §8.2 and §8.3.

Pose conventions (all host-side numpy, float64):
- An *absolute* pose P[i] is the KITTI ground-truth convention: the 4x4 (or 3x4) matrix that maps
  points in camera i into the world frame (camera 0 of the sequence), X_world = P[i] @ X_cam_i.
  Its translation column is the position of camera i.
- A *relative* pose rel[i] maps points of frame i+1 into frame i (camera i+1 -> camera i), so that
  P[i+1] = P[i] @ rel[i] and rel[i] = inv(P[i]) @ P[i+1].
- The networks output *target -> source* transforms (docs/method.md §2.3: T maps target-camera
  points into the source camera). For target = frame i and source = frame i+1 (the pose net sees the
  pair in temporal order and, the source being later, the pose is not inverted) this is
  T[i] = inv(rel[i]); `trajectory_from_target_to_next` inverts and chains those.
  (With target i+1 and source i the network's T is rel[i] itself: use `chain_relative_poses`.)
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

# Segment lengths of the KITTI odometry benchmark (metres) and the start-frame step (10 frames =
# one second at 10 Hz).
KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
KITTI_STEP_SIZE = 10

_CONVENTIONS = ("next_to_current", "current_to_next")


# ----------------------------------------------------------------------------------------------
# Shapes, files
# ----------------------------------------------------------------------------------------------


def to_homogeneous(poses: np.ndarray) -> np.ndarray:
    """[..., 3, 4] or [..., 4, 4] poses -> float64 [..., 4, 4] (bottom row [0, 0, 0, 1])."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim < 2 or poses.shape[-1] != 4 or poses.shape[-2] not in (3, 4):
        raise ValueError(f"poses must have shape [..., 3, 4] or [..., 4, 4], got {poses.shape}")
    if poses.shape[-2] == 4:
        bottom = poses[..., 3, :]
        if not np.allclose(bottom, [0.0, 0.0, 0.0, 1.0], atol=1e-5):
            raise ValueError(
                f"4x4 poses of shape {poses.shape} have a bottom row other than [0, 0, 0, 1]; "
                "pass rigid transforms (or the top 3x4 block)"
            )
        return poses.copy()
    out = np.zeros(poses.shape[:-2] + (4, 4), dtype=np.float64)
    out[..., :3, :] = poses
    out[..., 3, 3] = 1.0
    return out


def _trajectory(poses: np.ndarray, name: str) -> np.ndarray:
    """Validate a trajectory [N,3,4] / [N,4,4] and return it as [N,4,4] float64."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(
            f"{name} must be a trajectory of shape [N,4,4] or [N,3,4], got {poses.shape}"
        )
    try:
        return to_homogeneous(poses)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from error


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file (one pose per line: 12 numbers, the row-major 3x4 matrix) -> [N,4,4]."""
    rows = []
    with open(path) as handle:
        for line_number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            values = line.split()
            if len(values) != 12:
                raise ValueError(
                    f"{path}, line {line_number}: expected 12 numbers (a 3x4 pose), got "
                    f"{len(values)}"
                )
            try:
                rows.append([float(value) for value in values])
            except ValueError as error:
                raise ValueError(f"{path}, line {line_number}: {error}") from error
    if not rows:
        raise ValueError(f"{path} contains no poses")
    return to_homogeneous(np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4))


def write_kitti_poses(path: str | os.PathLike, poses: np.ndarray, fmt: str = "%.9e") -> None:
    """Write [N,4,4] or [N,3,4] poses as a KITTI pose file (12 numbers a line, space separated)."""
    poses = _trajectory(poses, "poses")
    np.savetxt(path, poses[:, :3, :].reshape(-1, 12), fmt=fmt, delimiter=" ")


# ----------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """Absolute trajectory [N,4,4]/[N,3,4] -> relative poses [N-1,4,4], rel[i] = inv(P[i]) @ P[i+1]."""
    poses = _trajectory(poses, "poses")
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def chain_relative_poses(
    rel: np.ndarray, convention: str = "next_to_current", initial: np.ndarray | None = None
) -> np.ndarray:
    """Chain relative poses [N-1,4,4] (or [N-1,3,4]) into an absolute trajectory [N,4,4].

    convention:
      "next_to_current": rel[i] maps points of frame i+1 into frame i (camera i+1 -> camera i);
        P[i+1] = P[i] @ rel[i]. This is inv(P[i]) @ P[i+1] of KITTI ground truth.
      "current_to_next": rel[i] maps points of frame i into frame i+1, i.e. the network's
        target -> source transform for target i, source i+1; it is inverted before chaining.
    initial: the pose of frame 0 ([4,4] or [3,4]); identity by default (KITTI trajectories start
      there).
    """
    if convention not in _CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}; use one of {_CONVENTIONS}")
    rel = np.asarray(rel)
    if rel.ndim != 3 or rel.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"relative poses must have shape [N-1,4,4] or [N-1,3,4], got {rel.shape}")
    rel = to_homogeneous(rel)
    if convention == "current_to_next":
        rel = np.linalg.inv(rel)
    start = np.eye(4) if initial is None else to_homogeneous(initial)
    if start.shape != (4, 4):
        raise ValueError(f"initial pose must be [4,4] or [3,4], got {np.shape(initial)}")
    poses = np.empty((rel.shape[0] + 1, 4, 4), dtype=np.float64)
    poses[0] = start
    for i in range(rel.shape[0]):
        poses[i + 1] = poses[i] @ rel[i]
    return poses


def trajectory_from_target_to_next(
    target_to_next: np.ndarray, initial: np.ndarray | None = None
) -> np.ndarray:
    """Trajectory [N,4,4] from the network's target -> source transforms [N-1,4,4] with source = next frame.

    target_to_next[i] maps points of camera i (target) into camera i+1 (source): what
    `pose_to_matrix(axis_angle, translation, invert=False)` returns for the pair (frame i, frame i+1).
    The camera motion from i to i+1 is its inverse, so P[i+1] = P[i] @ inv(target_to_next[i]).
    """
    return chain_relative_poses(target_to_next, convention="current_to_next", initial=initial)


def _with_scaled_translation(poses: np.ndarray, scale: float) -> np.ndarray:
    """Scale the trajectory about its first camera: P[0] @ S(inv(P[0]) @ P[k]), S scales translation."""
    local = np.linalg.inv(poses[0]) @ poses
    local[:, :3, 3] *= scale
    return poses[0] @ local


#: The scale fits of ``align_scale``.
ALIGNMENTS = ("least_squares", "umeyama")


def umeyama_scale(p: np.ndarray, g: np.ndarray) -> float:
    """The scale of the similarity transform ``g ~ s R p + t`` that best fits positions [N,3]
    (Umeyama 1991): after centring both, with the SVD ``U D V^T`` of the cross-covariance
    ``mean(g_c p_c^T)`` and ``S = diag(1, 1, sign(det U det V))``, ``s = tr(D S) / mean(|p_c|^2)``.
    Only the scale is used by the authors' toolkit (evo's ``correct_only_scale``)."""
    p_c = p - p.mean(axis=0)
    g_c = g - g.mean(axis=0)
    variance = float(np.mean(np.sum(p_c * p_c, axis=1)))
    if variance == 0.0:
        raise ValueError("pred_poses never move; no scale can be fitted")
    U, D, Vt = np.linalg.svd(g_c.T @ p_c / p.shape[0])
    signs = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        signs[2] = -1.0
    return float(np.sum(D * signs)) / variance


def align_scale(
    pred_poses: np.ndarray, gt_poses: np.ndarray, method: str = "least_squares"
) -> tuple[np.ndarray, float]:
    """One global scale for a monocular trajectory.

    Both trajectories [N,4,4]/[N,3,4] are taken relative to their own first camera (a no-op when both
    start at the identity, as KITTI ground truth and `chain_relative_poses` do), positions p (pred)
    and g (gt) are stacked, and
    - ``method="least_squares"``: s = sum(g . p) / sum(p . p) minimises sum |s p - g|^2 (the
      trajectories are compared as they start, at the first camera);
    - ``method="umeyama"``: the scale of the best similarity transform (``umeyama_scale``:
      rotation and offset fitted too, only the scale kept), as the authors' evaluation does.
    They differ on drifting trajectories: least squares about the first camera weighs the far end's
    drift, Umeyama compares shapes after the best rotation.

    Returns (scaled_pred [N,4,4], s): pred with every position offset from its first camera scaled
    by s (rotations untouched, first pose unchanged).
    """
    if method not in ALIGNMENTS:
        raise ValueError(f"align_scale method={method!r}; use one of {ALIGNMENTS}")
    pred = _trajectory(pred_poses, "pred_poses")
    gt = _trajectory(gt_poses, "gt_poses")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred_poses {pred.shape} and gt_poses {gt.shape} must have the same number of frames"
        )
    p = (np.linalg.inv(pred[0]) @ pred)[:, :3, 3]
    g = (np.linalg.inv(gt[0]) @ gt)[:, :3, 3]
    if method == "umeyama":
        scale = umeyama_scale(p, g)
        return _with_scaled_translation(pred, scale), scale
    denominator = float(np.sum(p * p))
    if denominator == 0.0:
        raise ValueError("pred_poses never move away from the first camera; no scale can be fitted")
    scale = float(np.sum(g * p)) / denominator
    return _with_scaled_translation(pred, scale), scale


# ----------------------------------------------------------------------------------------------
# KITTI devkit metric
# ----------------------------------------------------------------------------------------------


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length [N] (metres) along a trajectory: dist[0] = 0, dist[i] = dist[i-1] + |p_i - p_{i-1}|."""
    poses = _trajectory(poses, "poses")
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segments(
    gt_poses: np.ndarray, lengths: Sequence[float] = KITTI_LENGTHS, step_size: int = KITTI_STEP_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The evaluation segments of the devkit: (first [M], last [M], length [M]).

    First frames 0, step_size, 2*step_size, ...; for each length, the last frame is the first frame
    whose ground-truth path distance exceeds dist[first] + length (strictly); a (first, length) pair
    with no such frame is skipped. Ordered by first frame, then length (the devkit's loop order).
    """
    dist = trajectory_distances(gt_poses)
    firsts, lasts, seg_lengths = [], [], []
    for first in range(0, dist.shape[0], step_size):
        # dist is non-decreasing, so side="right" finds the first index with dist > target.
        targets = dist[first] + np.asarray(lengths, dtype=np.float64)
        ends = np.searchsorted(dist, targets, side="right")
        keep = ends < dist.shape[0]
        firsts.append(np.full(int(keep.sum()), first))
        lasts.append(ends[keep])
        seg_lengths.append(np.asarray(lengths, dtype=np.float64)[keep])
    return (
        np.concatenate(firsts).astype(np.int64),
        np.concatenate(lasts).astype(np.int64),
        np.concatenate(seg_lengths),
    )


def kitti_odometry_errors(
    pred_poses: np.ndarray,
    gt_poses: np.ndarray,
    *,
    lengths: Sequence[float] = KITTI_LENGTHS,
    step_size: int = KITTI_STEP_SIZE,
) -> dict:
    """The KITTI devkit metric (docs/method.md §8.2) of an absolute trajectory against the truth.

    pred_poses, gt_poses: [N,4,4] or [N,3,4] absolute poses, KITTI convention, same N. No alignment
    is done here: scale a monocular trajectory with `align_scale` first.

    For every segment of `kitti_segments` (lengths measured along the ground truth):
    dP = inv(P[first]) @ P[last], dG likewise, E = inv(dP) @ dG; rotation error
    acos(clip((trace(R_E) - 1) / 2, -1, 1)) and translation error |t_E|, each divided by the
    segment length. All segments are pooled into one mean (not a mean of per-length means).

    Units: t_err is reported in % (metres per metre x 100), r_err in degrees per 100 m
    (rad/m x 180/pi x 100). Beware the factor-100 trap of the reference toolkit: it printed
    rad/m x 180/pi, i.e. degrees per METRE, under the label "deg/100m", so its rotation numbers must
    be multiplied by 100 before comparing with published tables (e.g. the paper's 2.11 deg/100 m on
    sequence 09). Distances are float64 here; the C++ devkit accumulates them in float32, which moves
    a segment end by one frame when a distance ties a threshold to ~1e-3 m (measured: 1 of the 3283
    segments of sequence 00 differs, none of sequences 09 and 10).

    Returns dict:
      t_err (%), r_err (deg/100 m), num_segments,
      per_length: {length: {"t_err", "r_err", "num_segments"}} in the same units (NaN when a length
        has no segment),
      segments: {"first", "last", "length", "t_err" (m/m), "r_err" (rad/m), "speed" (m/s at 10 Hz)}
        arrays [num_segments].
    """
    pred = _trajectory(pred_poses, "pred_poses")
    gt = _trajectory(gt_poses, "gt_poses")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred_poses {pred.shape} and gt_poses {gt.shape} must have the same number of frames"
        )
    first, last, seg_length = kitti_segments(gt, lengths, step_size)
    if first.size == 0:
        total = trajectory_distances(gt)[-1]
        raise ValueError(
            f"the ground-truth trajectory ({gt.shape[0]} frames, {total:.1f} m long) is "
            f"shorter than the shortest segment length ({min(lengths)} m): no segment to evaluate"
        )

    delta_pred = np.linalg.inv(pred[first]) @ pred[last]
    delta_gt = np.linalg.inv(gt[first]) @ gt[last]
    error = np.linalg.inv(delta_pred) @ delta_gt
    cos_angle = 0.5 * (np.trace(error[:, :3, :3], axis1=1, axis2=2) - 1.0)
    r_seg = np.arccos(np.clip(cos_angle, -1.0, 1.0)) / seg_length
    t_seg = np.linalg.norm(error[:, :3, 3], axis=1) / seg_length
    speed = seg_length / (0.1 * (last - first + 1))

    t_scale, r_scale = 100.0, 180.0 / np.pi * 100.0
    per_length = {}
    for length in lengths:
        chosen = seg_length == float(length)
        count = int(chosen.sum())
        per_length[length] = {
            "t_err": float(t_seg[chosen].mean() * t_scale) if count else float("nan"),
            "r_err": float(r_seg[chosen].mean() * r_scale) if count else float("nan"),
            "num_segments": count,
        }
    return {
        "t_err": float(t_seg.mean() * t_scale),
        "r_err": float(r_seg.mean() * r_scale),
        "num_segments": int(first.size),
        "per_length": per_length,
        "segments": {
            "first": first,
            "last": last,
            "length": seg_length,
            "t_err": t_seg,
            "r_err": r_seg,
            "speed": speed,
        },
    }


# ----------------------------------------------------------------------------------------------
# Snippet ATE (Monodepth2 / SfMLearner protocol)
# ----------------------------------------------------------------------------------------------


def snippets_from_trajectory(poses: np.ndarray, length: int = 5, stride: int = 1) -> np.ndarray:
    """Overlapping windows of `length` consecutive absolute poses: [N,4,4] -> [M,length,4,4].

    Windows start at frames 0, stride, 2*stride, ... and only complete windows are kept
    (M = (N - length) // stride + 1).
    """
    poses = _trajectory(poses, "poses")
    if length < 2 or stride < 1:
        raise ValueError(
            f"snippet length must be >= 2 and stride >= 1, got length={length}, stride={stride}"
        )
    if poses.shape[0] < length:
        raise ValueError(
            f"a trajectory of {poses.shape[0]} frames has no snippet of {length} frames"
        )
    starts = np.arange(0, poses.shape[0] - length + 1, stride)
    return np.stack([poses[s : s + length] for s in starts])


def snippet_ate(
    pred_snippets: np.ndarray, gt_snippets: np.ndarray, *, monodepth2_normalisation: bool = False
) -> dict:
    """Absolute trajectory error of short snippets, as in the Monodepth2 pose evaluation.

    pred_snippets, gt_snippets: [M,L,4,4] or [M,L,3,4] absolute poses (see `snippets_from_trajectory`).
    Per snippet: both are expressed relative to their first camera (so they start at the same
    pose), pred positions p_k get one least-squares scale s = sum(g.p)/sum(p.p), and the error is
    sqrt(mean_k |s p_k - g_k|^2) (root mean square over the L frames, the first included).

    monodepth2_normalisation: use sqrt(sum_k |s p_k - g_k|^2) / L instead, the expression the
      Monodepth2 evaluation code computes (smaller by sqrt(L)); needed to compare with its tables.

    Returns dict: ate_mean, ate_std (over snippets), per_snippet [M], scales [M].
    """
    pred = np.asarray(pred_snippets)
    gt = np.asarray(gt_snippets)
    for name, array in (("pred_snippets", pred), ("gt_snippets", gt)):
        if array.ndim != 4 or array.shape[2:] not in ((3, 4), (4, 4)):
            raise ValueError(f"{name} must have shape [M,L,4,4] or [M,L,3,4], got {array.shape}")
    if pred.shape[:2] != gt.shape[:2]:
        raise ValueError(
            f"pred_snippets {pred.shape} and gt_snippets {gt.shape} differ in snippet count or length"
        )
    pred, gt = to_homogeneous(pred), to_homogeneous(gt)
    p = (np.linalg.inv(pred[:, :1]) @ pred)[..., :3, 3]  # [M,L,3]
    g = (np.linalg.inv(gt[:, :1]) @ gt)[..., :3, 3]
    denominator = np.sum(p * p, axis=(1, 2))
    if np.any(denominator == 0):
        raise ValueError(
            f"{int(np.sum(denominator == 0))} predicted snippets do not move; no scale can be fitted"
        )
    scales = np.sum(g * p, axis=(1, 2)) / denominator
    squared = np.sum((scales[:, None, None] * p - g) ** 2, axis=(1, 2))
    length = p.shape[1]
    per_snippet = (
        np.sqrt(squared) / length if monodepth2_normalisation else np.sqrt(squared / length)
    )
    return {
        "ate_mean": float(per_snippet.mean()),
        "ate_std": float(per_snippet.std()),
        "per_snippet": per_snippet,
        "scales": scales,
    }
