"""Winograd's 3x3 convolutions (models.ops.winograd) and their use by models.ops.conv, against
lax.conv_general_dilated at HIGHEST precision: values, both gradients, per-sample kernels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from fmdepth_jax.models.ops import conv, winograd

LAYOUT = ("NHWC", "HWIO", "NHWC")


def reference(x, w, padding):
    return lax.conv_general_dilated(
        x, w, (1, 1), padding, dimension_numbers=LAYOUT, precision=lax.Precision.HIGHEST
    )


def arrays(ci, co, hw, seed=0, batch=()):
    kx, kw = jax.random.split(jax.random.PRNGKey(seed))
    x = jax.random.normal(kx, batch + (2,) + hw + (ci,))
    w = jax.random.normal(kw, batch + (3, 3, ci, co)) / np.sqrt(9 * ci)
    return x, w


def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def readout(fn):
    # non-linear, so that the output gradient varies over the map
    return lambda x, w: jnp.sum(jnp.sin(3.0 * fn(x, w)))


# output sizes that are and are not multiples of the block; round-off grows with the block size
# (F(4x4)'s transforms have coefficients up to 8 and 1/24)
@pytest.mark.parametrize("m,tol", [(2, 2e-6), (4, 3e-5)])
@pytest.mark.parametrize("hw", [(3, 3), (7, 10), (10, 13)])
def test_valid_convolution_and_gradients_match_lax(m, tol, hw):
    x, w = arrays(5, 6, hw)
    ours = lambda x, w: winograd.conv3x3(x, w, m)  # noqa: E731
    theirs = lambda x, w: reference(x, w, "VALID")  # noqa: E731
    assert ours(x, w).shape == (2, hw[0] - 2, hw[1] - 2, 6)
    assert rel(ours(x, w), theirs(x, w)) < tol
    got = jax.grad(readout(ours), (0, 1))(x, w)
    want = jax.grad(readout(theirs), (0, 1))(x, w)
    for g, r in zip(got, want):
        assert g.shape == r.shape
        assert rel(g, r) < tol


def test_rejects_other_kernels_and_block_sizes():
    x, w = arrays(3, 4, (6, 6))
    with pytest.raises(ValueError, match="block size"):
        winograd.conv3x3(x, w, 3)
    with pytest.raises(ValueError, match=r"w \[3,3,C,K\]"):
        winograd.conv3x3(x, jnp.ones((5, 5, 3, 4)), 4)


def test_block_rule():
    assert conv.winograd_block((2, 48, 160, 256), (3, 3, 256, 256), (1, 1), ((1, 1), (1, 1))) == 4
    # the decoders' reflection-padded input, VALID
    assert conv.winograd_block((2, 50, 162, 64), (3, 3, 64, 64), (1, 1), ((0, 0), (0, 0))) == 4
    for x_shape, w_shape, strides in (
        ((2, 12, 40, 256), (3, 3, 256, 256), (1, 1)),  # too few outputs
        ((2, 48, 160, 256), (3, 3, 256, 256), (2, 2)),  # strided
        ((2, 48, 160, 256), (3, 3, 256, 1), (1, 1)),  # one output channel
        ((2, 48, 160, 256), (5, 5, 256, 256), (1, 1)),
    ):
        assert conv.winograd_block(x_shape, w_shape, strides, ((1, 1), (1, 1))) is None
    with conv.direct_3x3():
        assert (
            conv.winograd_block((2, 48, 160, 256), (3, 3, 256, 256), (1, 1), ((1, 1),) * 2) is None
        )


@pytest.fixture
def always_winograd(monkeypatch):
    monkeypatch.setattr(conv, "WINOGRAD_MIN_OUTPUTS", 1)
    monkeypatch.setattr(conv, "WINOGRAD_MIN_CHANNELS", 1)


def ours(x, w, padding):
    dn = lax.conv_dimension_numbers(x.shape, w.shape, LAYOUT)
    return conv.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=dn)


@pytest.mark.parametrize("padding", ["SAME", "VALID", [(1, 1), (1, 1)], [(0, 2), (2, 1)]])
def test_networks_convolution_takes_winograd_and_matches_lax(always_winograd, padding):
    x, w = arrays(4, 3, (9, 11), seed=1)
    fn = lambda x, w: ours(x, w, padding)  # noqa: E731
    # the Winograd path was traced: its tiles are materialised behind an optimization barrier
    assert "optimization_barrier" in str(jax.make_jaxpr(fn)(x, w))
    assert rel(fn(x, w), reference(x, w, padding)) < 3e-5
    got = jax.jit(jax.grad(readout(fn), (0, 1)))(x, w)
    want = jax.grad(readout(lambda x, w: reference(x, w, padding)), (0, 1))(x, w)
    for g, r in zip(got, want):
        assert rel(g, r) < 3e-5


def test_per_sample_kernels_gradients(always_winograd):
    """vmap over samples with their own kernels (online refinement): each sample's gradients."""
    x, w = arrays(3, 4, (8, 9), seed=2, batch=(3,))
    loss = readout(lambda x, w: ours(x, w, "SAME"))
    got = jax.jit(jax.vmap(jax.grad(loss, (0, 1))))(x, w)
    for i in range(3):
        want = jax.grad(readout(lambda x, w: reference(x, w, "SAME")), (0, 1))(x[i], w[i])
        for g, r in zip(got, want):
            assert rel(g[i], r) < 3e-5
