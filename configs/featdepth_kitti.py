"""FeatDepth on KITTI raw, the paper's settings (docs/method.md §6).

Variants:
  :ms (default)   monocular + stereo, frames (0, -1, 1, 's'), no auto-masking
  :m              monocular only, frames (0, -1, 1), auto-masking
  :odom           trained on KITTI odometry sequences 00-08 (splits/odom) for the odometry table, MS
                  on the greyscale cameras as the authors' cfg_odom_fm.py
  the paper's ablations (docs/method.md §10, MS):
  :ms_ph_smooth   photometric + first and second order smoothness, no feature-metric term
  :ms_ph_fm       photometric + feature-metric: the paper's row keeps the smoothness, so this is
                  the objective of :ms (the row reads 0.099 as :ms does)
  :ms_ph          photometric alone
FeatureNet is pre-trained with configs/autoencoder_kitti.py and frozen (pass its run folder as
--config.train.feature_init=runs/autoencoder); ``:joint`` suffixes (e.g. ``:ms_joint``) train it jointly.

    python train.py --config=configs/featdepth_kitti.py:ms --workdir=runs/featdepth_ms \\
        --config.data.root=KITTI_RAW --config.data.split_dir=SPLITS/eigen_zhou \\
        --config.train.feature_init=runs/autoencoder
"""

from fmdepth_jax.config_base import IMAGENET_RESNETS, base_config

TRAIN_SAMPLES = 39_810  # eigen_zhou train split
GPUS, BATCH_PER_GPU, EPOCHS = 8, 2, 40


def get_config(variant: str | None = None):
    variant = variant or "ms"
    joint = variant.endswith("_joint")
    if joint:
        variant = variant[: -len("_joint")]
    c = base_config()
    c.data.name = "kitti_raw"
    c.data.height, c.data.width = 320, 1024
    c.data.pose_height, c.data.pose_width = 192, 640
    c.data.train_split, c.data.val_split = "train_files.txt", "val_files.txt"
    c.data.test_split = "test_files.txt"  # point data.split_dir's test file at splits/eigen
    c.data.num_workers = 4
    c.model.depth_layers, c.model.feature_layers, c.model.pose_layers = 50, 50, 18
    c.train.batch_size = GPUS * BATCH_PER_GPU
    steps_per_epoch = TRAIN_SAMPLES // c.train.batch_size
    c.train.num_steps = EPOCHS * steps_per_epoch
    c.train.lr = 1e-4
    c.train.warmup_steps = 500
    c.train.lr_decay_epochs = (20, 30)
    c.train.log_every = 50
    c.train.image_every = 1000
    c.train.checkpoint_every = 2000
    c.train.val_every = 2000
    c.train.feature_mode = "joint" if joint else "frozen"
    # ImageNet starts (docs/data.md); the frozen FeatureNet comes from stage 1 (train.feature_init).
    c.init.depth_encoder = IMAGENET_RESNETS[c.model.depth_layers]
    c.init.pose_encoder = IMAGENET_RESNETS[c.model.pose_layers]
    if joint:
        c.init.feature_encoder = IMAGENET_RESNETS[c.model.feature_layers]
    c.eval.batch_size = 8

    stereo = variant != "m"
    c.data.frame_ids = (0, -1, 1, "s") if stereo else (0, -1, 1)
    if variant in ("ms", "m"):
        pass
    elif variant == "odom":
        # As the authors' config/cfg_odom_fm.py: MS on the greyscale cameras (image_0 / image_1), lr
        # halved at epochs 25 and 30, the scale fitted as their toolkit does (Umeyama). Their frame list
        # is [0, 1, -1, 's']: the same frames (the per-pixel minimum over sources ignores the order).
        c.data.name = "kitti_odom"
        c.data.cameras = "gray"
        c.train.lr_decay_epochs = (25, 30)
        c.eval.odometry_camera = "image_0"
        c.eval.odometry_alignment = "umeyama"
        c.data.train_split, c.data.val_split = "train_files.txt", "val_files.txt"
        c.data.test_split = "test_files_09.txt"
        # Odometry has no depth ground truth: evaluate the pose network on the devkit's sequences.
        c.eval.depth = False
        c.eval.odometry_sequences = ("09", "10")
        odom_samples = 36_671  # splits/odom train_files.txt
        c.train.num_steps = EPOCHS * (odom_samples // c.train.batch_size)
    elif variant == "ms_ph_smooth":
        c.loss.use_feature_metric = False
    elif variant == "ms_ph_fm":
        # The paper's "L_ph + L_fm" row is trained with the smoothness term (its ablation varies
        # only the smoothness orders and the feature-metric term); dropping it here would compare
        # against a model nobody reported.
        pass
    elif variant == "ms_ph":
        c.loss.use_feature_metric = False
        c.loss.smoothness = "none"
    else:
        raise ValueError(
            f"unknown variant {variant!r} of configs/featdepth_kitti.py; use ms, m, odom, "
            f"ms_ph_smooth, ms_ph_fm, ms_ph (optionally with a _joint suffix)"
        )
    return c
