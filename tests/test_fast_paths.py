"""The three networks through their fast paths (models/ops: convolutions, Winograd's 3x3
convolutions, max pooling, BatchNorm, nearest upsampling, each with its own gradient) against the same networks traced with plain XLA ops
(``conv.xla_convolutions()``: lax convolutions, reduce-window pools, flax's BatchNorm,
``jnp.repeat``): a smooth function of their training-mode outputs and every parameter's gradient
agree to float32 round-off."""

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
def test_networks_and_gradients_equal_plain_xla_ops(monkeypatch):
    # every 3x3 stride-1 convolution by Winograd's F(4x4): at this size the rule would pick none
    monkeypatch.setattr(conv, "WINOGRAD_MIN_OUTPUTS", 1)
    monkeypatch.setattr(conv, "WINOGRAD_MIN_CHANNELS", 1)
    config = tiny_config(**{"data.height": 64, "data.width": 96})
    config.data.pose_height, config.data.pose_width = 64, 96
    nets = system.build_networks(config)
    params, stats = system.init_variables(nets, jax.random.PRNGKey(0), 64, 96, 64, 96)
    batch = _batch(config)

    def compiled_gradient():
        # a new function per trace: jax caches a trace per function, and the switch acts when
        # tracing (the same function jitted twice would compare the fast paths with themselves)
        def objective(params):
            # a smooth function of the three networks' training-mode outputs: the train
            # objective's per-pixel minima and masks would turn 1-ulp differences of the
            # disparities into different selections
            images = batch["images"][:, 0]
            pair = jnp.concatenate([batch["pose_images_aug"][:, 0]] * 2, axis=-1)
            rngs = {"dropout": jax.random.PRNGKey(1)}
            terms = {}
            for name, module, x in (
                ("depth", nets.depth, images),
                ("feature", nets.feature, images),
                ("pose", nets.pose, pair),
            ):
                out, _ = system._apply(module, params[name], stats[name], x, train=True, rngs=rngs)
                terms[name] = sum(jnp.mean(jnp.square(o)) for o in jax.tree.leaves(out))
            return sum(terms.values()), terms

        jaxpr = str(jax.make_jaxpr(objective)(params))
        step = jax.jit(jax.value_and_grad(objective, has_aux=True)).lower(params).compile()
        return step, jaxpr  # compiled here, so traced under the caller's switch

    fast_step, fast_jaxpr = compiled_gradient()
    with conv.xla_convolutions():
        xla_step, xla_jaxpr = compiled_gradient()
    # the two programs are the two forms: only the fast paths' convolutions carry custom_vmap, and
    # only the fast form has Winograd's (their tiles behind an optimization barrier)
    assert "custom_vmap_call" in fast_jaxpr and "custom_vmap_call" not in xla_jaxpr
    assert "optimization_barrier" in fast_jaxpr and "optimization_barrier" not in xla_jaxpr
    (fast_total, fast_terms), fast_grads = fast_step(params)
    (xla_total, xla_terms), xla_grads = xla_step(params)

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
