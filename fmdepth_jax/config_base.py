"""The full set of run-config fields with their defaults; experiment files in configs/ start here.

Every field a run reads exists here, so `--config.a.b=value` on a field that does not exist fails
loudly (the config is locked by the entry points).
"""

from __future__ import annotations

import importlib.util
import math
import os
import pathlib

import ml_collections
import numpy as np

from fmdepth_jax.runtime import errors

#: The normalised KITTI intrinsics of the authors' and Monodepth2's code (``data.intrinsics="fixed"``):
#: row 0 is multiplied by the image width, row 1 by its height. They average the calibration dates;
#: the true 2011_09_26 values are 0.581 / 1.924 / 0.491 / 0.461.
KITTI_NORMALIZED_K = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]], np.float32)
#: The nominal baseline of the training stereo transform: a stereo-trained model's depth is in units
#: of it, so metric depth = (true baseline / NOMINAL_STEREO_BASELINE) x predicted depth.
NOMINAL_STEREO_BASELINE = 0.015
#: torchvision's ImageNet ResNet files (IMAGENET1K_V1, as the authors' torchvision `pretrained=True`), by
#: depth, where the KITTI configs look for them (relative to the working directory; docs/data.md).
IMAGENET_RESNETS = {18: "pretrained/resnet18-f37072fd.pth", 50: "pretrained/resnet50-0676ba61.pth"}


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.distributed = (
        False  # True: jax.distributed.initialize() (also auto-detected from cluster env vars)
    )
    c.num_devices = 0  # 0: every device of every process; N: the first N (single-process runs)
    # Weights to start from (any form of fmdepth_jax.weights: a run folder, an orbax checkpoint, a
    # converted .msgpack or an original PyTorch file): every network that init_from holds.
    c.init_from = ""
    # ImageNet starts (docs/method.md §6): a torchvision ResNet file (.pth / .safetensors / .npz,
    # fc.* dropped) per encoder; the pose encoder's conv1 is tiled over its two frames and halved. Empty: random.
    c.init = i = ml_collections.ConfigDict()
    i.depth_encoder = ""
    i.pose_encoder = ""
    i.feature_encoder = ""

    c.data = d = ml_collections.ConfigDict()
    d.name = "synthetic"  # synthetic | kitti_raw | kitti_odom
    d.root = ""  # KITTI data root (raw: the folder holding the date folders; odometry: the one with sequences/)
    d.split_dir = ""  # folder with train_files.txt / val_files.txt / test_files.txt
    d.train_split = "train_files.txt"
    d.val_split = "val_files.txt"
    d.test_split = "test_files.txt"
    # Split lines given inline (tuples of "date/drive frame side" strings) instead of split files.
    d.train_lines = ()
    d.val_lines = ()
    d.test_lines = ()
    d.image_ext = "auto"
    d.height = 192
    d.width = 640
    d.pose_height = 192
    d.pose_width = 640
    d.frame_ids = (0, -1, 1, "s")
    d.num_train = 2000  # synthetic only: number of training samples (world seeds x frames)
    d.num_val = 32
    d.num_test = 64
    d.num_workers = 0
    d.augment = True
    d.skip_unreadable = False
    # KITTI intrinsics: "fixed" (the authors' and Monodepth2's fx/W 0.58, fy/H 1.92, cx = cy = 0.5 for
    # every image; docs/method.md §2.1) or "calibrated" (each date's K from its calibration files).
    d.intrinsics = "fixed"
    d.cameras = "auto"  # kitti_odom: "gray" (image_0/1, the authors'), "color" (image_2/3), auto: colour if present
    # Own footage (data.name="video", configs/video.py, fmdepth_jax/data/video/). data.intrinsics
    # there is "" (an intrinsics.txt / calib.txt beside the frames, else data.fov_deg), "fx,fy,cx,cy"
    # or a file.
    d.frame_stride = 1  # neighbours frame_ids x stride frames apart (a 60 fps clip: 3-6)
    d.val_fraction = 0.1  # the last part of each sequence held out for validation and evaluation
    d.val_sequences = ()  # or whole sequences (names as the start-up report prints them)
    d.fov_deg = 0.0  # horizontal field of view when no intrinsics are known (a guess)
    d.crop = (0, 0, 0, 0)  # pixels cut off the original frames: top, bottom, left, right
    d.fit = "crop"  # crop (resize to cover, centre-crop) | pad (fit inside, black bars) | stretch
    d.static_threshold = (
        0.01  # targets whose frames differ less than this (mean |grey|) are dropped
    )
    d.stereo_root = ""  # the right camera's frames (same layout and names), for 's' in frame_ids
    d.stereo_baseline = (
        0.0  # metres between the cameras: metric depth = baseline / 0.015 x predicted
    )
    d.cache_dir = ""  # where decoded frames are kept ("": $FMDEPTH_CACHE or ~/.cache/fmdepth_jax)

    c.model = m = ml_collections.ConfigDict()
    m.depth_layers = 50
    m.pose_layers = 18
    m.feature_layers = 50
    m.depth_decoder = "featdepth"  # featdepth | monodepth2
    m.dtype = "float32"  # float32 | bfloat16 (compute dtype of DepthNet; params stay float32)
    # PoseNet in training: "stacked" runs every frame pair in one call (BatchNorm statistics over
    # all pairs of the batch, one compiled pass); "separate" runs one call per pair as the authors
    # do (statistics of each pair's batch, running statistics updated once per pair).
    m.pose_pairs = "stacked"
    m.depth_kwargs = ml_collections.ConfigDict()
    m.pose_kwargs = ml_collections.ConfigDict()
    m.feature_kwargs = ml_collections.ConfigDict()

    c.loss = l = ml_collections.ConfigDict()
    l.automask = ml_collections.config_dict.placeholder(
        bool
    )  # None: on for M, off for MS (docs/method.md §4.2)
    l.smoothness = "featdepth"  # featdepth | monodepth2 | none
    l.smooth_orders = (1, 2)
    l.smooth_weight = 1e-3
    l.use_photometric = True
    l.use_feature_metric = True
    l.fm_weight = 1e-3
    l.use_robust_l1 = True
    l.ssim_weight = 0.85
    l.dis_weight = 1e-3  # alpha of L_dis (FeatureNet)
    l.cvt_weight = 1e-3  # beta of L_cvt (FeatureNet)
    # Joint mode only: let the feature-metric term's gradient reach FeatureNet, as the authors'
    # mono_fm_joint does. Off by default: that gradient rewards flat features (a constant phi makes
    # L_fm zero), the opposite of what L_dis asks.
    l.fm_trains_featurenet = False

    c.train = t = ml_collections.ConfigDict()
    t.num_steps = 1000
    t.batch_size = 2  # global: per-device batch x devices
    t.lr = 1e-4
    t.warmup_steps = 500
    t.lr_decay_epochs = (20, 30)
    t.lr_decay_factor = 0.5
    t.grad_clip = 35.0
    t.feature_mode = (
        "frozen"  # frozen (pre-trained, BN frozen too) | joint | autoencoder (pre-training)
    )
    t.feature_init = (
        ""  # pre-trained FeatureNet (stage 1's run folder, or any fmdepth_jax.weights form)
    )
    t.log_every = 10
    t.image_every = 200
    t.checkpoint_every = 500
    t.val_every = 500
    t.val_batches = 4
    t.keep_checkpoints = 3
    t.keep_best = 1
    t.max_consecutive_nonfinite = 20
    t.async_checkpoints = True
    # Resuming a workdir whose config.json differs in fields that shape the run (networks, data,
    # losses, optimiser) stops with the differing fields named; True resumes with the new values
    # (config.json is replaced, the old one kept as config.before_step_<N>.json).
    t.allow_config_change = False

    c.eval = e = ml_collections.ConfigDict()
    e.at_end = True  # train.py evaluates the final model on the test split
    e.batch_size = 8
    e.stereo_scale = 36.0  # KITTI's 0.54 m over NOMINAL_STEREO_BASELINE: metric = 36 x predicted
    e.median_scaling = True
    # KITTI test depth: "velodyne" (the Eigen protocol of the paper: the raw scan projected as in
    # docs/method.md §8.1, or a projection of it in proj_depth/velodyne) or "improved" (the depth
    # benchmark's proj_depth/groundtruth maps, with the 652-frame eigen_benchmark split). Never one for the other.
    e.ground_truth = "velodyne"
    # Also the flip-averaged prediction (Monodepth2's --post_process) as rows of their own.
    e.post_process = False
    e.depth = (
        True  # depth metrics on the test split (False for splits without depth, e.g. odometry)
    )
    # Online refinement (docs/method.md §7): Adam steps per test sample; 0 = off, the paper 20.
    e.refine_steps = 0
    e.refine_lr = 1e-4
    e.refine_chunk = 8  # samples refined per compiled call (parameter copies held at once)
    # "sample" (the paper's text: each test sample alone, eval.refine_steps steps) or "split" (the
    # authors' code: the model keeps training on the whole test split for eval.refine_epochs
    # epochs, augmentation and train-mode BatchNorm on, Adam resumed, lr restarted and halved half way).
    e.refine_mode = "sample"
    e.refine_epochs = 20
    # Odometry (docs/method.md §8.2): KITTI sequence names ("09", "10") or synthetic drives ("0").
    # KITTI raw: PoseNet's 5-frame ATE on the test split's window of each drive against its OXTS
    # trajectory, beside a constant-velocity baseline (evaluation.drive_poses).
    e.drive_poses = False
    e.odometry_sequences = ()
    e.odometry_root = ""  # folder with sequences/NN/ (or NN/) image folders; default data.root
    e.odometry_poses = ""  # folder with the devkit's NN.txt poses; default <root>/poses
    e.odometry_camera = "auto"  # image_2 (colour), image_0 (grey); auto: image_2 when present
    e.odometry_frames = 0  # first N frames only (synthetic: drive length; 0 = 100)
    e.odometry_lengths = ()  # segment lengths in m; () = KITTI's 100..800 (synthetic: 10..80)
    # The one global scale of a trajectory: "least_squares" about the first camera, or "umeyama"
    # (the best similarity transform's scale, as the authors' toolkit; evaluation.align_scale).
    e.odometry_alignment = "least_squares"
    # Own footage: a folder of ground-truth depth maps of the held-out frames (<sequence>/<frame>.npy
    # in metres, or 16-bit png of metres x 256); without it evaluation reports the self-supervised loss.
    e.gt_root = ""
    return c


