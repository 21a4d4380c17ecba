"""The evaluation protocol's switches: pinned ground truth, flip post-processing, intrinsics."""

from __future__ import annotations

import pathlib
import shutil

import cv2
import numpy as np
import pytest

from fmdepth_jax import config_base
from fmdepth_jax.data import kitti, make_source
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.runtime.errors import DataError

ROOT = pathlib.Path(__file__).resolve().parents[1]
DRIVE = "2011_09_26/2011_09_26_drive_0023_sync"


def test_post_processing_takes_each_border_from_the_prediction_that_saw_it_inside():
    width = 41  # u = column / 40: column 2 is u = 0.05, column 3 u = 0.075 (half way down the ramp)
    plain = np.full((1, 2, width), 2.0, np.float32)
    mirrored = np.full((1, 2, width), 6.0, np.float32)
    out = depth_eval.post_process_disparity(plain, mirrored)[0, 0]
    # Worked by hand: weights of (mirrored, plain, mean) are (1, 0, 0) up to u = 0.05, then the
    # mirrored weight falls by 20 per unit of u; the mean takes what neither border weight holds.
    assert out[0] == pytest.approx(6.0) and out[2] == pytest.approx(6.0)
    assert out[3] == pytest.approx(0.5 * 6.0 + 0.5 * 4.0)
    assert (
        out[4] == pytest.approx(4.0)
        and out[20] == pytest.approx(4.0)
        and out[36] == pytest.approx(4.0)
    )
    assert out[37] == pytest.approx(0.5 * 2.0 + 0.5 * 4.0)
    assert out[-1] == pytest.approx(2.0)
    # Symmetric: mirroring both inputs mirrors the output.
    rng = np.random.default_rng(0)
    a, b = rng.random((2, 3, 5, width), dtype=np.float32)
    np.testing.assert_allclose(
        depth_eval.post_process_disparity(a, b)[..., ::-1],
        depth_eval.post_process_disparity(b[..., ::-1], a[..., ::-1]),
        rtol=1e-6,
    )


@pytest.fixture
def kitti_root(shared_data, tmp_path) -> pathlib.Path:
    root = tmp_path / "kitti"
    shutil.copytree(shared_data / "kitti_raw_tiny", root)
    return root


def _kitti_test_config(root: pathlib.Path, ground_truth: str):
    config = config_base.load_config(f"{ROOT / 'configs' / 'overfit_kitti_tiny.py'}:tiny")
    config.data.root = str(root)
    config.eval.ground_truth = ground_truth
    return config


def test_ground_truth_is_pinned_never_swapped(kitti_root):
    """A frame with only the improved map (as after merging the depth benchmark into the raw tree) is
    an error for 'velodyne' and the improved map for 'improved'; the Velodyne files for the rest."""
    velodyne = kitti_root / DRIVE / "proj_depth" / "velodyne" / "image_02" / "0000000003.npz"
    velodyne.unlink()
    improved = kitti_root / DRIVE / "proj_depth" / "groundtruth" / "image_02" / "0000000003.png"
    improved.parent.mkdir(parents=True)
    metres = np.zeros((375, 1242), np.float32)
    metres[200:, 100:300] = 12.5
    cv2.imwrite(str(improved), (metres * 256).astype(np.uint16))

    source = make_source(
        _kitti_test_config(kitti_root, "velodyne").data, "test", ground_truth="velodyne"
    )
    assert source[0]["depth_path"].endswith("velodyne/image_02/0000000001.npz")
    with pytest.raises(
        kitti.KittiDataError,
        match=r"no Velodyne ground truth .* 3 l: looked for .*velodyne_points"
        r"/data/0000000003.bin and .*0000000003.npz.*'improved'",
    ):
        source[2]
    source = make_source(
        _kitti_test_config(kitti_root, "improved").data, "test", ground_truth="improved"
    )
    np.testing.assert_array_equal(source.load(source[2])["depth_gt"], metres)
    with pytest.raises(
        kitti.KittiDataError,
        match=r"no improved ground truth .* 1 l: .*groundtruth/image_02/"
        r"0000000001.png.*eval.ground_truth='velodyne'",
    ):
        source[0]
    # Training's sources still take depth wherever it is (the layout prior's).
    assert make_source(_kitti_test_config(kitti_root, "velodyne").data, "test")[2][
        "depth_path"
    ] == str(improved)


