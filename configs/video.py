"""FeatDepth on your own footage: a video, a folder of frames, or a folder of such sequences.

Variants:
  :m (default)  monocular, frames (0, -1, 1), auto-masking, 192x640, ResNet-18 DepthNet and
                PoseNet from ImageNet, FeatureNet (ResNet-18) trained jointly with its own
                regularisers (one stage: own footage has no pre-trained FeatureNet)
  :ms           monocular + stereo, frames (0, -1, 1, 's'): needs data.stereo_root (the right
                camera's frames, same layout and names) and data.stereo_baseline (metres); depth is
                then metric (baseline / 0.015 x predicted)
  :tiny         tests: 64x96, test-sized networks, random starts, a few steps
The ImageNet files are those of docs/data.md (``pretrained/``); without them pass
``--config.init.depth_encoder= --config.init.pose_encoder= --config.init.feature_encoder=`` to start
from random weights (expect much worse depth). Sizes are any multiples of 32 (at least 64); the
frames' aspect ratio is kept (data.fit="crop": resize to cover, centre-crop) and the intrinsics follow.

    python train.py --config=configs/video.py --config.data.root=drive.mp4 \\
        --config.data.intrinsics=718.9,718.9,607.2,185.2 --workdir=runs/my_video
    python evaluate.py --config=configs/video.py --config.data.root=drive.mp4 \\
        --config.data.intrinsics=718.9,718.9,607.2,185.2 --checkpoint=runs/my_video --workdir=runs/my_video_eval
    python predict.py --checkpoint=runs/my_video drive.mp4 --out=runs/my_video_depth

The start-up report lists the sequences, usable targets, resolution, intrinsics and what was dropped
(unreadable frames, frames of another size, static targets, sequences shorter than the window).
"""

from fmdepth_jax.config_base import IMAGENET_RESNETS, base_config


def get_config(variant: str | None = None):
    variant = variant or "m"
    c = base_config()
    c.data.name = "video"
    c.data.intrinsics = ""  # intrinsics.txt / calib.txt beside the frames, else data.fov_deg
    c.data.height, c.data.width = 192, 640
    c.data.pose_height, c.data.pose_width = 192, 640
    c.data.frame_ids = (0, -1, 1)
    c.data.num_workers = 2
    c.model.depth_layers, c.model.pose_layers, c.model.feature_layers = 18, 18, 18
    c.model.depth_decoder = "featdepth"
    c.train.feature_mode = "joint"
    c.train.batch_size = 4
    c.train.num_steps = 20_000
    c.train.lr = 1e-4
    c.train.warmup_steps = 500
    c.train.lr_decay_epochs = (1e9,)  # a step schedule by epoch does not fit footage of any length
    c.train.log_every = 50
    c.train.image_every = 500
    c.train.checkpoint_every = 1000
    c.train.val_every = 1000
    c.train.val_batches = 8
    c.init.depth_encoder = IMAGENET_RESNETS[18]
    c.init.pose_encoder = IMAGENET_RESNETS[18]
    c.init.feature_encoder = IMAGENET_RESNETS[18]
    c.eval.batch_size = 8
    if variant == "m":
        pass
    elif variant == "ms":
        c.data.frame_ids = (0, -1, 1, "s")
    elif variant == "tiny":
        c.data.height, c.data.width = 64, 96
        c.data.pose_height, c.data.pose_width = 64, 96
        c.data.num_workers = 0
        c.model.depth_kwargs = {"width": 8, "stage_sizes": (1, 1, 1, 1), "decoder_channels": 16}
        c.model.pose_kwargs = {"width": 8, "stage_sizes": (1, 1, 1, 1), "decoder_channels": 16}
        c.model.feature_kwargs = {
            "width": 8,
            "stage_sizes": (1, 1, 1, 1),
            "decoder_channels": (4, 8, 8, 16, 16),
        }
        c.init.depth_encoder = c.init.pose_encoder = c.init.feature_encoder = ""
        c.train.batch_size = 2
        c.train.num_steps = 4
        c.train.lr = 2e-4
        c.train.warmup_steps = 1
        c.train.log_every = 2
        c.train.val_every = 4
        c.train.val_batches = 1
        c.train.checkpoint_every = 4
        c.train.image_every = 1000
        c.train.async_checkpoints = False
        c.eval.batch_size = 2
    else:
        raise ValueError(f"unknown variant {variant!r} of configs/video.py; use m, ms or tiny")
    return c