# ----------------------------------------------------------------------------------------------
# Rules of the numbers (checked where a run starts: training.train, evaluation.run)
# ----------------------------------------------------------------------------------------------
_AT_LEAST_ONE = (
    "train.num_steps",
    "train.batch_size",
    "train.log_every",
    "train.image_every",
    "train.checkpoint_every",
    "train.val_every",
    "train.keep_checkpoints",
    "train.max_consecutive_nonfinite",
    "eval.batch_size",
    "eval.refine_chunk",
)
_AT_LEAST_ZERO = (
    "seed",
    "num_devices",
    "train.warmup_steps",
    "train.val_batches",
    "train.keep_best",
    "data.num_workers",
    "eval.refine_steps",
    "eval.refine_epochs",
    "eval.odometry_frames",
)
_POSITIVE = ("train.lr", "train.grad_clip", "eval.stereo_scale", "eval.refine_lr")
_NON_NEGATIVE = ("loss.smooth_weight", "loss.fm_weight", "loss.dis_weight", "loss.cvt_weight")
_NETWORK_SIZES = ("data.height", "data.width", "data.pose_height", "data.pose_width")


def _get(config: ml_collections.ConfigDict, dotted: str):
    node = config
    for part in dotted.split("."):
        node = node[part]
    return node


def _non_finite_fields(node, prefix: str = "") -> list[str]:
    """``"field=value: must be a finite number"`` for every NaN or infinity anywhere in a config,
    in tuples and network kwargs too: no field of a run means anything with one."""
    if isinstance(node, (ml_collections.ConfigDict, dict)):
        return [p for key in node.keys() for p in _non_finite_fields(node[key], f"{prefix}{key}.")]
    if isinstance(node, (tuple, list)):
        if any(isinstance(v, float) and not math.isfinite(v) for v in node):
            return [f"{prefix[:-1]}={tuple(node)!r}: must hold finite numbers"]
        return [p for i, v in enumerate(node) for p in _non_finite_fields(v, f"{prefix}{i}.")]
    if isinstance(node, float) and not math.isfinite(node):
        return [f"{prefix[:-1]}={node!r}: must be a finite number"]
    return []


