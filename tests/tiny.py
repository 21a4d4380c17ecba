"""The tiny synthetic config that the training-level tests share (test helper, not a test module)."""

from __future__ import annotations

import pathlib

from fmdepth_jax import config_base

CONFIG_FILE = pathlib.Path(__file__).resolve().parents[1] / "configs" / "synthetic.py"


def tiny_config(**overrides):
    """``configs/synthetic.py:tiny`` on one device without the final evaluation, with dotted-path
    overrides (``tiny_config(**{"train.num_steps": 4})``)."""
    config = config_base.load_config(f"{CONFIG_FILE}:tiny")
    config.eval.at_end = False
    config.num_devices = 1  # conftest provides 8 fake devices; train() would use them all
    for key, value in overrides.items():
        node = config
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = value
    return config
