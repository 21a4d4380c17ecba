"""fmdepth_jax.models.ops.pooling.max_pool against a loop reference, XLA's reduce_window and PyTorch."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.models.ops import conv, pooling

# (map H, W, window, stride, padding): the decoder's 5x5/1 pad 2, the ResNet stem's 3x3/2 pad 1,
# no padding, an even window, a stride larger than the padding, odd sizes throughout.
CASES = [(11, 13, 5, 1, 2), (12, 17, 3, 2, 1), (9, 8, 3, 2, 0), (7, 10, 2, 2, 1), (6, 7, 4, 3, 2)]


def relu_map(h, w, channels=3, batch=2, seed=0):
    """A map with many exact ties (zeros after a ReLU), as the networks' pools see."""
    rng = np.random.default_rng(seed)
    return np.maximum(rng.normal(size=(batch, h, w, channels)), 0.0).astype(np.float32)


def loop_reference(x, g, window, stride, padding):
    """(pool, gradient of sum(pool * g)) by explicit loops: -inf padding, the first maximum in
    row-major window order receives the whole output gradient (PyTorch's rule)."""
    b, h, w, c = x.shape
    ho = (h + 2 * padding - window) // stride + 1
    wo = (w + 2 * padding - window) // stride + 1
    xp = np.full((b, h + 2 * padding, w + 2 * padding, c), -np.inf, np.float64)
    xp[:, padding : padding + h, padding : padding + w] = x
    out = np.zeros((b, ho, wo, c))
    dxp = np.zeros_like(xp)
    for n in range(b):
        for k in range(c):
            for i in range(ho):
                for j in range(wo):
                    cell = xp[
                        n, i * stride : i * stride + window, j * stride : j * stride + window, k
                    ]
                    r, s = np.unravel_index(np.argmax(cell), cell.shape)  # first maximum, row-major
                    out[n, i, j, k] = cell[r, s]
                    dxp[n, i * stride + r, j * stride + s, k] += g[n, i, j, k]
    return out, dxp[:, padding : padding + h, padding : padding + w]


def xla_pool(x, window, stride, padding):
    return nn.max_pool(
        x, (window, window), strides=(stride, stride), padding=((padding, padding),) * 2
    )


@pytest.mark.parametrize("h,w,window,stride,padding", CASES)
def test_values_and_gradient_match_loop_reference_and_xla(h, w, window, stride, padding):
    x = relu_map(h, w)
    out_shape = xla_pool(jnp.asarray(x), window, stride, padding).shape
    g = np.random.default_rng(1).normal(size=out_shape).astype(np.float32)
    want, want_dx = loop_reference(x, g, window, stride, padding)

    got = jax.jit(pooling.max_pool, static_argnums=(1, 2, 3))(x, window, stride, padding)
    np.testing.assert_array_equal(got, want.astype(np.float32))
    dx = jax.jit(jax.grad(lambda x: jnp.sum(pooling.max_pool(x, window, stride, padding) * g)))(x)
    np.testing.assert_allclose(dx, want_dx, rtol=1e-6, atol=1e-6)
    # XLA's reduce_window gradient routes ties the same way
    xla_dx = jax.grad(lambda x: jnp.sum(xla_pool(x, window, stride, padding) * g))(x)
    np.testing.assert_allclose(dx, xla_dx, rtol=1e-6, atol=1e-6)


def test_matches_torch_maxpool2d_with_ties():
    torch = pytest.importorskip("torch")
    x = relu_map(12, 16, channels=4)
    g = np.random.default_rng(2).normal(size=(2, 12, 16, 4)).astype(np.float32)
    xt = torch.tensor(x.transpose(0, 3, 1, 2), requires_grad=True)
    yt = torch.nn.MaxPool2d(5, 1, 2)(xt)
    (yt * torch.tensor(g.transpose(0, 3, 1, 2))).sum().backward()
    y, vjp = jax.vjp(lambda x: pooling.max_pool(x, 5, 1, 2), jnp.asarray(x))
    np.testing.assert_array_equal(y, yt.detach().numpy().transpose(0, 2, 3, 1))
    np.testing.assert_allclose(
        vjp(jnp.asarray(g))[0], xt.grad.numpy().transpose(0, 2, 3, 1), rtol=1e-6, atol=1e-6
    )


def test_vmap_and_bfloat16():
    x = relu_map(10, 12, batch=6).reshape(3, 2, 10, 12, 3)
    g = np.random.default_rng(3).normal(size=(3, 2, 10, 12, 3)).astype(np.float32)
    grad = jax.vmap(jax.grad(lambda x, g: jnp.sum(pooling.max_pool(x, 5, 1, 2) * g)))(x, g)
    for i in range(3):
        np.testing.assert_allclose(
            grad[i], loop_reference(x[i], g[i], 5, 1, 2)[1], rtol=1e-6, atol=1e-6
        )
    xb = jnp.asarray(x[0], jnp.bfloat16)
    got = pooling.max_pool(xb, 3, 2, 1)
    assert got.dtype == jnp.bfloat16
    np.testing.assert_array_equal(
        np.asarray(got, np.float32), np.asarray(xla_pool(xb, 3, 2, 1), np.float32)
    )


def test_lowering_has_no_window_reduction():
    x = jnp.asarray(relu_map(16, 16))
    grad = jax.grad(lambda x: jnp.sum(pooling.max_pool(x, 5, 1, 2) ** 2))
    assert "reduce-window" not in jax.jit(grad).lower(x).compile().as_text()
    plain = jax.grad(lambda x: jnp.sum(xla_pool(x, 5, 1, 2) ** 2))
    assert "reduce-window" in jax.jit(plain).lower(x).compile().as_text()


def test_forward_mode_needs_the_xla_switch():
    x = jnp.asarray(relu_map(8, 9)) + jnp.linspace(0, 1, 8 * 9 * 3).reshape(1, 8, 9, 3)  # no ties
    t = jnp.asarray(np.random.default_rng(4).normal(size=x.shape), jnp.float32)
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda x: pooling.max_pool(x, 3, 2, 1), (x,), (t,))
    with conv.xla_convolutions():
        _, tangent = jax.jvp(lambda x: pooling.max_pool(x, 3, 2, 1), (x,), (t,))
    # without ties the tangent of a max pool is the tangent at the argmax
    _, want = jax.jvp(lambda x: xla_pool(x, 3, 2, 1), (x,), (t,))
    np.testing.assert_allclose(tangent, want, rtol=1e-6)


@pytest.mark.parametrize(
    "shape,window,stride,padding,message",
    [
        ((2, 8, 8), 3, 1, 1, "NHWC"),
        ((1, 8, 8, 1), 3, 1, 2, "padding <= window // 2"),
        ((1, 8, 8, 1), 3, 0, 1, "stride >= 1"),
        ((1, 2, 8, 1), 5, 1, 1, "does not fit"),
    ],
)
def test_bad_arguments_raise_clear_errors(shape, window, stride, padding, message):
    with pytest.raises(ValueError, match=message):
        pooling.max_pool(jnp.zeros(shape), window, stride, padding)