def config_problems(config: ml_collections.ConfigDict) -> list[str]:
    """Every rule that a config's numbers break, as ``"field=value: rule"`` strings (empty: fine)."""
    problems = []

    def number(field):
        value = _get(config, field)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{field}={value!r}: must be a number")
            return None
        return value

    def integer(field, lowest):
        value = number(field)
        if value is None:
            return
        if not math.isfinite(value) or value != int(value):
            problems.append(f"{field}={value!r}: must be a whole number")
        elif value < lowest:
            problems.append(f"{field}={value!r}: must be at least {lowest}")

    for field in _AT_LEAST_ONE:
        integer(field, 1)
    for field in _AT_LEAST_ZERO:
        integer(field, 0)
    for field in _POSITIVE + _NON_NEGATIVE:
        value = number(field)
        if value is None:
            continue
        if not math.isfinite(value):
            problems.append(f"{field}={value!r}: must be a finite number")
        elif field in _POSITIVE and value <= 0:
            problems.append(f"{field}={value!r}: must be greater than 0")
        elif value < 0:
            problems.append(f"{field}={value!r}: must be 0 (term off) or more")
    value = number("loss.ssim_weight")
    if value is not None and not 0 <= value <= 1:
        problems.append(
            f"loss.ssim_weight={value!r}: must lie in [0, 1] (the SSIM share of the photometric error)"
        )
    value = number("train.lr_decay_factor")
    if value is not None and not 0 < value <= 1:
        problems.append(f"train.lr_decay_factor={value!r}: must lie in (0, 1]")
    epochs = tuple(config.train.lr_decay_epochs)
    if any(
        isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) or e < 0
        for e in epochs
    ):
        problems.append(f"train.lr_decay_epochs={epochs!r}: must be epochs >= 0")
    for field in _NETWORK_SIZES:
        value = number(field)
        if value is not None and (
            not math.isfinite(value) or value != int(value) or value < 64 or int(value) % 32
        ):
            problems.append(f"{field}={value!r}: the networks take multiples of 32, at least 64")
    video = config.data.name == "video"
    if video:
        problems.extend(_video_problems(config, number, integer))
    for field, allowed in (
        (
            ("data.fit", ("crop", "pad", "stretch"))
            if video
            else ("data.intrinsics", ("fixed", "calibrated"))
        ),
        ("data.cameras", ("auto", "color", "gray")),
        ("eval.ground_truth", ("velodyne", "improved")),
        ("eval.odometry_alignment", ("least_squares", "umeyama")),
        ("eval.refine_mode", ("sample", "split")),
        ("model.pose_pairs", ("stacked", "separate")),
    ):
        if _get(config, field) not in allowed:
            problems.append(f"{field}={_get(config, field)!r}: must be one of {', '.join(allowed)}")
    if config.loss.get("fm_trains_featurenet") and config.train.feature_mode != "joint":
        problems.append(
            f"loss.fm_trains_featurenet=True: only train.feature_mode='joint' trains FeatureNet "
            f"alongside the feature-metric term (this config has {config.train.feature_mode!r})"
        )
    if config.data.name == "synthetic":
        for field in ("data.num_train", "data.num_test"):
            integer(field, 1)
        integer("data.num_val", 0)
    named = {problem.split("=", 1)[0] for problem in problems}
    problems.extend(p for p in _non_finite_fields(config) if p.split("=", 1)[0] not in named)
    return problems


