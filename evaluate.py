"""Evaluate a trained model: depth on the configured test split (plus trivial baselines), odometry.

    python evaluate.py --workdir=runs/synthetic      # the config: runs/synthetic/config.json
    python evaluate.py --config=configs/featdepth_kitti.py:ms --workdir=runs/ms --checkpoint=runs/ms/checkpoints
    python evaluate.py --config=configs/featdepth_kitti.py:ms --workdir=runs/authors \
        --checkpoint=<the authors' released .pth> --config.data.root=KITTI_RAW --config.data.split_dir=SPLITS/eigen
    python evaluate.py --config=configs/synthetic.py --workdir=runs/synthetic --config.eval.refine_steps=20
    python evaluate.py --config=configs/featdepth_kitti.py:odom --workdir=runs/odom \
        --config.eval.odometry_root=<odometry dataset folder> --config.eval.odometry_poses=<poses folder>

Prints tables laid out as the paper's (docs/method.md §10) and writes results.json and pictures
(depth_examples.png, odometry/<sequence>_trajectory.png) into the workdir. ``eval.refine_steps`` > 0
adds rows for the model after online refinement (docs/method.md §7); ``eval.odometry_sequences``
names the odometry sequences.
"""

from fmdepth_jax.runtime import hugepages

if __name__ == "__main__":
    hugepages.reexec_with_huge_pages()  # first, before the heavy imports: fmdepth_jax/runtime/hugepages.py

from absl import flags, logging

from fmdepth_jax import config_base
from fmdepth_jax.runtime import cli, files

_CONFIG, _CHECKPOINT = cli.define_model_flags()
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run folder (required): its latest checkpoint is scored, results.json written."
)
flags.FLAGS["checkpoint"].help = (
    "Weights to score instead of the --workdir's latest checkpoint: a run, checkpoints/ or step "
    "folder, a converted .msgpack, or PyTorch weights (fmdepth_jax.weights)."
)
_BASELINES = flags.DEFINE_bool(
    "baselines", True, "Also print the constant-map and layout-prior rows."
)


def main(argv):
    cli.no_arguments(argv)
    logging.set_verbosity(logging.WARNING)
    files.check_run_folder(_WORKDIR.value, "--workdir")
    config = cli.config_or_saved(_CONFIG.value, _CHECKPOINT.value, _WORKDIR.value)
    config_base.check(config)  # before jax is imported: a wrong number fails at once
    from fmdepth_jax.evaluation import run as eval_run  # imported after the checks: it loads jax

    with cli.naming_the_trained_config(_CONFIG.value, _CHECKPOINT.value or _WORKDIR.value):
        eval_run.evaluate_checkpoint(
            config, _WORKDIR.value, checkpoint=_CHECKPOINT.value, baselines=_BASELINES.value
        )


if __name__ == "__main__":
    cli.run(main, required=("workdir",))  # user errors as one line (fmdepth_jax.runtime.cli)
