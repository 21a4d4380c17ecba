"""Odometry evaluation of a trained PoseNet on a frame sequence (docs/method.md §8.2: KITTI 09/10).

``predict_sequence_poses`` runs the pose network on consecutive pairs (frame i, frame i+1) in
jitted batches, exactly as training sees a pair whose source follows the target (temporal order,
``invert=False``): each output maps camera-i points into camera i+1 (target -> next).
``evaluate_transforms`` chains those into a trajectory (``odometry.trajectory_from_target_to_next``),
fits one global scale (``odometry.align_scale``; monocular poses have none, and stereo-trained
ones are in units of the 0.015 nominal baseline) and computes the KITTI devkit errors, the
Monodepth2 snippet ATE, a per-step rotation error and a bird's-eye trajectory plot.
``evaluate_odometry`` does both. Host-side metrics are float64 numpy.
"""

from __future__ import annotations

import functools
import pathlib
import time
from collections.abc import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from fmdepth_jax import geometry
from fmdepth_jax.analysis import viz
from fmdepth_jax.data import pipeline, synthetic
from fmdepth_jax.evaluation import odometry
from fmdepth_jax.runtime import compiler, logs


def _as_float_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 2:
        raise ValueError(
            f"frames must be [N>=2,Hp,Wp,3] (a sequence at the pose resolution), got shape "
            f"{frames.shape}"
        )
    if frames.dtype == np.uint8:
        return frames.astype(np.float32) / np.float32(255.0)
    return frames.astype(np.float32)


@functools.partial(compiler.jit, static_argnums=0)
def pair_poses(
    nets, params: dict, batch_stats: dict, first: jax.Array, second: jax.Array
) -> jax.Array:
    """T [B,4,4] mapping points of camera ``first`` [B,Hp,Wp,3] into camera ``second`` (jitted).

    The pose net sees concat(first, second) along channels with running BN statistics and its
    output is not inverted, as ``system.predict_poses`` does for a source after the target.
    ``nets`` is static (``Networks`` is hashable), so one compilation serves every call.
    """
    pair = jnp.concatenate([first, second], axis=-1)
    axis_angle, translation = nets.pose.apply(
        {"params": params["pose"], "batch_stats": batch_stats["pose"]}, pair, train=False
    )
    return geometry.pose_to_matrix(axis_angle, translation, invert=False)


def predict_sequence_poses(
    nets,
    params: dict,
    batch_stats: dict,
    frames: np.ndarray,
    *,
    batch_size: int = 16,
    progress: bool = False,
) -> np.ndarray:
    """Target -> next transforms [N-1,4,4] float64 of a sequence.

    Args:
      nets: ``system.Networks``; params / batch_stats: ``{"depth","pose","feature"}`` trees.
      frames: [N,Hp,Wp,3] float in [0,1] (uint8 is divided by 255), in temporal order, at the pose
        resolution of the config (``data.pose_height`` x ``data.pose_width``).
      batch_size: pairs per jitted call (the last batch is padded, so it compiles once).
    Returns:
      T[i] maps camera-i points into camera i+1 (``trajectory_from_target_to_next`` chains them).
    """
    frames = _as_float_frames(frames)
    n_pairs = frames.shape[0] - 1
    batch_size = max(1, min(int(batch_size), n_pairs))
    out = []
    start = time.time()
    for lo in range(0, n_pairs, batch_size):
        idx = np.arange(lo, min(lo + batch_size, n_pairs))
        take = np.concatenate([idx, np.full(batch_size - idx.size, idx[-1])])
        T = pair_poses(nets, params, batch_stats, frames[take], frames[take + 1])
        out.append(np.asarray(T, np.float64)[: idx.size])
        if progress:
            logs.print_progress("poses", int(idx[-1]) + 1, n_pairs, start, "pairs")
    return np.concatenate(out)