def _video_problems(config: ml_collections.ConfigDict, number, integer) -> list[str]:
    """The rules of the own-footage fields (``data.name="video"``); ``number`` and ``integer`` are
    ``config_problems``' checks (they record their own problems and return the value or None)."""
    d, problems = config.data, []

    def within(field, ok, rule):
        value = number(field)
        if value is not None and not ok(value):
            problems.append(f"{field}={value!r}: {rule}")

    integer("data.frame_stride", 1)
    within("data.val_fraction", lambda v: 0 <= v < 1, "must lie in [0, 1)")
    within(
        "data.fov_deg",
        lambda v: v == 0 or 0 < v < 180,
        "must be 0 (unused) or a horizontal field of view in (0, 180)",
    )
    within(
        "data.static_threshold", lambda v: 0 <= v < 1, "must lie in [0, 1) (0 keeps static frames)"
    )
    crop = tuple(d.crop)
    if len(crop) != 4 or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in crop):
        problems.append(
            f"data.crop={crop!r}: must be 4 whole numbers >= 0 (top, bottom, left, right)"
        )
    if "s" in tuple(d.frame_ids):
        if not d.stereo_root:
            problems.append(
                "data.frame_ids has 's': set data.stereo_root to the right camera's frames"
            )
        within(
            "data.stereo_baseline",
            lambda v: v > 0 and v != float("inf"),
            "stereo needs the cameras' distance in metres (> 0)",
        )
    try:
        parse_intrinsics_setting(d.intrinsics)
    except errors.ConfigError as error:
        problems.append(str(error))
    return problems


