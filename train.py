"""Train FeatDepth (DepthNet + PoseNet, with FeatureNet frozen or joint).

    python train.py --config=configs/synthetic.py --workdir=runs/synthetic
    python train.py --config=configs/featdepth_kitti.py:ms --config.data.root=KITTI --workdir=runs/ms

Any config field can be overridden with --config.a.b=value; an unknown field is an error.
Re-running with the same --workdir resumes from its latest checkpoint.
"""

from fmdepth_jax import hugepages

if __name__ == "__main__":
    hugepages.reexec_with_huge_pages()  # first, before the heavy imports: fmdepth_jax/hugepages.py

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from fmdepth_jax import experiment, weights

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file[:variant].",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Folder for checkpoints, logs and results.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.WARNING)
    try:
        experiment.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    except weights.USER_ERRORS as error:  # a wrong init / feature_init file: the message, no traceback
        sys.exit(f"error: {error}")


if __name__ == "__main__":
    app.run(main)
