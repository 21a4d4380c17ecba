"""Depth evaluation of a trained model on a test split, with the trivial baselines beside it.

Used by ``train.py`` at the end of a run and by ``evaluate.py``. Predictions are jitted and
batched; metrics are host-side numpy (``evaluation.depth``).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time
import warnings
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmdepth_jax import config_base, system, weights
from fmdepth_jax.analysis import viz
from fmdepth_jax.data import check_files, make_source, pipeline
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.evaluation import drive_poses, odometry_run
from fmdepth_jax.refinement import on_split, per_sample
from fmdepth_jax.runtime import compiler, errors, files, lock, logs
from fmdepth_jax.train import training

# Rows of depth_examples.png.
_PICTURE_ROWS = 4
# Ground truth from the synthetic world and KITTI's lidar is metric; 80 m is the benchmark cap.
MAX_EVAL_DEPTH = 80.0


def collect_test_set(
    config: ml_collections.ConfigDict, split: str = "test"
) -> dict[str, np.ndarray]:
    """Loads the whole test split once (un-augmented): network inputs and native ground truth.

    With ``data.skip_unreadable``, samples that cannot be read are left out (not replaced: the
    metrics are over the readable ones), named in one line and counted in ``"num_unreadable"``.
    """
    source = make_source(
        config.data,
        split,
        ground_truth=config.eval.ground_truth if split == "test" else None,
        gt_root=str(config.eval.get("gt_root", "")),
    )
    d = config.data
    check_files(source, split, skip_unreadable=d.skip_unreadable)
    options = pipeline.PipelineOptions.one_pass(
        d, batch_size=1, keep_gt_native=True, drop_unreadable=d.skip_unreadable
    )
    dataset = pipeline.make_dataset(source, options)
    rows: dict[str, list] = {}
    unreadable: list[str] = []
    for batch in dataset:
        if "unreadable" in batch:
            unreadable.append(str(batch["unreadable"][0]))
            continue
        for key in (
            "images",
            "depth_gt",
            "textureless",
            "K",
            "pose_images_aug",
            "images_aug",
            "stereo_T",
        ):
            if key in batch:
                rows.setdefault(key, []).append(np.asarray(batch[key][0]))
    if "depth_gt" not in rows:
        raise FileNotFoundError(
            f"the {split} split of data.name={d.name!r} has no ground-truth depth; for KITTI export "
            f"it first (fmdepth_jax.data.kitti.export_eigen_gt) or point data.root at lidar data."
        )
    if unreadable:
        print(
            f"{split} split: {len(unreadable)} of {len(source)} samples unreadable and left out of the "
            f"metrics (data.skip_unreadable); the first: {unreadable[0]}",
            flush=True,
        )
    return {
        **{k: np.stack(v) for k, v in rows.items()},
        "num_unreadable": np.int64(len(unreadable)),
        "ground_truth": ground_truth_description(config, source, split),
    }


def ground_truth_description(
    config: ml_collections.ConfigDict, source, split: str = "test"
) -> dict:
    """What the metrics are measured against: ``{"ground_truth", "split", "files"}``, where
    ``files`` counts the samples by the kind of file their depth came from (KITTI)."""
    d = config.data
    if d.name == "synthetic":
        return {
            "ground_truth": "rendered (exact depth of the synthetic world)",
            "split": f"the synthetic {split} world",
            "files": {},
        }
    if d.name == "video":
        return {
            "ground_truth": f"depth maps of {config.eval.gt_root}",
            "split": f"the held-out frames of {d.root}",
            "files": {},
        }
    inline = tuple(d.get(f"{split}_lines", ()))
    where = (
        f"data.{split}_lines ({len(inline)} lines)"
        if inline
        else str(pathlib.Path(d.split_dir) / d[f"{split}_split"])
    )
    files: dict[str, int] = {}
    for index in range(len(source)):
        try:
            path = source[index].get("depth_path") or ""
        except (errors.DataError, OSError):  # left out with data.skip_unreadable
            files["unreadable"] = files.get("unreadable", 0) + 1
            continue
        kind = (
            "Velodyne scan"
            if path.endswith(".bin")
            else "proj_depth/groundtruth"
            if "groundtruth" in path
            else "proj_depth/velodyne"
            if path
            else "none"
        )
        files[kind] = files.get(kind, 0) + 1
    return {
        "ground_truth": config.eval.ground_truth if d.name == "kitti_raw" else "none",
        "split": where,
        "files": files,
    }


def layout_prior(
    config: ml_collections.ConfigDict, shape: tuple[int, int], num: int = 256
) -> np.ndarray:
    """Per-pixel median of the training worlds' ground-truth depth, [H,W] (0 where never valid)."""
    source = make_source(config.data, "train")
    step = max(1, len(source) // num)
    maps = []
    for i in range(0, len(source), step)[:num]:
        sample = source.load(source[i])
        if sample is None or "depth_gt" not in sample:
            continue
        gt = sample["depth_gt"].astype(np.float32)
        if gt.shape != shape:
            gt = cv2.resize(gt, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        maps.append(np.where(gt > 0, gt, np.nan))
    if not maps:
        raise ValueError("the training split has no ground-truth depth for a layout prior")
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            prior = np.nanmedian(np.stack(maps), axis=0)
    return np.nan_to_num(prior, nan=0.0).astype(np.float32)


def predict_test_depths(
    nets, params, batch_stats, images: np.ndarray, batch_size: int
) -> np.ndarray:
    """Depth [N,H,W] for target images [N,H,W,3], predicted in jitted batches (the last one padded)."""

    def predict_depth(p, s, x):  # a named function: the compile line names it
        return system.predict_depth(nets, p, s, x)

    predict = compiler.jit(predict_depth)
    out = []
    start = time.time()
    n = images.shape[0]
    for i in range(0, n, batch_size):
        chunk = images[i : i + batch_size]
        pad = batch_size - chunk.shape[0]
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        out.append(np.asarray(predict(params, batch_stats, jnp.asarray(chunk)))[: batch_size - pad])
        logs.print_progress("predicting", min(i + batch_size, n), n, start, "images")
    return np.concatenate(out)


def resize_depth(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resizes predicted depth by its disparity (bilinear, as the benchmark does)."""
    if depth.shape == tuple(shape):
        return depth
    return depth_eval.disparity_to_depth(depth_eval.resize_disparity_to_gt(1.0 / depth, shape))


def depth_results(
    gts: np.ndarray,
    preds: np.ndarray,
    *,
    textureless: np.ndarray | None = None,
    stereo_scale: float | None = None,
    crop: str | None = None,
) -> dict[str, dict]:
    """Metrics under median scaling (and a fixed stereo scale when given), overall and textureless."""
    preds = [resize_depth(p, g.shape) for p, g in zip(preds, gts)]
    results = {
        "median": depth_eval.evaluate_depth(
            list(gts), preds, median_scaling=True, crop=crop, max_depth=MAX_EVAL_DEPTH
        )
    }
    if stereo_scale:
        results["stereo_scale"] = depth_eval.evaluate_depth(
            list(gts),
            preds,
            median_scaling=False,
            scale=stereo_scale,
            crop=crop,
            max_depth=MAX_EVAL_DEPTH,
        )
    if textureless is not None:
        masked = [np.where(m, g, 0.0) for g, m in zip(gts, textureless)]
        keep = [
            i
            for i, g in enumerate(masked)
            if np.count_nonzero((g > 1e-3) & (g < MAX_EVAL_DEPTH)) > 10
        ]
        if keep:
            results["median_textureless"] = depth_eval.evaluate_depth(
                [masked[i] for i in keep],
                [preds[i] for i in keep],
                median_scaling=True,
                crop=crop,
                max_depth=MAX_EVAL_DEPTH,
            )
    return results


def evaluate_checkpoint(
    config: ml_collections.ConfigDict,
    workdir: str | pathlib.Path,
    *,
    nets=None,
    state: dict | None = None,
    checkpoint: str | None = None,
    baselines: bool = True,
) -> dict[str, Any]:
    """Evaluates a model as ``config.eval`` says, prints the tables and writes ``results.json``.

    Depth on the test split (``eval.depth``), optionally after online refinement
    (``eval.refine_steps`` > 0, docs/method.md §7), and odometry on ``eval.odometry_sequences``
    (docs/method.md §8.2).
    ``state`` (a training state) is used when given, else the weights of ``checkpoint`` (any form
    of ``fmdepth_jax.weights``: a run or checkpoint folder, a converted .msgpack, the authors' or
    Monodepth2's PyTorch files), else the latest checkpoint of ``workdir``.

    ``results.json`` records the checkpoint it scored (``"checkpoint": {"path", "step", "form"}``);
    one that records a newer step of the same checkpoints is kept, and these results go beside it
    as ``results.step_<N>.json`` (one line says so). One process at a time writes into a
    ``workdir`` (``runtime.lock``); a folder that cannot take the results is refused first.
    """
    files.check_run_folder(workdir, "--workdir")
    workdir = pathlib.Path(workdir)
    files.check_own_run_folder(workdir, "--workdir")
    if config is not None:
        config_base.check(config)
    if state is None and checkpoint is None and not workdir.exists():  # before the lock makes it
        raise weights.WeightsError(f"{workdir}: no such file or folder; {weights.ACCEPTED}.")
    writer = jax.process_index() == 0
    if writer:
        files.check_writable(workdir, "--workdir")
    with lock.held(workdir, "evaluate.py", active=writer), files.storage_errors():
        return _evaluate_checkpoint(config, workdir, nets, state, checkpoint, baselines)


def _evaluate_checkpoint(config, workdir: pathlib.Path, nets, state, checkpoint, baselines) -> dict:
    """``evaluate_checkpoint`` in a checked run folder that this process holds."""
    opt_state = None
    if state is None:
        source = checkpoint or workdir
        config, nets, params, batch_stats, loaded = weights.load_for_inference(
            source,
            config,
            needs=networks_needed(config),
            what="--checkpoint" if checkpoint else "evaluation",
        )
        scored = scored_checkpoint(loaded)
        if _split_refinement(config):
            opt_state = on_split.saved_optimizer_state(config, nets, params, batch_stats, source)
    else:
        nets = nets or system.build_networks(config)
        params, batch_stats = jax.device_get(state["params"]), jax.device_get(state["batch_stats"])
        opt_state = state.get("opt_state")
        scored = {
            "path": str(workdir / "checkpoints"),
            "folder": str((workdir / "checkpoints").absolute()),
            "step": int(jax.device_get(state["step"])) if "step" in state else None,
            "form": "training state",
        }

    results: dict[str, Any] = {}
    if config.eval.depth:
        results.update(
            _evaluate_depth(config, nets, params, batch_stats, workdir, baselines, opt_state)
        )
    if config.eval.odometry_sequences:
        odo = odometry_run.evaluate_config_sequences(
            config, nets, params, batch_stats, workdir / "odometry"
        )
        print(
            f"\nOdometry (one global scale per sequence, fitted by {config.eval.odometry_alignment})\n"
            + odometry_run.format_odometry_table(odo),
            flush=True,
        )
        results["odometry"] = odo
    if not results:
        raise ValueError(
            "nothing to evaluate: eval.depth is False and eval.odometry_sequences is empty"
        )
    results["checkpoint"] = scored
    if jax.process_index() == 0:
        workdir.mkdir(parents=True, exist_ok=True)
        target = results_path(workdir, scored)
        files.write_text(target, json.dumps(results, indent=2, default=_json_default))
        print(f"wrote {target}", flush=True)
    return results


def scored_checkpoint(loaded: weights.Weights) -> dict[str, Any]:
    """What ``results.json`` records of the weights it scored: ``{"path", "folder" (the orbax
    folder of step folders, or None), "step" (or None), "form"}``."""
    folder = loaded.checkpoint_dir
    return {
        "path": str(loaded.source),
        "folder": str(folder.absolute()) if folder is not None else None,
        "step": loaded.step,
        "form": loaded.form,
    }


def recorded_checkpoint(path: pathlib.Path) -> dict | None:
    """The ``"checkpoint"`` record of a results.json, or None (missing, unreadable, older format)."""
    try:
        record = json.loads(path.read_text()).get("checkpoint")
    except (OSError, ValueError, AttributeError):
        return None
    return record if isinstance(record, dict) else None


def results_path(workdir: pathlib.Path, scored: dict) -> pathlib.Path:
    """``results.json``, unless it holds the results of a newer step of the same checkpoints (a
    newest checkpoint that could not be read this time): then ``results.step_<N>.json`` beside it,
    said in one line on stderr, so that a run's final numbers are never silently replaced."""
    target = workdir / "results.json"
    kept = recorded_checkpoint(target) if target.is_file() else None
    step = scored.get("step")
    if (
        kept is None
        or step is None
        or not isinstance(kept.get("step"), int)
        or kept.get("folder") != scored.get("folder")
        or kept["step"] <= step
    ):
        return target
    beside = workdir / f"results.step_{step}.json"
    print(
        f"{target} keeps the results of step {kept['step']}, newer than step {step} scored now "
        f"(the newest checkpoint could not be read: see above); these go to {beside}",
        file=sys.stderr,
        flush=True,
    )
    return beside


def networks_needed(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """The networks an evaluation runs: depth; pose for odometry; and for online refinement pose and
    FeatureNet (its encoder, when the feature-metric term is on)."""
    needs = ["depth"] if config.eval.depth else []
    refining = config.eval.depth and (_sample_refinement(config) or _split_refinement(config))
    self_supervised = config.eval.depth and _without_ground_truth(config)
    drive_poses = config.eval.depth and config.eval.get("drive_poses", False)
    if config.eval.odometry_sequences or refining or self_supervised or drive_poses:
        needs.append("pose")
    if (refining and config.loss.use_feature_metric) or (
        self_supervised and (config.loss.use_feature_metric or config.train.feature_mode == "joint")
    ):
        needs.append("feature")
    return tuple(needs)


def _without_ground_truth(config: ml_collections.ConfigDict) -> bool:
    """Own footage without ``eval.gt_root``: evaluation reports the self-supervised loss."""
    return config.data.name == "video" and not config.eval.get("gt_root", "")


def _sample_refinement(config: ml_collections.ConfigDict) -> bool:
    return (
        config.eval.get("refine_mode", "sample") == "sample" and int(config.eval.refine_steps) > 0
    )


def _split_refinement(config: ml_collections.ConfigDict) -> bool:
    return (
        config.eval.get("refine_mode", "sample") == "split"
        and int(config.eval.get("refine_epochs", 0)) > 0
    )


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"results.json: cannot write {type(value).__name__}")


def split_objective(
    config: ml_collections.ConfigDict,
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    split: str,
    *,
    keep_images: int = 0,
    eval_step=None,
) -> tuple[dict[str, float], np.ndarray, int]:
    """The training objective's terms averaged over every sample of ``split``, with running
    statistics and no augmentation: ``(mean terms, the first keep_images targets [k, H, W, 3],
    the number of samples)``.

    On frames the networks never trained on this is the held-out loss; beside the same figure on
    the training frames it measures over-fitting without any ground truth. ``eval_step``: a jitted
    ``training.make_eval_step(nets)`` to reuse over several checkpoints.
    """
    d = config.data
    source = make_source(d, split)
    dataset = pipeline.make_dataset(source, pipeline.PipelineOptions.one_pass(d, batch_size=1))
    eval_step = eval_step or compiler.jit(training.make_eval_step(nets))
    state = {"params": params, "batch_stats": batch_stats, "rng": jax.random.PRNGKey(config.seed)}
    terms: list[dict] = []
    images = []
    start = time.time()
    for i, batch in enumerate(dataset):
        terms.append(jax.device_get(eval_step(state, system.model_inputs(batch, nets))))
        if len(images) < keep_images:
            images.append(np.asarray(batch["images"][0, 0]))
        logs.print_progress(f"{split} loss", i + 1, len(source), start, "samples")
    mean = {k: float(np.mean([t[k] for t in terms])) for k in terms[0]}
    kept = np.stack(images) if images else np.zeros((0, d.height, d.width, 3), np.float32)
    return mean, kept, len(terms)


def _evaluate_self_supervised(config, nets, params, batch_stats, workdir: pathlib.Path) -> dict:
    """Own footage without ground truth: the training objective's terms on the held-out frames
    (running statistics, no augmentation) and a picture of their predicted disparity. No depth
    metric is printed: without ground truth every one would be made up."""
    d = config.data
    # The first few targets, for the picture: the held-out part of a long video is large.
    mean, targets, num_frames = split_objective(
        config, nets, params, batch_stats, "test", keep_images=_PICTURE_ROWS
    )
    preds = predict_test_depths(
        nets, params, batch_stats, targets, min(config.eval.batch_size, len(targets))
    )
    rows = "\n".join(f"| {k} | {v:.5f} |" for k, v in sorted(mean.items()))
    print(
        f"\nSelf-supervised loss on the {num_frames} held-out frames of {d.root} (no ground truth: "
        f"eval.gt_root is empty, so no depth metric is computed)\n| term | mean |\n|---|---|\n{rows}",
        flush=True,
    )
    _write_pictures(workdir, targets, preds, None)
    print(
        f"Depth pictures: {workdir / 'depth_examples.png'}. For the depth table give "
        f"--config.eval.gt_root=<folder of depth maps> (README 'Train on your own video').",
        flush=True,
    )
    return {"self_supervised": mean, "num_test_images": num_frames, "ground_truth": "none"}


def _evaluate_depth(
    config, nets, params, batch_stats, workdir: pathlib.Path, baselines: bool, opt_state=None
) -> dict:
    """Depth rows of the test split (model, refined model, baselines) and the example picture."""
    if _without_ground_truth(config):
        return _evaluate_self_supervised(config, nets, params, batch_stats, workdir)
    test = collect_test_set(config, "test")
    gts = test["depth_gt"]
    target_images = test["images"][:, 0]
    preds = predict_test_depths(nets, params, batch_stats, target_images, config.eval.batch_size)
    crop = "garg" if config.data.name.startswith("kitti") else None
    stereo_scale = config_base.stereo_scale(config) if nets.stereo else None
    textureless = test.get("textureless")

    settings: dict[str, dict] = {}

    def add_rows(name: str, depths: np.ndarray, short: str | None = None) -> None:
        """``name (median scaling)``, ``short (xS stereo scale)`` and ``short, textureless pixels``."""
        results = depth_results(
            gts, depths, textureless=textureless, stereo_scale=stereo_scale, crop=crop
        )
        settings[f"{name} (median scaling)"] = results["median"]
        if "stereo_scale" in results:
            settings[f"{short or name} (x{stereo_scale:g} stereo scale)"] = results["stereo_scale"]
        if "median_textureless" in results:
            settings[f"{short or name}, textureless pixels"] = results["median_textureless"]

    add_rows("model", preds)
    if config.eval.post_process:
        mirrored = predict_test_depths(
            nets,
            params,
            batch_stats,
            np.ascontiguousarray(target_images[:, :, ::-1]),
            config.eval.batch_size,
        )[:, :, ::-1]
        add_rows(
            "model + flip post-processing",
            1.0 / depth_eval.post_process_disparity(1.0 / preds, 1.0 / mirrored),
            "model + post-processing",
        )
    steps = int(config.eval.refine_steps)
    refinement = {}
    if _split_refinement(config):
        epochs = int(config.eval.refine_epochs)
        print(
            f"Refining on the test split as the authors' code does: {epochs} epochs, Adam "
            f"{'resumed from the checkpoint' if opt_state is not None else 'fresh (the weights hold no optimiser state)'}",
            flush=True,
        )
        refined_params, refined_stats, info = on_split.continue_training(
            config, nets, params, batch_stats, epochs=epochs, opt_state=opt_state
        )
        add_rows(
            f"model + {epochs}-epoch split refinement",
            predict_test_depths(
                nets, refined_params, refined_stats, target_images, config.eval.batch_size
            ),
        )
        refinement = {
            "mode": "split",
            "epochs": epochs,
            "steps": info["steps"],
            "resumed_optimizer": info["resumed_optimizer"],
            "seconds": info["seconds"],
        }
    if _sample_refinement(config):
        refined = per_sample.refine_split(
            nets,
            params,
            batch_stats,
            test,
            chunk_size=config.eval.refine_chunk,
            steps=steps,
            lr=config.eval.refine_lr,
            rng=jax.random.PRNGKey(config.seed),
            progress=True,
        )
        add_rows(
            f"model + {steps}-step online refinement per sample",
            refined,
            f"model + {steps}-step refinement per sample",
        )
        refinement = {"mode": "sample", "steps": steps}
    if baselines:
        constant = np.ones_like(gts)
        settings["constant depth (median scaling)"] = depth_results(gts, constant, crop=crop)[
            "median"
        ]
        try:
            prior = layout_prior(config, gts.shape[1:])
            prior_maps = np.repeat(
                np.where(prior > 0, prior, MAX_EVAL_DEPTH)[None], len(gts), axis=0
            )
            prior_results = depth_results(gts, prior_maps, textureless=textureless, crop=crop)
            settings["layout prior (median scaling)"] = prior_results["median"]
            if "median_textureless" in prior_results:
                # The model's textureless row needs the prior on the same pixels to be read against.
                settings["layout prior, textureless pixels"] = prior_results["median_textureless"]
        except ValueError:
            pass
        if config.data.name == "kitti_raw":
            # Lidar frames have no dense layout to learn from the training split; the row prior
            # takes each row's median over the scored frames themselves (an optimistic baseline).
            rows = np.repeat(
                depth_eval.row_prior(gts, max_depth=MAX_EVAL_DEPTH)[None], len(gts), axis=0
            )
            settings["row prior (median scaling)"] = depth_results(gts, rows, crop=crop)["median"]
    table = depth_eval.format_depth_table(settings)
    truth = test["ground_truth"]
    files = ", ".join(f"{kind}: {count}" for kind, count in truth["files"].items())
    print(
        f"\nDepth on the test split ({len(gts)} images of {truth['split']}; ground truth: "
        f"{truth['ground_truth']}{f' ({files})' if files else ''})\n{table}",
        flush=True,
    )
    _write_pictures(workdir, target_images, preds, gts)
    sentence = depth_eval.comparison_sentence(settings)
    if sentence:
        print(sentence, flush=True)
    where = f"Depth pictures: {workdir / 'depth_examples.png'}"
    if (workdir / "tensorboard").is_dir():
        where += f"; training curves: tensorboard --logdir {workdir / 'tensorboard'}"
    print(where + ".", flush=True)
    pose_results = {}
    if config.eval.get("drive_poses", False) and nets.temporal_ids:
        pose_results = _evaluate_drive_poses(config, nets, params, batch_stats)
    return {
        "depth": settings,
        "num_test_images": int(len(gts)),
        "ground_truth": truth,
        **({"drive_poses": pose_results} if pose_results else {}),
        **({"refinement": refinement} if refinement else {}),
        "num_unreadable_skipped": int(test["num_unreadable"]),
    }


def _evaluate_drive_poses(config, nets, params, batch_stats) -> dict:
    """PoseNet's 5-frame ATE over the test split's window of each KITTI raw drive (printed)."""
    results = drive_poses.evaluate_drive_poses(
        config, nets, params, batch_stats, make_source(config.data, "test")
    )
    print(
        f"\nPose on the scored window ({drive_poses.SNIPPET_LENGTH}-frame snippets, each aligned at its "
        f"start and scaled by least squares; ground truth: OXTS)\n"
        + drive_poses.format_drive_pose_table(results),
        flush=True,
    )
    return results


def _write_pictures(
    workdir: pathlib.Path,
    images: np.ndarray,
    preds: np.ndarray,
    gts: np.ndarray | None,
    count: int = 4,
) -> None:
    """A few rows of image | predicted disparity | ground-truth disparity (when ``gts``) as
    ``depth_examples.png``. With ground truth, the prediction is median-scaled to it and both share
    one colour scale; sparse ground truth (lidar) is drawn as dilated points."""
    if jax.process_index() != 0:
        return
    rows = []
    for i in range(min(count, len(images))):
        h, w = images[i].shape[:2]
        zoom = max(1, 640 // w)  # small model inputs are drawn larger so that lidar points show
        size = (w * zoom, h * zoom)
        image = cv2.resize(np.asarray(images[i], np.float32), size, interpolation=cv2.INTER_LINEAR)
        if gts is None:
            disp = cv2.resize(1.0 / preds[i], size, interpolation=cv2.INTER_LINEAR)
            rows.append(np.concatenate([image, viz.colorize_disparity(disp)], axis=1))
            continue
        gt = gts[i]
        valid = (gt > 1e-3) & (gt < MAX_EVAL_DEPTH)
        pred = resize_depth(preds[i], gt.shape)
        if valid.any():
            pred = pred * np.median(gt[valid]) / np.median(pred[valid])
        gt_disp = np.where(valid, 1.0 / np.maximum(gt, 1e-3), 0.0)
        low, high = np.percentile(gt_disp[valid], [1, 99]) if valid.any() else (None, None)
        pred_disp = cv2.resize((1.0 / pred).astype(np.float32), size, interpolation=cv2.INTER_AREA)
        if valid.mean() < 0.3:
            gt_disp = viz.splat_points(gt_disp, size[::-1], radius=zoom)
        else:
            gt_disp = cv2.resize(gt_disp.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
        cells = [
            image,
            viz.colorize_disparity(pred_disp, vmin=low, vmax=high),
            viz.colorize_disparity(gt_disp, vmin=low, vmax=high),
        ]
        rows.append(np.concatenate(cells, axis=1))
    picture = (np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)
    workdir.mkdir(parents=True, exist_ok=True)
    files.write_image(workdir / "depth_examples.png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
