"""FeatureNet (auto-encoder) pre-training on KITTI raw (docs/method.md §5, §6): 256x800, batch
5 x 8 GPUs, 30 epochs halved at 10 and 20; L_rec + L_dis + L_cvt.

Variants (the paper's FeatureNet loss ablation, docs/method.md §10): :all (default), :rec,
:rec_dis, :rec_cvt.

    python train.py --config=configs/autoencoder_kitti.py --workdir=runs/autoencoder \\
        --config.data.root=KITTI_RAW --config.data.split_dir=SPLITS/eigen_zhou
"""

from fmdepth_jax.config_base import IMAGENET_RESNETS, base_config

TRAIN_SAMPLES = 39_810


def get_config(variant: str | None = None):
    variant = variant or "all"
    c = base_config()
    c.data.name = "kitti_raw"
    c.data.height, c.data.width = 256, 800
    c.data.pose_height, c.data.pose_width = 256, 800
    c.data.frame_ids = (0,)  # single view: the target frame only
    c.data.num_workers = 4
    c.model.feature_layers = 50
    c.train.feature_mode = "autoencoder"
    c.init.feature_encoder = IMAGENET_RESNETS[c.model.feature_layers]  # docs/data.md
    c.train.batch_size = 5 * 8
    c.train.num_steps = 30 * (TRAIN_SAMPLES // c.train.batch_size)
    c.train.lr = 1e-4
    c.train.warmup_steps = 500
    c.train.lr_decay_epochs = (10, 20)
    c.train.log_every = 50
    c.train.checkpoint_every = 2000
    c.train.val_every = 2000
    c.eval.at_end = False  # no depth to evaluate: the result is the FeatureNet in the run folder
    weights = {
        "all": (1e-3, 1e-3),
        "rec": (0.0, 0.0),
        "rec_dis": (1e-3, 0.0),
        "rec_cvt": (0.0, 1e-3),
    }
    if variant not in weights:
        raise ValueError(
            f"unknown variant {variant!r} of configs/autoencoder_kitti.py; use {sorted(weights)}"
        )
    c.loss.dis_weight, c.loss.cvt_weight = weights[variant]
    return c
