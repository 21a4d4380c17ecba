"""Real-data smoke test: a short overfit of the 7 real KITTI frames lowers the lidar depth error.

configs/overfit_kitti_tiny.py as shipped (96x320, full ResNet-18s, 200 steps) takes about 12
minutes here; this test runs its ``:tiny`` variant (the test-sized networks, sizes and schedule of
configs/synthetic.py:tiny, whose programs other tests compile too) for 90 steps, which keeps the
real-data path (KITTI readers, calibration, lidar ground truth, Garg crop, stereo pairs) in CI at a
fraction of the cost. Measured: abs_rel 0.441 untrained, 0.391 after 60 steps, 0.278 after 90
(0.63x), 0.245 after 120; the test asks for below 0.8x. (The half-width networks at 64x192 it ran
before, 60 steps: 0.438 -> 0.315, 0.72x, in four minutes of the suite.)
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from fmdepth_jax import config_base, system
from fmdepth_jax.evaluation import run as eval_run
from fmdepth_jax.train import training

CONFIG_FILE = pathlib.Path(__file__).resolve().parents[1] / "configs" / "overfit_kitti_tiny.py"


def overfit_config(shared_data):
    c = config_base.load_config(f"{CONFIG_FILE}:tiny")
    c.data.root = str(shared_data / "kitti_raw_tiny")
    c.num_devices = 1
    c.train.num_steps = 90
    c.train.val_every = c.train.checkpoint_every = 90
    c.eval.at_end = False
    return c


@pytest.mark.slow
def test_overfitting_real_frames_lowers_the_lidar_error(shared_data, tmp_path):
    config = overfit_config(shared_data)
    nets = system.build_networks(config)
    untrained_params, untrained_stats = training.initial_variables(
        config, nets
    )  # what train() starts from
    training.train(config, tmp_path)
    before = eval_run.evaluate_checkpoint(
        config,
        tmp_path / "untrained",
        nets=nets,
        baselines=False,
        state={"params": untrained_params, "batch_stats": untrained_stats},
    )
    after = eval_run.evaluate_checkpoint(config, tmp_path, nets=nets, baselines=False)
    before_abs = before["depth"]["model (median scaling)"]["abs_rel"]
    after_abs = after["depth"]["model (median scaling)"]["abs_rel"]
    print(
        f"abs_rel against the projected lidar (median scaling, Garg crop): untrained {before_abs:.3f}, "
        f"after {config.train.num_steps} steps {after_abs:.3f}"
    )
    assert after["num_test_images"] == 5
    assert np.isfinite(after_abs) and after_abs < 0.8 * before_abs
