"""Evaluation: KITTI Eigen-split depth metrics and KITTI odometry metrics (SPEC §6), numpy only."""

from fmdepth_jax.evaluation.depth import (
    GARG_CROP_FRACTIONS,
    METRIC_NAMES,
    STEREO_SCALE_FACTOR,
    compute_depth_errors,
    depth_metrics,
    disparity_to_depth,
    evaluate_depth,
    format_depth_table,
    garg_crop_mask,
    resize_disparity_to_gt,
)
from fmdepth_jax.evaluation.odometry import (
    KITTI_LENGTHS,
    KITTI_STEP_SIZE,
    align_scale,
    chain_relative_poses,
    kitti_odometry_errors,
    kitti_segments,
    read_kitti_poses,
    relative_poses,
    snippet_ate,
    snippets_from_trajectory,
    to_homogeneous,
    trajectory_distances,
    trajectory_from_target_to_next,
    write_kitti_poses,
)

__all__ = [
    "GARG_CROP_FRACTIONS", "METRIC_NAMES", "STEREO_SCALE_FACTOR", "compute_depth_errors",
    "depth_metrics", "disparity_to_depth", "evaluate_depth", "format_depth_table", "garg_crop_mask",
    "resize_disparity_to_gt",
    "KITTI_LENGTHS", "KITTI_STEP_SIZE", "align_scale", "chain_relative_poses", "kitti_odometry_errors",
    "kitti_segments", "read_kitti_poses", "relative_poses", "snippet_ate", "snippets_from_trajectory",
    "to_homogeneous", "trajectory_distances", "trajectory_from_target_to_next", "write_kitti_poses",
]