def _rotation_angles_deg(R: np.ndarray) -> np.ndarray:
    cos = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def evaluate_transforms(
    target_to_next: np.ndarray,
    gt_poses: np.ndarray,
    *,
    out_dir: str | pathlib.Path | None = None,
    name: str = "sequence",
    lengths: Sequence[float] = odometry.KITTI_LENGTHS,
    step_size: int = odometry.KITTI_STEP_SIZE,
    snippet_length: int = 5,
    alignment: str = "least_squares",
) -> dict:
    """Odometry metrics of predicted target -> next transforms against a ground-truth trajectory.

    Args:
      target_to_next: [N-1,4,4] (``predict_sequence_poses``).
      gt_poses: [N,4,4] or [N,3,4] absolute poses, KITTI convention (camera i -> world).
      out_dir: when given, writes ``{name}_trajectory.png`` (x-z plot, scale-aligned prediction vs
        ground truth) and ``{name}_pred.txt`` (the aligned trajectory, KITTI pose format).
      lengths, step_size: segments of the devkit metric (KITTI: 100..800 m every 10 frames; pass
        shorter lengths for short sequences). When the ground truth is shorter than every length,
        t_err / r_err are NaN, num_segments 0 and ``note`` says why.
      snippet_length: frames per snippet of the ATE (Monodepth2: 5).
      alignment: how the one global scale is fitted (``odometry.align_scale``'s ``method``).
    Returns:
      dict: name, num_frames, path_length_m, scale (global alignment factor), alignment, t_err (%), r_err
      (deg/100 m), num_segments, per_length, ate_mean, ate_std (metres, per-snippet scaling),
      rot_err_deg (mean rotation error of a step, scale-free), and the written file paths.
    """
    gt = odometry.to_homogeneous(gt_poses)
    T = np.asarray(target_to_next, np.float64)
    if gt.ndim != 3 or T.ndim != 3 or T.shape[0] != gt.shape[0] - 1:
        raise ValueError(
            f"target_to_next {T.shape} must hold one transform per consecutive pair of the "
            f"{gt.shape} ground-truth poses (N-1 = {gt.shape[0] - 1 if gt.ndim == 3 else '?'})"
        )
    pred = odometry.trajectory_from_target_to_next(T, initial=gt[0])
    aligned, scale = odometry.align_scale(pred, gt, method=alignment)
    result = {
        "name": name,
        "num_frames": int(gt.shape[0]),
        "path_length_m": float(odometry.trajectory_distances(gt)[-1]),
        "scale": float(scale),
        "alignment": alignment,
    }
    try:
        errors = odometry.kitti_odometry_errors(aligned, gt, lengths=lengths, step_size=step_size)
        result.update(
            t_err=errors["t_err"],
            r_err=errors["r_err"],
            num_segments=errors["num_segments"],
            per_length=errors["per_length"],
        )
    except ValueError as error:  # a sequence shorter than every segment length
        result.update(
            t_err=float("nan"), r_err=float("nan"), num_segments=0, per_length={}, note=str(error)
        )
    if gt.shape[0] >= snippet_length:
        ate = odometry.snippet_ate(
            odometry.snippets_from_trajectory(pred, snippet_length),
            odometry.snippets_from_trajectory(gt, snippet_length),
        )
        result.update(ate_mean=ate["ate_mean"], ate_std=ate["ate_std"])
    gt_step = odometry.relative_poses(gt)  # next -> current; the prediction's is inv(T)
    step_error = np.linalg.inv(gt_step) @ np.linalg.inv(T)
    result["rot_err_deg"] = float(_rotation_angles_deg(step_error[:, :3, :3]).mean())

    if out_dir is not None:
        out_dir = pathlib.Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        title = f"{name}: t_err {result['t_err']:.2f} %, r_err {result['r_err']:.2f} deg/100 m"
        result["plot"] = str(
            viz.trajectory_plot(aligned, gt, out_dir / f"{name}_trajectory.png", title)
        )
        poses_path = out_dir / f"{name}_pred.txt"
        odometry.write_kitti_poses(poses_path, aligned)
        result["poses_file"] = str(poses_path)
    return result


