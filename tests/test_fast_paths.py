"""The train objective through the networks' fast paths (models/ops: convolutions, max pooling,
BatchNorm, nearest upsampling, each with its own gradient) against the same objective traced with
plain XLA ops (``conv.xla_convolutions()``: lax convolutions, reduce-window pools, flax's BatchNorm,
``jnp.repeat``): value and every parameter's gradient agree to float32 round-off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import geometry, system
from fmdepth_jax.models.ops import conv
from tiny import tiny_config


def _batch(config, size=2):
    d, rng = config.data, np.random.default_rng(0)
    frames = len(d.frame_ids)
    images = rng.random((size, frames, d.height, d.width, 3), dtype=np.float32)
    K = np.asarray(geometry.scale_intrinsics(geometry.KITTI_NORMALIZED_K, d.height, d.width))
    stereo = np.tile(np.eye(4, dtype=np.float32), (size, 1, 1))
    stereo[:, 0, 3] = -0.1
    return {
        "images": images,
        "images_aug": images,
        "pose_images_aug": rng.random((size, frames, d.pose_height, d.pose_width, 3), np.float32),
        "K": np.tile(K.astype(np.float32), (size, 1, 1)),
        "stereo_T": stereo,
    }


@pytest.mark.slow  # two compiles of the whole objective's gradient: ~45-90 s
def test_objective_and_gradients_equal_plain_xla_ops():
    config = tiny_config(**{"data.height": 64, "data.width": 96})
    config.data.pose_height, config.data.pose_width = 64, 96
    nets = system.build_networks(config)
    params, stats = system.init_variables(nets, jax.random.PRNGKey(0), 64, 96, 64, 96)
    batch = _batch(config)

    def objective(params):
        total, (terms, _) = system.batch_objective(
            nets, params, stats, batch, jax.random.PRNGKey(1), train=True
        )
        return total, terms

    grad = jax.value_and_grad(objective, has_aux=True)
    (fast_total, fast_terms), fast_grads = jax.jit(grad)(params)
    with conv.xla_convolutions():
        (xla_total, xla_terms), xla_grads = jax.jit(grad)(params)

    np.testing.assert_allclose(fast_total, xla_total, rtol=1e-5)
    for name in xla_terms:
        np.testing.assert_allclose(fast_terms[name], xla_terms[name], rtol=1e-5, atol=1e-8)
    fast_leaves = jax.tree_util.tree_leaves_with_path(fast_grads)
    xla_leaves = jax.tree_util.tree_leaves(xla_grads)
    assert len(fast_leaves) == len(xla_leaves) > 50
    for (path, fast), plain in zip(fast_leaves, xla_leaves):
        # round-off relative to the leaf's largest gradient (sums run in another order)
        scale = float(jnp.abs(plain).max()) + 1e-12
        np.testing.assert_allclose(
            fast, plain, rtol=0, atol=2e-4 * scale, err_msg=jax.tree_util.keystr(path)
        )
    # the gradients are not all zero: the comparison compares something
    assert sum(float(jnp.abs(g).sum()) for g in xla_leaves) > 0
