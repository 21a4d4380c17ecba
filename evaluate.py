"""Evaluate a trained model: depth on the configured test split (plus trivial baselines), odometry.

    python evaluate.py --config=configs/synthetic.py --workdir=runs/synthetic
    python evaluate.py --config=configs/featdepth_kitti.py:ms --workdir=runs/ms --checkpoint=runs/ms/checkpoints
    python evaluate.py --config=configs/featdepth_kitti.py:ms --workdir=runs/authors \
        --checkpoint=<the authors' released .pth> --config.data.root=KITTI_RAW --config.data.split_dir=SPLITS/eigen
    python evaluate.py --config=configs/synthetic.py --workdir=runs/synthetic --config.eval.refine_steps=20
    python evaluate.py --config=configs/featdepth_kitti.py:odom --workdir=runs/odom \
        --config.eval.odometry_root=<odometry dataset folder> --config.eval.odometry_poses=<poses folder>

Prints tables in the layout of SPEC §7 and writes results.json and pictures (depth_examples.png,
odometry/<sequence>_trajectory.png) into the workdir. ``eval.refine_steps`` > 0 adds rows for the
model after online refinement (SPEC §5); ``eval.odometry_sequences`` names the odometry sequences.
"""

from fmdepth_jax.runtime import hugepages

if __name__ == "__main__":
    hugepages.reexec_with_huge_pages()  # first, before the heavy imports: fmdepth_jax/runtime/hugepages.py

from absl import app, flags, logging
from ml_collections import config_flags

from fmdepth_jax import config_base
from fmdepth_jax.runtime import cli, files

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config file[:variant].", lock_config=True
)
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run folder (checkpoints are read from it; results.json is written into it)."
)
_CHECKPOINT = flags.DEFINE_string(
    "checkpoint",
    None,
    "Weights to evaluate instead of <workdir>'s latest "
    "checkpoint: a run, checkpoint or step folder, a converted .msgpack, or "
    "the authors' / Monodepth2's PyTorch weights (fmdepth_jax.weights).",
)
_BASELINES = flags.DEFINE_bool(
    "baselines", True, "Also print the constant-map and layout-prior rows."
)
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.WARNING)
    config_base.check(_CONFIG.value)  # before jax is imported: a wrong number fails at once
    files.check_run_folder(_WORKDIR.value, "--workdir")
    from fmdepth_jax.evaluation import run as eval_run

    eval_run.evaluate_checkpoint(
        _CONFIG.value, _WORKDIR.value, checkpoint=_CHECKPOINT.value, baselines=_BASELINES.value
    )


if __name__ == "__main__":
    cli.run(main)  # user errors as one line (fmdepth_jax.runtime.cli)
