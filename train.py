"""Train FeatDepth (DepthNet + PoseNet, with FeatureNet frozen or joint).

    python train.py --config=configs/synthetic.py --workdir=runs/synthetic
    python train.py --config=configs/featdepth_kitti.py:ms --config.data.root=KITTI --workdir=runs/ms
    python train.py --config=configs/synthetic.py:tiny --print_config

Any config field can be overridden with --config.a.b=value; an unknown field is an error.
Re-running with the same --workdir resumes from its latest checkpoint (a finished run says so and,
if its results.json is missing, evaluates). Exit status: 0 done, 1 an error (one line; --debug for
the traceback), 143 / 130 stopped by SIGTERM / SIGINT after saving a checkpoint (run the same
command to go on).
"""

from fmdepth_jax.runtime import hugepages

if __name__ == "__main__":
    hugepages.reexec_with_huge_pages()  # first, before the heavy imports: fmdepth_jax/runtime/hugepages.py

import sys

from absl import flags, logging

from fmdepth_jax import config_base
from fmdepth_jax.runtime import cli, files

_CONFIG = cli.define_config_flag("Experiment config file[:variant] (required).")
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run folder for checkpoints, logs and results (required; a rerun resumes it)."
)


def main(argv):
    cli.no_arguments(argv)
    logging.set_verbosity(logging.WARNING)
    config_base.check(_CONFIG.value)  # before jax is imported: a wrong number fails at once
    files.check_run_folder(_WORKDIR.value, "--workdir")
    from fmdepth_jax.train import experiment  # imported after the checks: it loads jax (seconds)

    result = experiment.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    if result["stopped_by"]:  # preempted, not done: a scheduler can tell the two apart
        print(
            f"stopped by {result['stopped_by']} at step {result['step']}; run the same command to go on",
            file=sys.stderr,
            flush=True,
        )
        sys.exit(cli.exit_status_for_signal(result["stopped_by"]))


if __name__ == "__main__":
    cli.run(main, required=("config", "workdir"))
