"""fmdepth_jax.models.ops.conv against lax.conv_general_dilated (values, gradients, vmap, flax)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from fmdepth_jax.models.ops import conv

LAYOUT = ("NHWC", "HWIO", "NHWC")

# (input channels, output channels, kernel, stride): 1x1 (matmul path, strided), 3x3 (custom_vjp),
# 3x3 over 128 channels, 7x7 stride 2 (stem).
CASES = [(6, 5, 1, 1), (6, 5, 1, 2), (3, 4, 3, 1), (128, 3, 3, 2), (3, 4, 7, 2)]


def reference(x, w, stride, padding):
    return lax.conv_general_dilated(
        x, w, (stride, stride), padding, dimension_numbers=LAYOUT, precision=lax.Precision.HIGHEST
    )


def ours(x, w, stride, padding):
    dn = lax.conv_dimension_numbers(x.shape, w.shape, LAYOUT)
    return conv.conv_general_dilated(
        x, w, (stride, stride), padding, dimension_numbers=dn, precision=lax.Precision.HIGHEST
    )


def arrays(ci, co, k, batch=(), seed=0, hw=(9, 11)):
    kx, kw = jax.random.split(jax.random.PRNGKey(seed))
    x = jax.random.normal(kx, batch + (2,) + hw + (ci,))
    w = jax.random.normal(kw, batch + (k, k, ci, co)) / np.sqrt(k * k * ci)
    return x, w


def pads(k):
    return [(k // 2, k // 2), (k // 2, k // 2)]


def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def scalar_loss(fn, stride, padding):
    # a non-linear read-out so that the output gradient is not constant
    return lambda x, w: jnp.sum(jnp.sin(3.0 * fn(x, w, stride, padding)))


@pytest.mark.parametrize("ci,co,k,stride", CASES)
def test_forward_and_gradients_match_lax(ci, co, k, stride):
    x, w = arrays(ci, co, k)
    np.testing.assert_allclose(
        ours(x, w, stride, pads(k)), reference(x, w, stride, pads(k)), rtol=1e-5, atol=1e-5
    )
    got = jax.jit(jax.grad(scalar_loss(ours, stride, pads(k)), (0, 1)))(x, w)
    want = jax.grad(scalar_loss(reference, stride, pads(k)), (0, 1))(x, w)
    for g, r, name in zip(got, want, ("input", "kernel")):
        assert g.shape == r.shape
        assert rel(g, r) < 1e-5, name


@pytest.mark.parametrize("padding", ["VALID", "SAME", [(0, 2), (1, 0)]])
@pytest.mark.parametrize("k", [1, 3])
def test_padding_forms(padding, k):
    x, w = arrays(4, 3, k)
    np.testing.assert_allclose(
        ours(x, w, 2, padding), reference(x, w, 2, padding), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("ci,co,k,stride", [CASES[1], CASES[2], CASES[3]])
@pytest.mark.parametrize("axes", [(0, 0), (0, None), (None, 0)])
def test_vmap_of_gradient_equals_per_sample_gradients(ci, co, k, stride, axes):
    """Per-sample kernels (refinement), per-sample inputs with a shared kernel, and the converse."""
    xs, ws = arrays(ci, co, k, batch=(3,), seed=1)
    x_in = xs if axes[0] == 0 else xs[0]
    w_in = ws if axes[1] == 0 else ws[0]
    grad_ours = jax.grad(scalar_loss(ours, stride, pads(k)), (0, 1))
    grad_ref = jax.grad(scalar_loss(reference, stride, pads(k)), (0, 1))
    got = jax.jit(jax.vmap(grad_ours, in_axes=axes))(x_in, w_in)
    for i in range(3):
        want = grad_ref(xs[i] if axes[0] == 0 else x_in, ws[i] if axes[1] == 0 else w_in)
        for g, r in zip(got, want):
            assert rel(g[i], r) < 1e-5


def test_gradient_of_vmapped_shared_kernel_sums_over_samples():
    xs, w = arrays(3, 4, 3, batch=(3,), seed=2)
    w = w[0]
    f = lambda fn: lambda w: jnp.sum(jnp.sin(jax.vmap(lambda x: fn(x, w, 1, pads(3)))(xs)))
    want = sum(
        jax.grad(lambda w: jnp.sum(jnp.sin(reference(xs[i], w, 1, pads(3)))))(w) for i in range(3)
    )
    assert rel(jax.jit(jax.grad(f(ours)))(w), want) < 1e-5


def test_vmap_over_kernels_inside_scan():
    """The refinement shape: scan over steps of a vmapped gradient step."""
    xs, ws = arrays(3, 4, 3, batch=(2,), seed=3)

    def steps(fn, x, w):
        def body(w, _):
            return w - 0.1 * jax.grad(lambda w: scalar_loss(fn, 1, pads(3))(x, w))(w), None

        return lax.scan(body, w, None, length=3)[0]

    got = jax.jit(jax.vmap(lambda x, w: steps(ours, x, w)))(xs, ws)
    for i in range(2):
        assert rel(got[i], steps(reference, xs[i], ws[i])) < 1e-5


def _vmapped_kernel_grad(fn, ci, co, k, seed):
    """(jitted vmap over 3 samples of grad wrt input and kernel, xs, ws); skips off CPU."""
    if jax.default_backend() != "cpu":
        pytest.skip("the unrolled rule is the CPU branch")
    xs, ws = arrays(ci, co, k, batch=(3,), seed=seed)
    return jax.jit(jax.vmap(jax.grad(scalar_loss(fn, 1, pads(k)), (0, 1)))), xs, ws


def test_per_sample_kernels_lower_to_separate_convolutions_on_cpu():
    """No grouped convolution: the batching rule's point (XLA:CPU runs grouped ones slowly)."""
    grad, xs, ws = _vmapped_kernel_grad(ours, 3, 4, 3, seed=4)
    text = grad.lower(xs, ws).as_text()
    assert "convolution" in text
    assert "feature_group_count = 3" not in text and "batch_group_count = 3" not in text
    plain, _, _ = _vmapped_kernel_grad(reference, 3, 4, 3, seed=4)
    plain_text = plain.lower(xs, ws).as_text()
    assert "feature_group_count = 3" in plain_text or "batch_group_count = 3" in plain_text


