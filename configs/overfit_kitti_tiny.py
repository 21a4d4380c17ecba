"""Real-data smoke test: overfit the 7 real frames of shared/data/kitti_raw_tiny (M or MS).

Within a few minutes on a 2-core CPU the abs_rel against the projected lidar depth (median
scaling, Garg crop) falls clearly below the untrained model's.

    python train.py --config=configs/overfit_kitti_tiny.py:ms --workdir=runs/overfit \\
        --config.data.root=../shared/data/kitti_raw_tiny

``:tiny`` (tests of the data paths: missing and corrupt frames) puts these frames through the
networks, sizes and schedule of ``configs/synthetic.py:tiny``, so both compile the same programs.
"""

import os

from fmdepth_jax.config_base import base_config, take_tiny_programs

DRIVE = "2011_09_26/2011_09_26_drive_0023_sync"


def get_config(variant: str | None = None):
    variant = variant or "ms"
    if variant not in ("m", "ms", "tiny"):
        raise ValueError(
            f"unknown variant {variant!r} of configs/overfit_kitti_tiny.py; use m, ms or tiny"
        )
    c = base_config()
    c.data.name = "kitti_raw"
    c.data.root = os.path.join(
        os.environ.get("FMDEPTH_SHARED_DATA", "../shared/data"), "kitti_raw_tiny"
    )
    # Frames 1..5 have both neighbours; the stereo side of each is used too.
    c.data.train_lines = tuple(f"{DRIVE} {i} {s}" for i in range(1, 6) for s in ("l", "r"))
    c.data.val_lines = tuple(f"{DRIVE} {i} l" for i in range(1, 6))
    c.data.test_lines = tuple(f"{DRIVE} {i} l" for i in range(1, 6))
    c.data.height, c.data.width = 96, 320
    c.data.pose_height, c.data.pose_width = 96, 320
    c.data.frame_ids = (0, -1, 1) if variant == "m" else (0, -1, 1, "s")
    c.data.augment = False
    # The true K of this drive (its calibration files); the recipe configs use the authors' fixed K.
    # tests/test_overfit_real.py's threshold was measured with this one.
    c.data.intrinsics = "calibrated"
    c.model.depth_layers, c.model.pose_layers, c.model.feature_layers = 18, 18, 18
    c.train.feature_mode = "joint"
    c.train.batch_size = 2
    c.train.num_steps = 200
    c.train.lr = 2e-4
    c.train.warmup_steps = 20
    c.train.lr_decay_epochs = (1e9,)
    c.train.log_every = 20
    c.train.val_every = 100
    c.train.val_batches = 2
    c.train.checkpoint_every = 100
    c.train.image_every = 100000
    c.eval.batch_size = 5
    if variant == "tiny":  # every field that shapes a compiled program taken from synthetic.py:tiny
        take_tiny_programs(c)
        c.train.num_steps, c.train.val_batches = 4, 1
        c.train.log_every = c.train.val_every = c.train.checkpoint_every = 2
    return c
