"""The batch search of bench/train_step.py --largest_batch, against a brute-force answer."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from suite_env import load_script

_PATH = Path(__file__).resolve().parents[1] / "bench" / "train_step.py"


@pytest.fixture(scope="module")
def bench():
    return load_script("bench_train_step", _PATH)


@pytest.mark.parametrize("start", [1, 2, 8])
@pytest.mark.parametrize("limit", [1, 7, 64, 100])
def test_largest_batch_is_the_largest_fitting_multiple_of_start(bench, start, limit):
    for threshold in range(0, 130):
        calls = []

        def fits(batch):
            calls.append(batch)
            return batch <= threshold

        fitting = [b for b in range(start, limit + 1, start) if b <= threshold]
        assert bench.largest_batch(fits, start, limit) == (max(fitting) if fitting else None)
        assert all(b % start == 0 and start <= b <= limit for b in calls)
        assert len(calls) <= 2 * math.log2(max(limit, 2)) + 2  # doubling then bisection


def test_compiled_bytes_counts_arguments_outputs_and_temporaries(bench):
    x = jnp.ones((256, 256), jnp.float32)
    compiled = jax.jit(lambda a: a @ a + 1.0).lower(x).compile()
    # one 256x256 float32 argument and one output of the same size, at least
    assert bench.compiled_bytes(compiled) >= 2 * 256 * 256 * 4