def parse_intrinsics_setting(text: str) -> tuple[float, float, float, float] | pathlib.Path | None:
    """``data.intrinsics`` of a video config: "" (none), "fx,fy,cx,cy", or a file path."""
    text = str(text).strip()
    if not text:
        return None
    try:
        values = tuple(float(p) for p in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) == 4:
        if not all(math.isfinite(v) for v in values):
            raise errors.ConfigError(
                f"data.intrinsics={text!r}: fx, fy, cx and cy must be finite numbers"
            )
        if values[0] <= 0 or values[1] <= 0:
            raise errors.ConfigError(f"data.intrinsics={text!r}: fx and fy must be positive")
        return values
    path = pathlib.Path(text)
    if path.is_file():
        return path
    raise errors.ConfigError(
        f"data.intrinsics={text!r}: expected 'fx,fy,cx,cy' (pixels of the original frames, "
        f"or normalised by their width and height when all are below 4) or the path of "
        f"an intrinsics file"
    )


def stereo_scale(config: ml_collections.ConfigDict) -> float:
    """Metres per unit of predicted depth of a stereo-trained model: the training stereo pair is
    placed 0.015 apart (docs/method.md §2.5), so own footage with a ``data.stereo_baseline`` of b
    metres gives b / 0.015; KITTI's is ``eval.stereo_scale`` (36)."""
    baseline = float(config.data.get("stereo_baseline", 0.0) or 0.0)
    if config.data.name == "video" and baseline > 0:
        return baseline / NOMINAL_STEREO_BASELINE
    return float(config.eval.stereo_scale)


def check(config: ml_collections.ConfigDict) -> None:
    """Raises ``errors.ConfigError`` naming every field whose value breaks its rule."""
    problems = config_problems(config)
    if problems:
        raise errors.ConfigError("config: " + "; ".join(problems))


def load_config(spec: str | os.PathLike) -> ml_collections.ConfigDict:
    """The config of ``"path/to/file.py[:variant]"`` (what ``--config=`` takes), for scripts and tests.

    A relative path that does not exist from the working directory is looked up from the
    repository root (the folder above this package), so ``load_config("configs/synthetic.py:tiny")``
    works from anywhere in an editable checkout.
    """
    path, _, variant = str(spec).partition(":")
    file = pathlib.Path(path)
    if not file.is_absolute() and not file.exists():
        file = pathlib.Path(__file__).resolve().parents[1] / file
    if not file.is_file():
        raise FileNotFoundError(
            f"config file {path!r} not found (from {os.getcwd()} or the repository root)"
        )
    module_spec = importlib.util.spec_from_file_location(f"fmdepth_config_{file.stem}", file)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"config file {file} defines no get_config(variant)")
    return module.get_config(variant or None)


def take_tiny_programs(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """``config`` with every field that shapes a compiled program (networks, input sizes, batch,
    optimiser schedule, save mode) taken from ``configs/synthetic.py:tiny``: test variants of other
    configs then compile (or load from the cache) the same programs as the smoke run."""
    tiny = load_config("configs/synthetic.py:tiny")
    config.model = tiny.model
    for field in ("height", "width", "pose_height", "pose_width"):
        config.data[field] = tiny.data[field]
    for field in ("batch_size", "lr", "warmup_steps", "lr_decay_epochs", "async_checkpoints"):
        config.train[field] = tiny.train[field]
    config.eval.batch_size = tiny.eval.batch_size
    return config
