"""The built-in default: FeatDepth (MS) on the procedural synthetic street world.

Variants: ``configs/synthetic.py`` (the README's main job: about 8 minutes on a 2-core CPU),
``:tiny`` (tests: a few steps of a test-sized network), ``:full`` (3000 steps at 96x320 with the
authors' decoder dropout). docs/results.md has what each gives.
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
    # DepthNet: a half-width ResNet-18 encoder and a narrow decoder. No dropout in its decoder: the
    # authors' 0.5 on f3 and f4 regularises a run that sees each sample about once and ends
    # under-fitted (docs/fidelity.md row 24).
    c.model.depth_kwargs = {"width": 32, "decoder_channels": 64, "dropout_rate": 0.0}
    # PoseNet and FeatureNet at quarter width: 1000 steps cost 690 s of CPU instead of 1,007 s at
    # width 32, which pays for the 1500 steps.
    c.model.pose_kwargs = {"width": 16, "decoder_channels": 32}
    c.model.feature_kwargs = {"width": 16, "decoder_channels": (4, 8, 16, 32, 64)}
    c.train.feature_mode = "joint"
    c.train.batch_size = 4
    # A high lr, halved at 60 % and 85 % of the run (in epochs of the 4000 training samples: 1500
    # steps of 4 are 1.5 epochs).
    c.train.lr = 1e-3
    c.train.warmup_steps = 100
    c.train.num_steps = 1500
    c.train.lr_decay_epochs = (0.9, 1.275)  # steps 900 and 1275: 60 % and 85 % of the run
    c.train.log_every = 25
    # No validation or pictures during the run (their compiles and passes would take about 50 s);
    # the evaluation at the end scores the test world and writes the depth pictures. TensorBoard
    # gets one picture, of the last step (one compile of the depth network).
    c.train.val_batches = 0
    c.train.val_every = 1000
    c.train.checkpoint_every = 500
    c.train.image_every = 1500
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
        c.model.feature_kwargs = {
            "width": 8,
            "stage_sizes": (1, 1, 1, 1),
            "decoder_channels": (4, 8, 8, 16, 16),
        }
        c.train.batch_size = 2
        c.train.num_steps = 30
        c.train.lr = 2e-4
        c.train.lr_decay_epochs = (1e9,)
        c.train.warmup_steps = 5
        c.train.log_every = 10
        c.train.val_every = 10
        c.train.val_batches = 1
        c.train.checkpoint_every = 10
        c.train.image_every = 30  # one TensorBoard picture, of the last step
        c.train.async_checkpoints = False
        c.eval.batch_size = 4
        c.eval.odometry_sequences = ()
    elif variant == "full":
        c.data.height, c.data.width = 96, 320
        c.data.pose_height, c.data.pose_width = 96, 320
        c.data.num_train = 20000
        c.train.num_steps = 3000
        c.train.lr = 2e-4  # the recipe of the measured :full run (docs/results.md)
        c.train.lr_decay_epochs = (1e9,)
        # The networks of the measured run: the authors' decoder dropout, PoseNet and FeatureNet at width 32.
        c.model.depth_kwargs = {**c.model.depth_kwargs, "dropout_rate": 0.5}
        c.model.pose_kwargs = {"width": 32, "decoder_channels": 64}
        c.model.feature_kwargs = {"width": 32, "decoder_channels": (8, 16, 32, 64, 128)}
        c.train.val_batches = 4
        c.train.val_every = 1000
        c.train.checkpoint_every = 1000
        c.train.image_every = 1000
    elif variant:
        raise ValueError(
            f"unknown variant {variant!r} of configs/synthetic.py; use '', 'tiny' or 'full'"
        )
    return c