def evaluate_odometry(
    nets,
    params: dict,
    batch_stats: dict,
    frames: np.ndarray,
    gt_poses: np.ndarray,
    *,
    out_dir: str | pathlib.Path | None = None,
    name: str = "sequence",
    batch_size: int = 16,
    lengths: Sequence[float] = odometry.KITTI_LENGTHS,
    step_size: int = odometry.KITTI_STEP_SIZE,
    snippet_length: int = 5,
    progress: bool = False,
    alignment: str = "least_squares",
) -> dict:
    """``predict_sequence_poses`` then ``evaluate_transforms`` (see both for the arguments)."""
    gt = odometry.to_homogeneous(gt_poses)
    if np.shape(frames)[0] != gt.shape[0]:
        raise ValueError(
            f"{np.shape(frames)[0]} frames but {gt.shape[0]} ground-truth poses for {name}; "
            "they must correspond one to one"
        )
    T = predict_sequence_poses(
        nets, params, batch_stats, frames, batch_size=batch_size, progress=progress
    )
    return evaluate_transforms(
        T,
        gt,
        out_dir=out_dir,
        name=name,
        lengths=lengths,
        step_size=step_size,
        snippet_length=snippet_length,
        alignment=alignment,
    )


def read_sequence_frames(
    paths: Sequence[str | pathlib.Path], height: int, width: int
) -> np.ndarray:
    """Images (colour or greyscale files, e.g. KITTI odometry image_2 or image_0) -> [N,H,W,3] float32.

    Resized as the data pipeline does (area when shrinking, bilinear when enlarging); greyscale is
    repeated over the three channels.
    """
    frames = []
    for path in paths:
        image = cv2.imread(
            str(path), cv2.IMREAD_COLOR
        )  # greyscale files come back as 3 equal channels
        if image is None:
            raise FileNotFoundError(f"cannot read frame {path}")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        flag = pipeline.interpolation_for(image.shape[:2], (height, width))
        frames.append(cv2.resize(image, (width, height), interpolation=flag))
    if not frames:
        raise ValueError("read_sequence_frames: no paths given")
    return np.stack(frames).astype(np.float32) / np.float32(255.0)


# ----------------------------------------------------------------------------------------------
# Sequences named by a run config (evaluate.py)
# ----------------------------------------------------------------------------------------------
# Synthetic odometry drives are test worlds of this seed: unseen in training (seed 0 train worlds)
# and distinct from the depth test (seed 0 test worlds) and validation (seed 1) streets.
SYNTHETIC_DRIVE_SEED = 2
SYNTHETIC_DRIVE_FRAMES = 100
# The synthetic car moves about a metre a frame, so KITTI's 100-800 m segments would not fit.
SYNTHETIC_LENGTHS = (10, 20, 40, 80)


def _kitti_sequence_paths(
    eval_config, root: str, name: str
) -> tuple[list[pathlib.Path], pathlib.Path]:
    """(frame image paths in order, ground-truth pose file) of KITTI odometry sequence ``name``."""
    base = pathlib.Path(root)
    candidates = [base / "sequences" / name, base / name]
    seq_dir = next((p for p in candidates if p.is_dir()), None)
    if seq_dir is None:
        raise FileNotFoundError(
            f"odometry sequence {name}: none of {[str(p) for p in candidates]} exists; set "
            f"--config.eval.odometry_root to the folder holding sequences/{name}/ (or {name}/)"
        )
    camera = eval_config.odometry_camera
    if camera == "auto":  # colour camera 2 when present, else the greyscale camera 0
        camera = "image_2" if (seq_dir / "image_2").is_dir() else "image_0"
    paths = sorted(p for p in (seq_dir / camera).glob("*") if p.suffix.lower() in (".png", ".jpg"))
    if not paths:
        raise FileNotFoundError(
            f"odometry sequence {name}: no .png/.jpg frames in {seq_dir / camera}"
        )
    poses_dir = pathlib.Path(eval_config.odometry_poses or base / "poses")
    pose_file = poses_dir / f"{name}.txt"
    if not pose_file.is_file():
        raise FileNotFoundError(
            f"odometry sequence {name}: ground truth {pose_file} does not exist; set "
            f"--config.eval.odometry_poses to the folder with the devkit's poses/NN.txt files"
        )
    return paths, pose_file


