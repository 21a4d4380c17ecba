"""Odometry runner: exact ground-truth transforms score zero, the pose path matches training's,
and the untrained tiny model runs end to end on the synthetic drive and on real KITTI frames."""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import config_base, system
from fmdepth_jax.data import synthetic
from fmdepth_jax.evaluation import odometry, odometry_run

CONFIG_FILE = pathlib.Path(__file__).resolve().parents[1] / "configs" / "synthetic.py"
NUM_FRAMES = 40
# The synthetic drive moves about 1 m per frame: segments of a few metres replace KITTI's 100-800 m.
SHORT_LENGTHS = (5, 10, 20)


def tiny_config():
    return config_base.load_config(f"{CONFIG_FILE}:tiny")


@pytest.fixture(scope="module")
def world():
    return synthetic.SyntheticWorld(seed=synthetic.world_seed("test", 3), num_frames=NUM_FRAMES)


@pytest.fixture(scope="module")
def drive(world):
    """Ground-truth trajectory [N,4,4] (camera i -> camera 0) and target -> next transforms [N-1,4,4]."""
    first = world.camera_to_world(0)
    gt = np.stack([np.linalg.inv(first) @ world.camera_to_world(i) for i in range(NUM_FRAMES)])
    # Independently of the chaining code: the world's own target -> source transform for source i+1.
    target_to_next = np.stack(
        [world.relative_pose((i, "l"), (i + 1, "l")) for i in range(NUM_FRAMES - 1)]
    )
    return gt, target_to_next


