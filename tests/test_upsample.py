"""fmdepth_jax.models.ops.upsample.nearest2x against its definition and PyTorch's nearest mode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.models.ops import conv, upsample


def test_values_and_gradient_match_the_definition():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 3, 5, 4)).astype(np.float32)
    g = rng.normal(size=(2, 6, 10, 4)).astype(np.float32)
    want = np.zeros((2, 6, 10, 4), np.float32)
    want_dx = np.zeros_like(x)
    for i in range(3):
        for j in range(5):
            for a in range(2):
                for b in range(2):
                    want[:, 2 * i + a, 2 * j + b] = x[:, i, j]
                    want_dx[:, i, j] += g[:, 2 * i + a, 2 * j + b]
    y, vjp = jax.jit(lambda x: jax.vjp(upsample.nearest2x, x))(x)
    np.testing.assert_array_equal(y, want)
    np.testing.assert_allclose(vjp(jnp.asarray(g))[0], want_dx, rtol=1e-6, atol=1e-6)


def test_matches_torch_nearest_interpolation():
    torch = pytest.importorskip("torch")
    x = np.random.default_rng(1).normal(size=(1, 4, 3, 2)).astype(np.float32)
    want = torch.nn.functional.interpolate(
        torch.tensor(x.transpose(0, 3, 1, 2)), scale_factor=2, mode="nearest"
    )
    np.testing.assert_array_equal(upsample.nearest2x(x), want.numpy().transpose(0, 2, 3, 1))


def test_vmap_and_forward_mode_under_the_xla_switch():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, 1, 2, 2, 1)), jnp.float32)
    g = jnp.ones((3, 1, 4, 4, 1))
    grads = jax.vmap(jax.grad(lambda x, g: jnp.sum(upsample.nearest2x(x) * g)))(x, g)
    np.testing.assert_allclose(grads, 4.0 * np.ones(x.shape))
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(upsample.nearest2x, (x[0],), (x[0],))
    with conv.xla_convolutions():
        _, tangent = jax.jvp(upsample.nearest2x, (x[0],), (x[0],))
    np.testing.assert_array_equal(tangent, upsample.nearest2x(x[0]))


def test_rejects_maps_that_are_not_nhwc():
    with pytest.raises(ValueError, match=r"NHWC map \[B,h,w,C\], got shape \(4, 4\)"):
        upsample.nearest2x(jnp.zeros((4, 4)))


def _literal_conv_of_upsampled(x, kernel):
    """conv3x3(reflect_pad(nearest2x(x))) as written: upsample, pad, convolve."""
    up = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    padded = jnp.pad(up, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    return jax.lax.conv_general_dilated(
        padded, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


@pytest.mark.parametrize("h,w,cin,cout", [(3, 5, 4, 1), (1, 2, 3, 4), (4, 3, 2, 6), (2, 2, 5, 9)])
def test_conv_of_upsampled_matches_the_literal_form(h, w, cin, cout):
    # cout <= 4 runs the one stacked convolution, larger the four 2x2 convolutions
    rng = np.random.default_rng(h * 100 + cout)
    x = jnp.asarray(rng.normal(size=(2, h, w, cin)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(3, 3, cin, cout)), jnp.float32)
    g = jnp.asarray(rng.normal(size=(2, 2 * h, 2 * w, cout)), jnp.float32)
    got, got_vjp = jax.vjp(upsample.conv3x3_of_nearest2x, x, kernel)
    want, want_vjp = jax.vjp(_literal_conv_of_upsampled, x, kernel)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    for ours, theirs in zip(got_vjp(g), want_vjp(g)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-4)


def test_conv_of_upsampled_rejects_mismatched_kernels():
    with pytest.raises(ValueError, match=r"kernel \[3,3,Cin,Cout\], got \(1, 2, 2, 3\) and"):
        upsample.conv3x3_of_nearest2x(jnp.zeros((1, 2, 2, 3)), jnp.zeros((3, 3, 4, 1)))


def test_decoder_convolution_over_upsampled_parts_equals_conv_of_the_concatenation():
    import flax.linen as nn

    from fmdepth_jax.models.resnet import ConvOverUpsampled
    from fmdepth_jax.models.resnet import conv as decoder_conv

    class Literal(nn.Module):  # the decoders' former form: concatenate, then conv
        @nn.compact
        def __call__(self, parts):
            x = jnp.concatenate(
                [jnp.repeat(jnp.repeat(m, 2, 1), 2, 2) if up else m for m, up in parts], axis=-1
            )
            return decoder_conv(x, 5, 3, name="c", dtype=jnp.float32)

    class Ours(nn.Module):
        @nn.compact
        def __call__(self, parts):
            return ConvOverUpsampled(5, name="c")(parts)

    rng = np.random.default_rng(7)
    high = jnp.asarray(rng.normal(size=(2, 6, 8, 3)), jnp.float32)
    low = jnp.asarray(rng.normal(size=(2, 3, 4, 4)), jnp.float32)
    disp = jnp.asarray(rng.random((2, 6, 8, 1)), jnp.float32)
    parts = [(high, False), (low, True), (disp, False)]
    key = jax.random.PRNGKey(3)
    want_vars, ours_vars = Literal().init(key, parts), Ours().init(key, parts)
    # the same parameters, drawn the same way: checkpoints and converted weights carry over
    jax.tree.map(np.testing.assert_array_equal, ours_vars, want_vars)

    def loss(module, variables, maps):
        return jnp.sum(module.apply(variables, list(zip(maps, (False, True, False)))) ** 2)

    maps = [m for m, _ in parts]
    want, want_grads = jax.value_and_grad(loss, argnums=(1, 2))(Literal(), want_vars, maps)
    got, got_grads = jax.value_and_grad(loss, argnums=(1, 2))(Ours(), want_vars, maps)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    for ours, theirs in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-4)
    with conv.xla_convolutions():  # the reference form
        plain = Ours().apply(want_vars, parts)
    np.testing.assert_allclose(plain, Literal().apply(want_vars, parts), rtol=1e-6, atol=1e-6)


def test_plain_convolutions_trace_no_custom_rules_and_the_same_values():
    """The ONNX export's form: lax's convolution and jnp.repeat, no custom_vjp / custom_vmap
    around them, equal to the default form."""
    from fmdepth_jax.models.resnet import ConvOverUpsampled

    rng = np.random.default_rng(11)
    high = jnp.asarray(rng.normal(size=(2, 6, 8, 3)), jnp.float32)
    low = jnp.asarray(rng.normal(size=(2, 3, 4, 4)), jnp.float32)
    parts = [(high, False), (low, True)]
    module = ConvOverUpsampled(5)
    variables = module.init(jax.random.PRNGKey(0), parts)

    def forward(h, lo):
        return module.apply(variables, [(h, False), (lo, True)])

    # a fresh function per trace: jax caches traces by function, and the switch acts at trace time
    assert "custom_vmap_call" in str(jax.make_jaxpr(lambda *a: forward(*a))(high, low))
    with conv.plain_convolutions():
        jaxpr = str(jax.make_jaxpr(lambda *a: forward(*a))(high, low))
        plain = forward(high, low)
        upsampled = upsample.nearest2x(low)
    assert "custom_vmap_call" not in jaxpr and "custom_vjp_call" not in jaxpr
    np.testing.assert_allclose(plain, forward(high, low), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(upsampled, np.repeat(np.repeat(low, 2, 1), 2, 2))
    assert conv.fast_convolutions_enabled()  # the switch is restored on leaving the block
