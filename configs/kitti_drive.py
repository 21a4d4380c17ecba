"""FeatDepth on one or more real KITTI raw drives, sized for a CPU.

By default: the first 124 frames of drive 2011_09_26_drive_0005 in the shared data folder
(``$FMDEPTH_SHARED_DATA``, default ``../shared/data``, folder ``kitti_raw_0005``): frames 1-94 of
both cameras train, and the 14 frames with Velodyne scans (even frames 96-122) are scored against
their lidar by the KITTI Eigen protocol (Garg crop, 80 m cap, per-image median scaling; for ``:ms``
also the fixed stereo scale).

    python train.py --config=configs/kitti_drive.py --workdir=runs/drive

Variants:
  :ms (default)  monocular + stereo, frames (0, -1, 1, 's'); depth is metric through the stereo pair
  :m             monocular, frames (0, -1, 1), auto-masking; depth only up to scale
  :tiny          tests: the same data through test-sized networks for a few steps

Other drives: ``--config.data.root=<KITTI raw root> --config.data.split_dir=<folder with
train_files.txt and val_files.txt>`` (lines ``date/drive frame side``; val frames need
``velodyne_points``). The networks start from random weights here (these machines have no ImageNet
files). Elsewhere, start from ImageNet with ``--config.init.depth_encoder=pretrained/resnet18-f37072fd.pth``
(likewise ``init.pose_encoder`` and ``init.feature_encoder``; docs/data.md) and full-width networks
(``--config.model.depth_kwargs='{}'``, same for pose and feature), which is what the paper does.
The CPU recipe's choices and their measurements are in docs/results.md.
"""

import os

from fmdepth_jax.config_base import base_config, take_tiny_programs


def shared_drive_root() -> str:
    """Where the shared KITTI drive lies: ``$FMDEPTH_SHARED_DATA/kitti_raw_0005``."""
    return os.path.join(os.environ.get("FMDEPTH_SHARED_DATA", "../shared/data"), "kitti_raw_0005")


def get_config(variant: str | None = None):
    variant = variant or "ms"
    if variant not in ("ms", "m", "tiny"):
        raise ValueError(
            f"unknown variant {variant!r} of configs/kitti_drive.py; use ms, m or tiny"
        )
    c = base_config()
    c.data.name = "kitti_raw"
    c.data.root = shared_drive_root()
    c.data.split_dir = os.path.join(c.data.root, "splits")
    c.data.train_split = "train_files.txt"
    c.data.val_split = "val_files.txt"
    c.data.test_split = "val_files.txt"  # the scored frames: the only ones with lidar
    c.data.image_ext = "auto"
    c.data.intrinsics = "calibrated"  # the drive's own K, not the 0.58/1.92/0.5/0.5 averages
    c.data.height, c.data.width = 96, 320
    c.data.pose_height, c.data.pose_width = 96, 320
    c.data.frame_ids = (0, -1, 1) if variant == "m" else (0, -1, 1, "s")
    c.data.num_workers = 0
    c.model.depth_layers = c.model.pose_layers = c.model.feature_layers = 18
    c.model.depth_kwargs = {"width": 32, "decoder_channels": 64, "dropout_rate": 0.0}
    c.model.pose_kwargs = {"width": 16, "decoder_channels": 32}
    c.model.feature_kwargs = {"width": 16, "decoder_channels": (4, 8, 16, 32, 64)}
    c.train.feature_mode = "joint"
    c.train.batch_size = 4
    c.train.lr = 1e-3
    c.train.warmup_steps = 100
    c.train.num_steps = 1500
    # 188 training samples: 47 steps an epoch; halved at 60 % and 85 % of the run.
    c.train.lr_decay_epochs = (19.1, 27.1)
    c.train.log_every = 25
    c.train.val_batches = 0
    c.train.val_every = 100_000
    c.train.checkpoint_every = 250
    c.train.image_every = 100_000
    c.eval.batch_size = 14
    c.eval.ground_truth = "velodyne"
    c.eval.drive_poses = True
    # Metres per unit of predicted depth: this date's calibrated baseline (P_rect_02 against
    # P_rect_03: 0.5327 m) over the 0.015 of the training stereo transform.
    c.eval.stereo_scale = 0.5327 / 0.015
    if variant == "tiny":  # every field that shapes a compiled program taken from synthetic.py:tiny
        take_tiny_programs(c)
        c.train.num_steps = 2
        c.train.log_every = c.train.checkpoint_every = 2
    return c