@pytest.fixture(scope="module")
def model():
    config = tiny_config()
    nets = system.build_networks(config)
    d = config.data
    # Only PoseNet is used here. Its variables are drawn with numpy in the shapes Flax reports
    # (He-normal kernels, zero biases, identity BatchNorm): compiling Flax's initialisers costs
    # over a minute on the shared 2-core CPU, and an untrained network is all these tests need.
    pair = jnp.zeros((1, d.pose_height, d.pose_width, 6), jnp.float32)
    shapes = jax.eval_shape(lambda r: nets.pose.init(r, pair, train=False), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            fan_in = int(np.prod(leaf.shape[:-1]))
            return rng.normal(0.0, np.sqrt(2.0 / fan_in), leaf.shape).astype(np.float32)
        return (np.ones if name in ("scale", "var") else np.zeros)(leaf.shape, np.float32)

    variables = jax.tree_util.tree_map_with_path(draw, shapes)
    return config, nets, {"pose": variables["params"]}, {"pose": variables["batch_stats"]}


def test_ground_truth_transforms_score_zero(drive, tmp_path):
    gt, target_to_next = drive
    result = odometry_run.evaluate_transforms(
        target_to_next, gt, out_dir=tmp_path, name="gt", lengths=SHORT_LENGTHS, step_size=5
    )
    assert result["num_segments"] > 0
    assert result["t_err"] < 1e-6 and result["r_err"] < 1e-4  # arccos near 1: ~1e-8 rad noise
    assert abs(result["scale"] - 1.0) < 1e-9
    assert result["ate_mean"] < 1e-9 and result["rot_err_deg"] < 1e-5
    assert 30.0 < result["path_length_m"] < 50.0  # ~1 m per frame
    assert pathlib.Path(result["plot"]).stat().st_size > 1000
    np.testing.assert_allclose(odometry.read_kitti_poses(result["poses_file"]), gt, atol=1e-6)


def test_scale_is_absorbed_and_rotation_errors_are_not(drive):
    gt, target_to_next = drive
    halved = target_to_next.copy()
    halved[:, :3, 3] *= 0.5  # a monocular prediction at half the metric scale
    result = odometry_run.evaluate_transforms(halved, gt, lengths=SHORT_LENGTHS, step_size=5)
    np.testing.assert_allclose(result["scale"], 2.0, rtol=1e-9)
    assert result["t_err"] < 1e-6 and result["ate_mean"] < 1e-9

    # A constant yaw bias of 0.5 degree per step: rotation error 0.5 deg per ~1 m step = ~50 deg/100 m.
    angle = np.deg2rad(0.5)
    yaw = np.eye(4)
    yaw[[0, 0, 2, 2], [0, 2, 0, 2]] = [np.cos(angle), np.sin(angle), -np.sin(angle), np.cos(angle)]
    biased = yaw @ target_to_next
    result = odometry_run.evaluate_transforms(biased, gt, lengths=SHORT_LENGTHS, step_size=5)
    np.testing.assert_allclose(result["rot_err_deg"], 0.5, rtol=1e-3)
    # The drive turns only gently (yaw sway, small pitch), so the biases add up almost exactly:
    # a segment of k steps is off by ~0.5 k degrees, divided by its length, x100 for deg/100 m.
    first, last, length = odometry.kitti_segments(gt, SHORT_LENGTHS, 5)
    expected = np.mean(0.5 * (last - first) / length) * 100.0
    np.testing.assert_allclose(result["r_err"], expected, rtol=0.03)
    assert result["t_err"] > 1.0


def test_short_sequence_reports_why_there_is_no_kitti_error(drive):
    gt, target_to_next = drive
    result = odometry_run.evaluate_transforms(target_to_next, gt)  # KITTI lengths: 100 m and up
    assert result["num_segments"] == 0 and np.isnan(result["t_err"]) and "shorter" in result["note"]
    with pytest.raises(ValueError, match="one transform per consecutive pair"):
        odometry_run.evaluate_transforms(target_to_next[:-1], gt)


def test_pose_path_matches_training_predict_poses(model, world):
    config, nets, params, stats = model
    d = config.data
    frames = np.stack(
        [world.render(i, "l", d.pose_height, d.pose_width)["image"] for i in range(5)]
    )
    got = odometry_run.predict_sequence_poses(nets, params, stats, frames, batch_size=3)
    assert got.shape == (4, 4, 4)
    # Training's path for frame_ids (0, 1): target i, source i+1, same network call.
    nets01 = dataclasses.replace(nets, frame_ids=(0, 1))
    pose_images = jnp.asarray(np.stack([frames[:-1], frames[1:]], axis=1))
    expected, _ = jax.jit(lambda p, s, x: system.predict_poses(nets01, p, s, x, train=False))(
        params, stats, pose_images
    )
    np.testing.assert_allclose(got, np.asarray(expected)[:, 0], atol=1e-5)
    R = got[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.tile(np.eye(3), (4, 1, 1)), atol=1e-5)


def test_untrained_model_end_to_end_on_the_synthetic_drive(model, world, drive, tmp_path):
    config, nets, params, stats = model
    d = config.data
    gt, _ = drive
    count = 16
    frames = np.stack(
        [world.render(i, "l", d.pose_height, d.pose_width)["image"] for i in range(count)]
    )
    result = odometry_run.evaluate_odometry(
        nets,
        params,
        stats,
        frames,
        gt[:count],
        out_dir=tmp_path,
        name="synthetic",
        batch_size=8,
        lengths=(5, 10),
        step_size=2,
    )
    assert result["num_frames"] == count and result["num_segments"] > 0
    for key in ("t_err", "r_err", "ate_mean", "rot_err_deg", "scale"):
        assert np.isfinite(result[key]), key
    assert (tmp_path / "synthetic_trajectory.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="frames but"):
        odometry_run.evaluate_odometry(nets, params, stats, frames[:-1], gt[:count])


def test_real_kitti_frames(model, shared_data, tmp_path):
    config, nets, params, stats = model
    d = config.data
    sequence = shared_data / "kitti_odom_sample" / "00"
    paths = sorted((sequence / "image_0").glob("*.png"))
    gt = odometry.read_kitti_poses(shared_data / "kitti_odom_gt_poses" / "00.txt")[: len(paths)]
    frames = odometry_run.read_sequence_frames(paths, d.pose_height, d.pose_width)
    assert frames.shape == (len(paths), d.pose_height, d.pose_width, 3)
    np.testing.assert_array_equal(frames[..., 0], frames[..., 2])  # greyscale repeated
    result = odometry_run.evaluate_odometry(
        nets,
        params,
        stats,
        frames,
        gt,
        out_dir=tmp_path,
        name="00",
        batch_size=8,
        lengths=(2, 4),
        step_size=1,
    )
    assert result["num_segments"] > 0 and np.isfinite(result["t_err"])
    # The ground truth's own transforms score zero on real poses as well.
    gt_T = np.linalg.inv(odometry.relative_poses(gt))
    exact = odometry_run.evaluate_transforms(gt_T, gt, lengths=(2, 4), step_size=1)
    assert exact["t_err"] < 1e-6 and exact["r_err"] < 1e-4


def test_config_sequences_synthetic_drive(model, tmp_path):
    config, nets, params, stats = model
    config = config.copy_and_resolve_references()
    config.eval.odometry_sequences, config.eval.odometry_frames = ("0",), 12
    config.eval.odometry_lengths = (4, 8)
    frames, gt = odometry_run.load_sequence(config, "0")
    world = synthetic.SyntheticWorld(
        synthetic.world_seed("test", 0, odometry_run.SYNTHETIC_DRIVE_SEED), num_frames=12
    )
    np.testing.assert_array_equal(
        frames[5], world.render(5, "l", config.data.pose_height, config.data.pose_width)["image"]
    )
    # Frame 0 is the origin and the ground truth's steps are the world's own relative poses.
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.inv(gt[4]) @ gt[3], world.relative_pose((3, "l"), (4, "l")), atol=1e-9
    )
    # evaluate.py's path: depth off, odometry on -> results.json and a trajectory picture.
    from fmdepth_jax.evaluation import run as eval_run

    config.eval.depth = False
    results = eval_run.evaluate_checkpoint(
        config, tmp_path, nets=nets, state={"params": params, "batch_stats": stats}
    )
    row = results["odometry"]["0"]
    assert row["num_frames"] == 12 and row["num_segments"] > 0 and np.isfinite(row["t_err"])
    assert (tmp_path / "odometry" / "0_trajectory.png").stat().st_size > 1000
    written = __import__("json").loads((tmp_path / "results.json").read_text())
    np.testing.assert_allclose(written["odometry"]["0"]["t_err"], row["t_err"])
    with pytest.raises(ValueError, match="numbered"):
        odometry_run.load_sequence(config, "09a")


def test_config_sequences_kitti_layout_and_errors(model, shared_data, tmp_path):
    config, nets, params, stats = model
    config = config.copy_and_resolve_references()
    config.data.name = "kitti_odom"
    config.eval.odometry_root = str(shared_data / "kitti_odom_sample")
    config.eval.odometry_poses = str(shared_data / "kitti_odom_gt_poses")
    paths = sorted((shared_data / "kitti_odom_sample" / "00" / "image_0").glob("*.png"))
    with pytest.raises(ValueError, match=f"{len(paths)} frames .* but 4541 poses"):
        odometry_run.load_sequence(config, "00")  # the sample holds the first frames only
    config.eval.odometry_frames = len(paths)
    frames, gt = odometry_run.load_sequence(config, "00")
    assert frames.shape == (len(paths), config.data.pose_height, config.data.pose_width, 3)
    np.testing.assert_array_equal(
        gt,
        odometry.to_homogeneous(
            odometry.read_kitti_poses(shared_data / "kitti_odom_gt_poses" / "00.txt")
        )[: len(paths)],
    )
    with pytest.raises(FileNotFoundError, match="sequences/05"):
        odometry_run.load_sequence(config, "05")
    config.eval.odometry_poses = str(tmp_path)
    with pytest.raises(FileNotFoundError, match="odometry_poses"):
        odometry_run.load_sequence(config, "00")
