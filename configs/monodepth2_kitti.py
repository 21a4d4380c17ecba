"""The Monodepth2 baseline (Godard et al., ICCV 2019) on KITTI raw, for comparison with FeatDepth.

ResNet-18 encoders, the Monodepth2 U-Net decoder (disparity at H..H/8), first-order edge-aware
smoothness on mean-normalised disparity, auto-masking, per-pixel minimum reprojection, plain L1 +
SSIM photometric error, no feature-metric term; 192x640, batch 12, lr 1e-4 for 20 epochs, x0.1 at 15.
Variants: :m (default), :ms.
"""

from fmdepth_jax.config_base import IMAGENET_RESNETS, base_config

TRAIN_SAMPLES = 39_810


def get_config(variant: str | None = None):
    variant = variant or "m"
    if variant not in ("m", "ms"):
        raise ValueError(f"unknown variant {variant!r} of configs/monodepth2_kitti.py; use m or ms")
    c = base_config()
    c.data.name = "kitti_raw"
    c.data.height, c.data.width = 192, 640
    c.data.pose_height, c.data.pose_width = 192, 640
    c.data.frame_ids = (0, -1, 1, "s") if variant == "ms" else (0, -1, 1)
    c.data.num_workers = 4
    c.model.depth_layers, c.model.pose_layers = 18, 18
    c.model.depth_decoder = "monodepth2"
    c.init.depth_encoder = IMAGENET_RESNETS[18]  # ImageNet starts (docs/data.md)
    c.init.pose_encoder = IMAGENET_RESNETS[18]
    c.loss.automask = True  # Monodepth2 auto-masks in M and MS
    c.loss.smoothness = "monodepth2"
    c.loss.smooth_orders = (1,)
    c.loss.smooth_weight = 1e-3
    c.loss.use_feature_metric = False
    c.loss.use_robust_l1 = False
    c.train.feature_mode = "frozen"  # FeatureNet unused (no feature-metric term)
    c.train.batch_size = 12
    c.train.num_steps = 20 * (TRAIN_SAMPLES // c.train.batch_size)
    c.train.lr = 1e-4
    c.train.warmup_steps = 0
    c.train.lr_decay_epochs = (15,)
    c.train.lr_decay_factor = 0.1
    c.train.log_every = 50
    c.train.checkpoint_every = 2000
    c.train.val_every = 2000
    return c