def load_sequence(config, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames [N,Hp,Wp,3] float32 in [0,1], ground-truth poses [N,4,4]) of a config's sequence.

    Synthetic data: ``name`` is the index of a drive (a test world of ``SYNTHETIC_DRIVE_SEED``) of
    ``eval.odometry_frames`` frames (0: ``SYNTHETIC_DRIVE_FRAMES``). KITTI: ``name`` is an odometry
    sequence ("09") under ``eval.odometry_root`` (default ``data.root``), its poses under
    ``eval.odometry_poses`` (default ``<root>/poses``); ``eval.odometry_frames`` > 0 keeps only the
    first frames. Frames are at the pose network's resolution.
    """
    d, e = config.data, config.eval
    if d.name == "synthetic":
        if not name.isdigit():
            raise ValueError(
                f"eval.odometry_sequences: synthetic drives are numbered (e.g. '0'), got {name!r}"
            )
        count = int(e.odometry_frames) or SYNTHETIC_DRIVE_FRAMES
        world = synthetic.SyntheticWorld(
            synthetic.world_seed("test", int(name), SYNTHETIC_DRIVE_SEED), num_frames=count
        )
        first = np.linalg.inv(world.camera_to_world(0))
        gt = np.stack([first @ world.camera_to_world(i) for i in range(count)])
        frames = np.stack(
            [world.render(i, "l", d.pose_height, d.pose_width)["image"] for i in range(count)]
        )
        return frames.astype(np.float32), gt
    root = e.odometry_root or d.root
    if not root:
        raise ValueError(
            "odometry evaluation on KITTI needs --config.eval.odometry_root=<odometry folder>"
        )
    paths, pose_file = _kitti_sequence_paths(e, root, name)
    gt = odometry.to_homogeneous(odometry.read_kitti_poses(pose_file))
    if int(e.odometry_frames) > 0:
        paths, gt = paths[: int(e.odometry_frames)], gt[: int(e.odometry_frames)]
    if len(paths) != len(gt):
        raise ValueError(
            f"odometry sequence {name}: {len(paths)} frames in {paths[0].parent} but {len(gt)} "
            f"poses in {pose_file}; they must correspond one to one"
        )
    return read_sequence_frames(paths, d.pose_height, d.pose_width), gt


def evaluate_config_sequences(
    config, nets, params: dict, batch_stats: dict, out_dir: str | pathlib.Path
) -> dict[str, dict]:
    """``evaluate_odometry`` on every sequence of ``eval.odometry_sequences`` -> {name: result}."""
    e = config.eval
    lengths = tuple(e.odometry_lengths) or (
        SYNTHETIC_LENGTHS if config.data.name == "synthetic" else odometry.KITTI_LENGTHS
    )
    results = {}
    for name in e.odometry_sequences:
        name = str(name)
        frames, gt = load_sequence(config, name)
        results[name] = evaluate_odometry(
            nets,
            params,
            batch_stats,
            frames,
            gt,
            out_dir=out_dir,
            name=name,
            batch_size=e.batch_size,
            lengths=lengths,
            progress=True,
            alignment=e.odometry_alignment,
        )
    return results


def format_odometry_table(results: dict[str, dict]) -> str:
    """Rows of sequence | frames | t_err % | r_err deg/100m | ATE m (mean ± std) | scale."""
    header = f"{'sequence':>10} {'frames':>7} {'t_err %':>9} {'r_err °/100m':>13} {'ATE m':>17} {'scale':>9}"
    lines = [header, "-" * len(header)]
    for name, r in results.items():
        ate = f"{r['ate_mean']:.4f} ± {r['ate_std']:.4f}" if "ate_mean" in r else "n/a"
        lines.append(
            f"{name:>10} {r['num_frames']:>7d} {r['t_err']:>9.2f} {r['r_err']:>13.2f} {ate:>17} "
            f"{r['scale']:>9.4g}"
        )
    return "\n".join(lines)