def test_per_sample_1x1_kernels_lower_to_separate_matmuls_on_cpu():
    """1x1 layers vmapped over kernels: separate matmuls, not XLA's batched one (slower on CPU)."""
    grad, xs, ws = _vmapped_kernel_grad(ours, 6, 5, 1, seed=6)
    assert "dot_general" in (text := grad.lower(xs, ws).as_text()) and "batching_dims" not in text
    got = grad(xs, ws)
    for i in range(3):
        want = jax.grad(scalar_loss(reference, 1, pads(1)), (0, 1))(xs[i], ws[i])
        for g, r in zip(got, want):
            assert rel(g[i], r) < 1e-5
    einsum = lambda x, w, stride, padding: jnp.einsum("nhwc,cd->nhwd", x, w[0, 0])  # noqa: E731
    plain, _, _ = _vmapped_kernel_grad(einsum, 6, 5, 1, seed=6)
    assert "batching_dims" in plain.lower(xs, ws).as_text()


def test_unsupported_arguments_fall_back_to_lax():
    x, w = arrays(4, 6, 3)
    dn = lax.conv_dimension_numbers(x.shape, w.shape, LAYOUT)
    dilated = conv.conv_general_dilated(
        x, w, (1, 1), "SAME", rhs_dilation=(2, 2), dimension_numbers=dn
    )
    np.testing.assert_allclose(
        dilated,
        lax.conv_general_dilated(x, w, (1, 1), "SAME", rhs_dilation=(2, 2), dimension_numbers=dn),
        rtol=1e-6,
    )
    grouped_w = w[:, :, :2]
    grouped = conv.conv_general_dilated(
        x, grouped_w, (1, 1), "SAME", dimension_numbers=dn, feature_group_count=2
    )
    np.testing.assert_allclose(
        grouped,
        lax.conv_general_dilated(
            x, grouped_w, (1, 1), "SAME", dimension_numbers=dn, feature_group_count=2
        ),
        rtol=1e-6,
    )
    nchw = conv.conv_general_dilated(
        jnp.moveaxis(x, -1, 1), jnp.transpose(w, (3, 2, 0, 1)), (1, 1), "SAME"
    )
    np.testing.assert_allclose(
        jnp.moveaxis(nchw, 1, -1), reference(x, w, 1, "SAME"), rtol=1e-5, atol=1e-5
    )


def test_forward_mode_needs_the_xla_switch():
    x, w = arrays(3, 4, 3)
    f = lambda x: ours(x, w, 1, pads(3))
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(f, (x,), (jnp.ones_like(x),))
    with conv.xla_convolutions():
        _, tangent = jax.jvp(f, (x,), (jnp.ones_like(x),))
    np.testing.assert_allclose(
        tangent, reference(jnp.ones_like(x), w, 1, pads(3)), rtol=1e-5, atol=1e-5
    )
    # fresh functions: a trace is cached per function, so it keeps the implementation it was traced with
    assert "custom_vjp" in str(
        jax.make_jaxpr(lambda x: ours(x, w, 1, pads(3)))(x)
    )  # switch restored
    with conv.xla_convolutions():
        assert "custom_vjp" not in str(jax.make_jaxpr(lambda x: ours(x, w, 1, pads(3)))(x))


def test_flax_conv_with_our_function_equals_flax_default():
    x, _ = arrays(5, 1, 1)
    plain = nn.Conv(7, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)])
    fast = nn.Conv(
        7,
        (3, 3),
        strides=(2, 2),
        padding=[(1, 1), (1, 1)],
        conv_general_dilated=conv.conv_general_dilated,
    )
    variables = plain.init(jax.random.PRNGKey(0), x)
    np.testing.assert_allclose(
        fast.apply(variables, x), plain.apply(variables, x), rtol=1e-5, atol=1e-5
    )
