"""models.ops.norm.BatchNorm against flax.linen.BatchNorm (which it replaces) and float64 sums."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.models.ops import norm


@pytest.mark.parametrize("shape", [(2, 6, 10, 8), (1, 3, 5, 4), (3, 4, 7, 5)])
def test_channel_sum_matches_float64(shape):
    # P = 120, 15 and 84 rows: 32 groups, no grouping (15 is odd), 4 groups (84 = 4 * 21)
    x = np.random.default_rng(0).normal(1.0, 3.0, shape).astype(np.float32)
    got = np.asarray(jax.jit(norm.channel_sum)(x))
    want = x.astype(np.float64).reshape(-1, shape[-1]).sum(0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


def test_channel_sum_gradient_is_a_broadcast():
    x = jnp.ones((2, 3, 4, 5))
    w = jnp.arange(5.0)
    g = jax.grad(lambda x: jnp.sum(norm.channel_sum(x) * w))(x)
    np.testing.assert_array_equal(np.asarray(g), np.broadcast_to(np.arange(5.0), (2, 3, 4, 5)))


def _both(shape, seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(0.5, 2.0, shape), jnp.float32)
    c = shape[-1]
    variables = {
        "params": {
            "scale": jnp.asarray(rng.uniform(0.5, 1.5, c), jnp.float32),
            "bias": jnp.asarray(rng.normal(0, 1, c), jnp.float32),
        },
        "batch_stats": {
            "mean": jnp.asarray(rng.normal(0, 1, c), jnp.float32),
            "var": jnp.asarray(rng.uniform(0.5, 2, c), jnp.float32),
        },
    }
    ours = norm.BatchNorm(momentum=0.9, epsilon=1e-5)
    ref = nn.BatchNorm(momentum=0.9, epsilon=1e-5)
    return x, variables, ours, ref


def test_variables_match_flax():
    x, _, ours, ref = _both((2, 4, 6, 3))
    a = ours.init(jax.random.PRNGKey(0), x)
    b = ref.init(jax.random.PRNGKey(0), x, use_running_average=False)
    assert jax.tree.map(lambda v: (v.shape, v.dtype), a) == jax.tree.map(
        lambda v: (v.shape, v.dtype), b
    )
    jax.tree.map(np.testing.assert_array_equal, a, b)


@pytest.mark.parametrize("use_running_average", [False, True])
def test_forward_stats_and_gradients_match_flax(use_running_average):
    x, variables, ours, ref = _both((2, 8, 12, 6))
    head = jnp.asarray(np.random.default_rng(1).normal(size=x.shape), jnp.float32)

    def run(module):
        def loss(params, x):
            y, updates = module.apply(
                {"params": params, "batch_stats": variables["batch_stats"]},
                x,
                use_running_average=use_running_average,
                mutable=["batch_stats"],
            )
            return jnp.sum(jnp.tanh(y) * head), (y, updates)

        (value, (y, updates)), grads = jax.jit(
            jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)
        )(variables["params"], x)
        return value, y, updates, grads

    got, want = run(ours), run(ref)
    if not use_running_average:
        # the running variance averages the unbiased batch variance, as torch (flax: the biased one)
        np.testing.assert_allclose(
            got[2]["batch_stats"]["var"], _torch_running_var(variables, x), rtol=1e-5
        )
        want[2]["batch_stats"]["var"] = got[2]["batch_stats"]["var"]
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6), got, want)
    if use_running_average:  # no update of the running statistics
        jax.tree.map(np.testing.assert_array_equal, got[2]["batch_stats"], variables["batch_stats"])


def _torch_running_var(variables, x, momentum=0.9):
    """torch's BatchNorm2d update of the running variance, worked in float64: the batch variance
    with Bessel's correction (n - 1 in the denominator)."""
    flat = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
    old = np.asarray(variables["batch_stats"]["var"], np.float64)
    return momentum * old + (1 - momentum) * flat.var(axis=0, ddof=1)


def test_matches_flax_under_vmap_with_per_sample_parameters():
    # online refinement vmaps the networks over samples, each with its own scale and bias
    x, variables, ours, ref = _both((3, 1, 4, 6, 5))
    scales = variables["params"]["scale"] * jnp.arange(1.0, 4.0)[:, None]
    biases = jnp.broadcast_to(variables["params"]["bias"], (3, 5))

    def grads(module):
        def one(scale, bias, xi):
            def loss(p):
                y, _ = module.apply(
                    {"params": p, "batch_stats": variables["batch_stats"]},
                    xi,
                    use_running_average=False,
                    mutable=["batch_stats"],
                )
                return jnp.sum(jnp.sin(y))

            return jax.grad(loss)({"scale": scale, "bias": bias})

        return jax.jit(jax.vmap(one))(scales, biases, x)

    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6), grads(ours), grads(ref)
    )


def test_bfloat16_inputs_keep_their_dtype_and_float32_statistics():
    x, variables, ours, ref = _both((2, 4, 6, 3))
    xb = x.astype(jnp.bfloat16)
    y, updates = norm.BatchNorm(momentum=0.9, epsilon=1e-5, dtype=jnp.bfloat16).apply(
        variables, xb, use_running_average=False, mutable=["batch_stats"]
    )
    y_ref, updates_ref = nn.BatchNorm(momentum=0.9, epsilon=1e-5, dtype=jnp.bfloat16).apply(
        variables, xb, use_running_average=False, mutable=["batch_stats"]
    )
    assert y.dtype == jnp.bfloat16 and updates["batch_stats"]["mean"].dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y, np.float32), np.asarray(y_ref, np.float32), atol=0.05)
    np.testing.assert_allclose(
        updates["batch_stats"]["var"],
        _torch_running_var(variables, xb.astype(jnp.float32)),
        rtol=1e-5,
    )
    updates_ref["batch_stats"]["var"] = updates["batch_stats"]["var"]
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), updates, updates_ref
    )


def test_plain_ops_inside_xla_convolutions_allow_forward_mode():
    from fmdepth_jax.models.ops import conv

    x, variables, ours, ref = _both((2, 4, 6, 3))
    tangent = jnp.ones_like(x)

    def jvp(module):
        f = lambda x: module.apply(
            variables, x, use_running_average=False, mutable=["batch_stats"]
        )[0]
        return jax.jvp(f, (x,), (tangent,))

    with conv.xla_convolutions():
        got = jvp(ours)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), got, jvp(ref))