def test_the_evaluation_names_its_ground_truth_and_split(kitti_root):
    from fmdepth_jax.evaluation import run as eval_run

    test = eval_run.collect_test_set(_kitti_test_config(kitti_root, "velodyne"))
    assert test["ground_truth"] == {
        "ground_truth": "velodyne",
        "split": "data.test_lines (5 lines)",
        "files": {"proj_depth/velodyne": 5},
    }
    with pytest.raises(
        DataError,
        match=r"test split: data.test_lines, line 1 .* no improved ground truth .*"
        r"\(4 more of the 5 samples too\)",
    ):
        eval_run.collect_test_set(_kitti_test_config(kitti_root, "improved"))


def test_intrinsics_fixed_or_calibrated(shared_data):
    config = _kitti_test_config(shared_data / "kitti_raw_tiny", "velodyne")
    config.data.intrinsics = "fixed"
    fixed = make_source(config.data, "test")
    np.testing.assert_allclose(
        fixed.load(fixed[0])["K_norm"], [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]
    )
    config.data.intrinsics = "calibrated"
    calibrated = make_source(config.data, "test")
    K = calibrated.load(calibrated[0])["K_norm"]
    # 2011_09_26's P_rect_02 (calib_cam_to_cam.txt) over the 1242 x 375 image.
    np.testing.assert_allclose(
        [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        [721.5377 / 1242, 721.5377 / 375, 609.5593 / 1242, 172.854 / 375],
        rtol=1e-5,
    )
    config.data.intrinsics = "true"
    assert (
        "data.intrinsics='true': must be one of fixed, calibrated"
        in config_base.config_problems(config)
    )


def _median_scaled_abs_rel(gts, preds, masks=None, min_pixels=0) -> list[float]:
    """abs_rel of each image worked out by hand: over the pixels with ground truth in (1e-3, 80) m
    (and inside ``masks``), the prediction scaled by the ratio of medians and clamped to [1e-3, 80];
    images with more than ``min_pixels`` such pixels."""
    per_image = []
    for i, (gt, pred) in enumerate(zip(gts, preds)):
        valid = (gt > 1e-3) & (gt < 80.0) & (True if masks is None else masks[i])
        if valid.sum() > min_pixels:
            ratio = np.median(gt[valid]) / np.median(pred[valid])
            scaled = np.clip(pred[valid] * ratio, 1e-3, 80.0)
            per_image.append(np.mean(np.abs(scaled - gt[valid]) / gt[valid]))
    return per_image


def test_post_processing_adds_its_own_rows(tmp_path, capsys):
    """eval.post_process: rows of the flip-averaged prediction beside the plain model's, from the
    same networks, each scored here by hand: the flip row from the depth of the disparity that
    post-processing makes of the plain prediction and the prediction of the mirrored image, mirrored
    back. The baselines' rows include the layout prior on the textureless pixels, also by hand."""
    from fmdepth_jax import system
    from fmdepth_jax.evaluation import run as eval_run
    from fmdepth_jax.train import training
    from tiny import tiny_config

    config = tiny_config(**{"eval.post_process": True})
    nets = system.build_networks(config)
    # As train() starts (seed 0), jitted: the program other tests and train.py runs load from the cache.
    params, batch_stats = training.initial_variables(config, nets)
    results = eval_run.evaluate_checkpoint(
        config, tmp_path, nets=nets, state={"params": params, "batch_stats": batch_stats}
    )
    rows = results["depth"]
    assert set(rows) >= {
        "model (median scaling)",
        "model + flip post-processing (median scaling)",
        "model + post-processing (x36 stereo scale)",
    }
    assert results["ground_truth"]["ground_truth"].startswith("rendered")

    test = eval_run.collect_test_set(config)
    gts, images = test["depth_gt"], test["images"][:, 0]
    predict = lambda x: eval_run.predict_test_depths(nets, params, batch_stats, x, len(x))
    plain = predict(images)
    mirrored_back = predict(np.ascontiguousarray(images[:, :, ::-1]))[:, :, ::-1]
    assert gts.shape == plain.shape  # no resize between prediction and ground truth here
    flip_averaged = 1.0 / depth_eval.post_process_disparity(1.0 / plain, 1.0 / mirrored_back)
    # Untrained networks are not mirror-symmetric: the two predictions (and rows) differ.
    assert not np.allclose(plain, mirrored_back, rtol=1e-3)
    assert rows["model (median scaling)"]["abs_rel"] == pytest.approx(
        np.mean(_median_scaled_abs_rel(gts, plain)), rel=1e-5
    )
    assert rows["model + flip post-processing (median scaling)"]["abs_rel"] == pytest.approx(
        np.mean(_median_scaled_abs_rel(gts, flip_averaged)), rel=1e-5
    )

    prior = eval_run.layout_prior(config, gts.shape[1:])
    prior = np.where(prior > 0, prior, 80.0)
    per_image = _median_scaled_abs_rel(
        gts, [prior] * len(gts), masks=test["textureless"], min_pixels=10
    )
    assert per_image, "no test image with textureless pixels"
    assert rows["layout prior, textureless pixels"]["abs_rel"] == pytest.approx(
        np.mean(per_image), rel=1e-5
    )
    assert (
        f"textureless pixels: abs_rel {rows['model, textureless pixels']['abs_rel']:.3f} against "
        f"{np.mean(per_image):.3f} for the layout prior."
    ) in capsys.readouterr().out


@pytest.mark.slow
def test_split_refinement_continues_training_with_adam_resumed_and_the_lr_restarted():
    """eval.refine_mode='split' (the authors' procedure): train steps on the test split, the lr back at
    its base and halved half way, Adam's moments and count carried on, the schedule's count fresh."""
    import jax
    import optax

    from fmdepth_jax import system
    from fmdepth_jax.refinement import on_split
    from fmdepth_jax.train import training
    from tiny import tiny_config

    config = tiny_config()  # 8 test samples, batch 2: 4 steps an epoch
    nets = system.build_networks(config)
    params, batch_stats = training.initial_variables(config, nets)  # seed 0, as train() starts
    tx, _ = training.make_optimizer(config, 1)
    clip, (adam, schedule) = training.create_state(
        params, batch_stats, tx, jax.random.PRNGKey(0), nets.feature_mode
    )["opt_state"]
    assert isinstance(adam, optax.ScaleByAdamState) and isinstance(
        schedule, optax.ScaleByScheduleState
    )
    # As after 600 training steps: Adam has moved on, and so has the training schedule's count.
    trained = (
        clip,
        (
            adam._replace(count=adam.count + 600, mu=adam.mu + 1e-3, nu=adam.nu + 1e-6),
            schedule._replace(count=schedule.count + 600),
        ),
    )

    new_params, _, info = on_split.continue_training(
        config, nets, params, batch_stats, epochs=1, opt_state=trained, progress=False
    )
    assert info["steps"] == 4 and info["samples"] == 8 and info["resumed_optimizer"]
    base = config.train.lr
    np.testing.assert_allclose(
        info["lr"], [base, base, base / 2, base / 2], rtol=1e-6
    )  # halved at epoch 0.5
    _, (adam_after, schedule_after) = info["opt_state"]
    assert int(adam_after.count) == 604 and int(schedule_after.count) == 4
    moved = [
        bool(np.any(np.asarray(a) != np.asarray(b)))
        for a, b in zip(jax.tree.leaves(params["depth"]), jax.tree.leaves(new_params["depth"]))
    ]
    assert np.mean(moved) > 0.9, np.mean(moved)
