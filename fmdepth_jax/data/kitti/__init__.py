"""KITTI raw and odometry readers: splits, calibration, OXTS poses, Velodyne ground truth, sources.

Host-side numpy + OpenCV only (no jax), so it runs inside grain worker processes.

Conventions (docs/method.md §2, §8.1):
- Transforms are 4x4 float64 (float32 in sample dicts); ``T_a_b`` maps points of frame ``b`` into
  frame ``a`` (X_a = T_a_b X_b). A *target->source* transform maps target-camera points into the
  source camera, as ``fmdepth_jax.geometry.warp`` expects.
- Rectified KITTI cameras share one rotation (that of rectified camera 0); camera ``k`` differs from
  it by the translation ``K^-1 P_rect_0k[:, 3]``.
- Intrinsics: pixel ``K = P_rect[:3, :3]``; normalised ``K_norm`` has row 0 divided by the image
  width and row 1 by the height (so it applies at any resize of that image).
- Cameras: raw ``l`` -> ``image_02`` (camera 2), ``r`` -> ``image_03`` (camera 3); odometry colour
  ``image_2``/``image_3`` (cameras 2/3), grayscale ``image_0``/``image_1`` (cameras 0/1).
"""

from fmdepth_jax.data.kitti.formats import (
    EARTH_RADIUS,
    RAW_SIDE_TO_CAMERA,
    KittiCalibration,
    KittiDataError,
    SplitEntry,
    T_cam_from_rect0,
    T_cam_imu,
    camera_offset,
    intrinsics_from_projection,
    load_calibration,
    load_object_calibration,
    load_raw_calibration,
    nominal_stereo_transform,
    normalize_intrinsics,
    oxts_relative_transforms,
    oxts_to_poses,
    read_calib_file,
    read_odometry_calib,
    read_odometry_poses,
    read_oxts_packet,
    read_rgb,
    read_split,
    relative_transforms,
    stereo_baseline,
    true_stereo_transform,
)
from fmdepth_jax.data.kitti.ground_truth import (
    GROUND_TRUTHS,
    export_eigen_gt,
    generate_depth_map,
    load_gt_depths,
    raw_velodyne_path,
    read_gt_split_lines,
    read_projected_depth,
    read_velodyne,
)
from fmdepth_jax.data.kitti.sources import KittiOdometrySource, KittiRawSource

__all__ = [
    "EARTH_RADIUS",
    "RAW_SIDE_TO_CAMERA",
    "GROUND_TRUTHS",
    "KittiDataError",
    "SplitEntry",
    "read_split",
    "read_calib_file",
    "KittiCalibration",
    "load_raw_calibration",
    "load_object_calibration",
    "load_calibration",
    "read_odometry_calib",
    "intrinsics_from_projection",
    "normalize_intrinsics",
    "camera_offset",
    "T_cam_from_rect0",
    "stereo_baseline",
    "true_stereo_transform",
    "nominal_stereo_transform",
    "read_oxts_packet",
    "oxts_to_poses",
    "T_cam_imu",
    "relative_transforms",
    "oxts_relative_transforms",
    "read_odometry_poses",
    "read_rgb",
    "read_velodyne",
    "generate_depth_map",
    "raw_velodyne_path",
    "export_eigen_gt",
    "load_gt_depths",
    "read_gt_split_lines",
    "read_projected_depth",
    "KittiRawSource",
    "KittiOdometrySource",
]
