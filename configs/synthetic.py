"""The built-in default: FeatDepth (MS) on the procedural synthetic street world.

Variants: ``configs/synthetic.py`` (the README's main job, about 10 minutes on a 2-core CPU),
``:tiny`` (tests: a few steps of a test-sized network), ``:full`` (3000 steps at 96x320: 61 minutes
with the evaluation on a 2-core CPU, 1.07 steps/s unloaded; docs/results.md).
"""

from fmdepth_jax.config_base import base_config


def get_config(variant: str | None = None):
    c = base_config()
    c.data.name = "synthetic"
    c.data.height, c.data.width = 64, 192
    c.data.pose_height, c.data.pose_width = 64, 192
    c.data.frame_ids = (0, -1, 1, "s")
    c.data.num_train = 4000
    c.data.num_val = 16
    c.data.num_test = 64
    c.model.depth_layers = 18
    c.model.pose_layers = 18
    c.model.feature_layers = 18
    # Half-width ResNet-18 encoders and narrow decoders: the whole run fits ~10 minutes on 2 cores.
    c.model.depth_kwargs = {"width": 32, "decoder_channels": 64}
    c.model.pose_kwargs = {"width": 32, "decoder_channels": 64}
    c.model.feature_kwargs = {"width": 32, "decoder_channels": (8, 16, 32, 64, 128)}
    c.train.feature_mode = "joint"
    c.train.batch_size = 4
    c.train.lr = 2e-4
    c.train.warmup_steps = 100
    c.train.num_steps = 600
    c.train.lr_decay_epochs = (1e9,)  # constant after warm-up (a fraction of one epoch here)
    c.train.log_every = 25
    c.train.val_every = 300
    c.train.checkpoint_every = 300
    c.train.image_every = 300
    c.eval.batch_size = 16
    c.eval.odometry_sequences = ("0",)  # a 100-frame drive through an unseen street
    variant = variant or ""
    if variant == "tiny":
        c.data.height, c.data.width = 64, 96
        c.data.pose_height, c.data.pose_width = 64, 96
        c.data.num_train, c.data.num_val, c.data.num_test = 64, 4, 8
        # A test-sized network: 8-wide ResNet with one block per stage, narrow decoders.
        c.model.depth_kwargs = {"width": 8, "stage_sizes": (1, 1, 1, 1), "decoder_channels": 16}
        c.model.pose_kwargs = {"width": 8, "stage_sizes": (1, 1, 1, 1), "decoder_channels": 16}
        c.model.feature_kwargs = {"width": 8, "stage_sizes": (1, 1, 1, 1),
                                  "decoder_channels": (4, 8, 8, 16, 16)}
        c.train.batch_size = 2
        c.train.num_steps = 30
        c.train.warmup_steps = 5
        c.train.log_every = 10
        c.train.val_every = 10
        c.train.val_batches = 1
        c.train.checkpoint_every = 10
        c.train.image_every = 1000
        c.train.async_checkpoints = False
        c.eval.batch_size = 4
        c.eval.odometry_sequences = ()
    elif variant == "full":
        c.data.height, c.data.width = 96, 320
        c.data.pose_height, c.data.pose_width = 96, 320
        c.data.num_train = 20000
        c.train.num_steps = 3000
        c.train.val_every = 1000
        c.train.checkpoint_every = 1000
        c.train.image_every = 1000
    elif variant:
        raise ValueError(f"unknown variant {variant!r} of configs/synthetic.py; use '', 'tiny' or 'full'")
    return c
