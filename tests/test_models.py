"""Tests of the Flax networks: parameter counts, output shapes, modes, dtypes and torch-style padding.

Full-size nets are only traced abstractly (jax.eval_shape: no compile, no memory); everything
that runs uses a test-sized encoder (width 8, one block per stage) at 64x96 and is compiled once
per module-scope fixture.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.models import (
    DepthNet,
    FeatureNet,
    PoseNet,
    ResNetEncoder,
    count_params,
    encoder_channels,
)
from fmdepth_jax.models.depth_net import CRPBlock, output_shapes
from fmdepth_jax.models.resnet import conv, max_pool_torch, reflect_pad, upsample_nearest2x

H, W, B = 64, 96, 2
TINY = dict(width=8, stage_sizes=(1, 1, 1, 1))
KEY = jax.random.key(0)


def _images(seed: int, shape=(B, H, W, 3)) -> jax.Array:
    """Uniform [0,1) test images (numpy: no RNG kernel to compile)."""
    return jnp.asarray(np.random.default_rng(seed).random(shape), jnp.float32)


def _abstract_variables(model, shape):
    x = jax.ShapeDtypeStruct(shape, jnp.float32)
    return jax.eval_shape(lambda x: model.init({"params": KEY, "dropout": KEY}, x, train=False), x)


def _random_variables(model, shape, seed=0):
    """Variables with the structure of model.init, drawn with numpy.

    Compiling flax's init (threefry for every tensor) costs far more on CPU than the forward pass,
    so the tests draw their own values: kernels N(0, 1/fan_in), BN scale U(0.5, 1.5), biases and
    running means N(0, 0.1), running variances U(0.5, 1.5) (so eval and train BN differ).
    """
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            value = rng.normal(0.0, 1.0 / np.sqrt(np.prod(leaf.shape[:-1])), leaf.shape)
        elif name in ("scale", "var"):
            value = rng.uniform(0.5, 1.5, leaf.shape)
        else:  # bias, mean
            value = rng.normal(0.0, 0.1, leaf.shape)
        return jnp.asarray(value, leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, _abstract_variables(model, shape))


# ------------------------------------------------------------------------------------------------
# numpy references (written independently of the module code)
# ------------------------------------------------------------------------------------------------


def np_conv2d(x, k, stride, pad):
    """Cross-correlation like torch.nn.Conv2d with zero padding; x [B,H,W,C], k [kh,kw,C,O]."""
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    kh, kw = k.shape[:2]
    ho = (xp.shape[1] - kh) // stride + 1
    wo = (xp.shape[2] - kw) // stride + 1
    out = np.zeros((x.shape[0], ho, wo, k.shape[3]), np.float64)
    for i in range(ho):
        for j in range(wo):
            patch = xp[:, i * stride : i * stride + kh, j * stride : j * stride + kw, :]
            out[:, i, j, :] = np.einsum("bhwc,hwco->bo", patch, k)
    return out


def np_max_pool(x, window, stride, pad):
    """torch.nn.MaxPool2d: padded cells never win."""
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), constant_values=-np.inf)
    ho = (xp.shape[1] - window) // stride + 1
    wo = (xp.shape[2] - window) // stride + 1
    out = np.empty((x.shape[0], ho, wo, x.shape[3]), x.dtype)
    for i in range(ho):
        for j in range(wo):
            out[:, i, j] = xp[
                :, i * stride : i * stride + window, j * stride : j * stride + window
            ].max(axis=(1, 2))
    return out


# ------------------------------------------------------------------------------------------------
# full-size parameter counts and shapes (abstract evaluation only)
# ------------------------------------------------------------------------------------------------


def test_full_size_parameter_counts():
    depth = _abstract_variables(DepthNet(50), (1, 192, 640, 3))["params"]
    feat = _abstract_variables(FeatureNet(50), (1, 192, 640, 3))["params"]
    pose = _abstract_variables(PoseNet(18, 2), (1, 192, 640, 6))["params"]
    assert set(depth) == set(feat) == set(pose) == {"encoder", "decoder"}
    # docs/method.md §3 figures (torchvision without fc; the authors' decoders).
    assert count_params(depth["encoder"]) == 23_508_032
    assert count_params(feat["encoder"]) == 23_508_032
    assert count_params(depth["decoder"]) == 9_651_972
    assert count_params(feat["decoder"]) == 5_903_420
    assert count_params(pose["encoder"]) == 11_185_920
    assert count_params(pose["decoder"]) == 1_313_030


def test_monodepth2_decoder_count_matches_hand_formula():
    params = _abstract_variables(DepthNet(18, "monodepth2"), (1, 192, 640, 3))["params"]
    enc, dec = (64, 64, 128, 256, 512), (16, 32, 64, 128, 256)
    conv3 = lambda cin, cout: 9 * cin * cout + cout  # noqa: E731
    expected = 0
    for i in range(5):
        expected += conv3(enc[4] if i == 4 else dec[i + 1], dec[i])
        expected += conv3(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i])
    expected += sum(conv3(dec[s], 1) for s in range(4))
    assert count_params(params["decoder"]) == expected
    # torchvision resnet18 has 11,689,512 parameters of which the fc layer holds 512*1000+1000.
    assert count_params(params["encoder"]) == 11_689_512 - 513_000


def test_parameter_names_follow_torch_layout():
    params = _abstract_variables(DepthNet(50), (1, 64, 64, 3))["params"]
    enc, dec = params["encoder"], params["decoder"]
    assert enc["conv1"]["kernel"].shape == (7, 7, 3, 64)
    assert "bias" not in enc["conv1"]
    assert set(enc["layer1_0"]) == {
        "conv1",
        "bn1",
        "conv2",
        "bn2",
        "conv3",
        "bn3",
        "downsample_0",
        "downsample_1",
    }
    assert enc["layer4_2"]["conv3"]["kernel"].shape == (1, 1, 512, 2048)
    assert "downsample_0" not in enc["layer4_1"]
    assert [k for k in enc if k.startswith("layer3_")] == [f"layer3_{j}" for j in range(6)]
    assert set(enc["bn1"]) == {"scale", "bias"}
    # FeatDepth decoder: the stage-3..1 iconv sees [reduced feature, upsampled x, disparity].
    assert dec["iconv4"]["kernel"].shape == (3, 3, 512, 256)
    assert dec["iconv3"]["kernel"].shape == (3, 3, 513, 256)
    assert dec["reduce4"]["kernel"].shape == (1, 1, 2048, 512) and "bias" not in dec["reduce4"]
    assert set(dec["crp2"]) == {f"{k}_pointwise" for k in range(1, 5)}
    assert dec["disp1"]["kernel"].shape == (3, 3, 256, 1)
    pose = _abstract_variables(PoseNet(), (1, 64, 64, 6))["params"]
    assert pose["encoder"]["conv1"]["kernel"].shape == (7, 7, 6, 64)
    assert set(pose["decoder"]) == {"reduce", "conv1", "conv2", "conv3"}
    assert pose["decoder"]["conv1"]["kernel"].shape == (3, 3, 256, 256)


def test_full_size_output_shapes():
    x = jax.ShapeDtypeStruct((2, 192, 640, 3), jnp.float32)

    def shapes(model, x):
        v = _abstract_variables(model, x.shape)
        out = jax.eval_shape(lambda v, x: model.apply(v, x, train=False), v, x)
        return jax.tree_util.tree_map(lambda a: a.shape, out)

    assert shapes(DepthNet(50), x) == tuple((2, 192 // 2**s, 640 // 2**s, 1) for s in (1, 2, 3, 4))
    assert output_shapes(192, 640) == ((96, 320), (48, 160), (24, 80), (12, 40))
    assert output_shapes(192, 640, "monodepth2") == ((192, 640), (96, 320), (48, 160), (24, 80))
    assert shapes(DepthNet(18, "monodepth2"), x) == tuple(
        (2, 192 // 2**s, 640 // 2**s, 1) for s in range(4)
    )
    feats, recon = shapes(FeatureNet(50), x)
    assert feats == tuple(
        (2, 192 // 2 ** (s + 1), 640 // 2 ** (s + 1), c) for s, c in enumerate(encoder_channels(50))
    )
    assert recon == tuple((2, 192 // 2**s, 640 // 2**s, 3) for s in range(4))
    pair = jax.ShapeDtypeStruct((2, 192, 640, 6), jnp.float32)
    assert shapes(PoseNet(18, 2), pair) == ((2, 3), (2, 3))


def test_encoder_channels():
    assert encoder_channels(50) == (64, 256, 512, 1024, 2048)
    assert encoder_channels(18) == (64, 64, 128, 256, 512)
    assert encoder_channels(101, width=8) == (8, 32, 64, 128, 256)


# ------------------------------------------------------------------------------------------------
# torch-style padding, pooling and layer helpers against numpy
# ------------------------------------------------------------------------------------------------


def test_max_pool_pads_with_minus_infinity():
    # All-negative input: zero padding would put 0 on the border, -inf padding must not.
    x = -1.0 - np.random.default_rng(0).random((1, 6, 7, 2)).astype(np.float32)
    got = np.asarray(max_pool_torch(jnp.asarray(x), 3, 2, 1))
    np.testing.assert_array_equal(got, np_max_pool(x, 3, 2, 1))
    assert got.shape == (1, 3, 4, 2)  # floor((6 + 2 - 3)/2) + 1, floor((7 + 2 - 3)/2) + 1
    np.testing.assert_array_equal(
        np.asarray(max_pool_torch(jnp.asarray(x), 5, 1, 2)), np_max_pool(x, 5, 1, 2)
    )


def test_reflect_pad_and_nearest_upsample_by_hand():
    x = jnp.arange(1.0, 4.0).reshape(1, 1, 3, 1) * jnp.ones((1, 2, 1, 1))  # rows [1 2 3], [1 2 3]
    padded = reflect_pad(x, 1)[0, :, :, 0]
    np.testing.assert_array_equal(
        padded[0], [2, 1, 2, 3, 2]
    )  # ReflectionPad2d does not repeat the edge
    assert padded.shape == (4, 5)
    up = upsample_nearest2x(jnp.array([[1.0, 2.0], [3.0, 4.0]]).reshape(1, 2, 2, 1))[0, :, :, 0]
    np.testing.assert_array_equal(up, [[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]])


@pytest.fixture(scope="module")
def tiny_encoder():
    enc = ResNetEncoder(50, 1, normalize_input=False, **TINY)
    return enc, _random_variables(enc, (B, H, W, 3), seed=1)


def _with_random_bn1(variables, seed):
    """Replaces stem BN parameters and running statistics by random positive values."""
    rng = np.random.default_rng(seed)
    c = variables["params"]["bn1"]["scale"].shape[0]
    params = dict(variables["params"])
    stats = dict(variables["batch_stats"])
    params["bn1"] = {
        "scale": jnp.asarray(rng.uniform(0.5, 1.5, c), jnp.float32),
        "bias": jnp.asarray(rng.normal(0, 0.1, c), jnp.float32),
    }
    stats["bn1"] = {
        "mean": jnp.asarray(rng.normal(0, 0.1, c), jnp.float32),
        "var": jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32),
    }
    return {"params": params, "batch_stats": stats}


def test_stem_matches_numpy_stride2_pad3_conv_and_eval_batchnorm(tiny_encoder):
    enc, variables = tiny_encoder
    v = _with_random_bn1(variables, 0)
    x = np.random.default_rng(1).random((1, 10, 14, 3)).astype(np.float32)
    got = np.asarray(enc.apply(v, jnp.asarray(x), train=False, method=ResNetEncoder.stem))
    kernel = np.asarray(v["params"]["conv1"]["kernel"], np.float64)
    y = np_conv2d(x.astype(np.float64), kernel, 2, 3)
    bn, st = v["params"]["bn1"], v["batch_stats"]["bn1"]
    expected = np.maximum(
        (y - st["mean"]) / np.sqrt(np.asarray(st["var"]) + 1e-5) * bn["scale"] + bn["bias"], 0
    )
    assert got.shape == (1, 5, 7, 8)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)


def test_train_mode_batchnorm_uses_batch_statistics_and_momentum_0_1(tiny_encoder):
    enc, variables = tiny_encoder
    v = _with_random_bn1(variables, 2)
    x = np.random.default_rng(3).random((2, 8, 12, 3)).astype(np.float32)
    got, updates = enc.apply(
        v, jnp.asarray(x), train=True, mutable=["batch_stats"], method=ResNetEncoder.stem
    )
    y = np_conv2d(
        x.astype(np.float64), np.asarray(v["params"]["conv1"]["kernel"], np.float64), 2, 3
    )
    mu, var = y.mean(axis=(0, 1, 2)), y.var(axis=(0, 1, 2))
    bn, old = v["params"]["bn1"], v["batch_stats"]["bn1"]
    expected = np.maximum((y - mu) / np.sqrt(var + 1e-5) * bn["scale"] + bn["bias"], 0)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-3, atol=1e-4)
    new = updates["batch_stats"]["bn1"]
    np.testing.assert_allclose(
        new["mean"], 0.9 * np.asarray(old["mean"]) + 0.1 * mu, rtol=1e-4, atol=1e-6
    )
    # torch's running average takes the unbiased variance
    unbiased = y.var(axis=(0, 1, 2), ddof=1)
    np.testing.assert_allclose(
        new["var"], 0.9 * np.asarray(old["var"]) + 0.1 * unbiased, rtol=1e-4, atol=1e-6
    )


def test_crp_block_matches_numpy():
    x = np.random.default_rng(4).normal(size=(1, 5, 6, 3)).astype(np.float32)
    block = CRPBlock(3, stages=4)
    v = block.init(KEY, jnp.asarray(x))
    got = np.asarray(block.apply(v, jnp.asarray(x)))
    out, top = x.astype(np.float64), x.astype(np.float64)
    for k in range(1, 5):
        w = np.asarray(v["params"][f"{k}_pointwise"]["kernel"], np.float64)[0, 0]
        top = np.einsum("bhwc,co->bhwo", np_max_pool(top, 5, 1, 2), w)
        out = out + top
    np.testing.assert_allclose(got, out, rtol=1e-4, atol=1e-5)


class _OneConv(nn.Module):
    @nn.compact
    def __call__(self, x):
        return conv(x, 64, 3, name="c", dtype=jnp.float32)


def test_decoder_conv_default_init_matches_torch_bounds():
    x = jnp.zeros((1, 4, 4, 24))
    p = _OneConv().init(KEY, x)["params"]["c"]
    k, b = np.asarray(p["kernel"]), np.asarray(p["bias"])
    assert k.shape == (3, 3, 24, 64) and b.shape == (64,)
    bound = 1 / np.sqrt(9 * 24)  # torch: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = 9*Cin
    for a in (k, b):
        assert np.abs(a).max() <= bound and np.abs(a).max() > 0.9 * bound
        np.testing.assert_allclose(
            a.std(), bound / np.sqrt(3), rtol=0.3
        )  # std of U(-c, c) is c/sqrt(3)


# ------------------------------------------------------------------------------------------------
# test-sized networks, compiled once
# ------------------------------------------------------------------------------------------------

# The test nets are tiny: XLA's backend optimisations cost more compile time than they save.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


class Compiled:
    """A model with its variables and jitted eval / train applies.

    eval(v, x) -> (outputs, encoder features captured from the `encoder` submodule, batch_stats
      after the call, which must equal the input ones);
    train(v, x, dropout_key) -> (outputs, {'batch_stats': updated}).
    """

    def __init__(self, model, shape, seed=0):
        self.model = model
        self.variables = _random_variables(model, shape, seed)

        def evaluate(v, x):
            out, state = model.apply(
                v,
                x,
                train=False,
                mutable=["intermediates", "batch_stats"],
                capture_intermediates=lambda m, _: m.name == "encoder",
            )
            return out, state["intermediates"]["encoder"]["__call__"][0], state["batch_stats"]

        self.eval = fast_jit(evaluate)
        self.train = fast_jit(
            lambda v, x, k: model.apply(
                v, x, train=True, rngs={"dropout": k}, mutable=["batch_stats"]
            )
        )


@pytest.fixture(scope="module")
def depth_tiny():
    return Compiled(DepthNet(50, "featdepth", decoder_channels=16, **TINY), (B, H, W, 3))


@pytest.fixture(scope="module")
def feature_tiny():
    return Compiled(FeatureNet(50, decoder_channels=(4, 4, 8, 8, 16), **TINY), (B, H, W, 3))


@pytest.fixture(scope="module")
def pose_tiny():
    return Compiled(PoseNet(18, 2, decoder_channels=16, **TINY), (B, 32, 96, 6))


def test_depth_net_featdepth_outputs(depth_tiny):
    x = _images(5)
    disps, _, _ = depth_tiny.eval(depth_tiny.variables, x)
    assert [d.shape for d in disps] == [(B, H // 2**s, W // 2**s, 1) for s in (1, 2, 3, 4)]
    for d in disps:
        assert d.dtype == jnp.float32
        assert bool(jnp.all((d > 0) & (d < 1)))


def test_depth_net_normalises_its_input(depth_tiny):
    x = _images(6)
    v = depth_tiny.variables
    _, feats, _ = depth_tiny.eval(v, x)
    plain = ResNetEncoder(50, 1, normalize_input=False, **TINY)
    enc_vars = {"params": v["params"]["encoder"], "batch_stats": v["batch_stats"]["encoder"]}
    ref = plain.apply(enc_vars, (x - 0.45) / 0.225, train=False, method=ResNetEncoder.stem)
    np.testing.assert_allclose(feats[0], ref, rtol=1e-4, atol=1e-5)


def test_dropout_only_in_train_mode(depth_tiny):
    x = _images(7)
    v = depth_tiny.variables
    (e1, _, _), (e2, _, _) = (
        depth_tiny.eval(v, x),
        depth_tiny.eval(v, x),
    )  # no dropout rng needed in eval
    for a, b in zip(e1, e2):
        np.testing.assert_array_equal(a, b)
    (t1, _), (t1b, _), (t2, _) = (depth_tiny.train(v, x, jax.random.key(k)) for k in (1, 1, 2))
    # Same batch => same batch statistics; only the dropout masks differ between keys 1 and 2.
    for a, b in zip(t1, t1b):
        np.testing.assert_array_equal(a, b)
    assert all(float(jnp.max(jnp.abs(a - b))) > 1e-4 for a, b in zip(t1, t2))


def test_batch_stats_update_only_in_train_mode(depth_tiny):
    x = _images(8)
    v = depth_tiny.variables
    _, train_upd = depth_tiny.train(v, x, jax.random.key(0))
    _, _, eval_stats = depth_tiny.eval(v, x)
    changed = jax.tree_util.tree_map(
        lambda a, b: bool(jnp.any(a != b)), train_upd["batch_stats"], v["batch_stats"]
    )
    assert all(jax.tree_util.tree_leaves(changed))
    same = jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), eval_stats, v["batch_stats"])
    assert all(jax.tree_util.tree_leaves(same))


def test_feature_net_outputs_and_phi(feature_tiny):
    x = _images(9)
    v = feature_tiny.variables
    (feats, recon), _, _ = feature_tiny.eval(v, x)
    assert [f.shape for f in feats] == [
        (B, H // 2 ** (s + 1), W // 2 ** (s + 1), c) for s, c in enumerate(encoder_channels(50, 8))
    ]
    assert [r.shape for r in recon] == [(B, H // 2**s, W // 2**s, 3) for s in range(4)]
    assert all(bool(jnp.all((r > 0) & (r < 1))) for r in recon)
    phi = feature_tiny.model.apply(v, x, method=FeatureNet.features)
    np.testing.assert_allclose(phi, feats[0], rtol=1e-5, atol=1e-6)
    # train=True is passed through to the stem's BatchNorm (batch statistics, updated stats).
    phi_t, upd = feature_tiny.model.apply(
        v, x, True, mutable=["batch_stats"], method=FeatureNet.features
    )
    enc_vars = {"params": v["params"]["encoder"], "batch_stats": v["batch_stats"]["encoder"]}
    ref_t, _ = ResNetEncoder(50, 1, **TINY).apply(
        enc_vars, x, True, mutable=["batch_stats"], method=ResNetEncoder.stem
    )
    np.testing.assert_allclose(phi_t, ref_t, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(phi_t - phi))) > 1e-4  # eval (running stats) differs from train
    new, old = upd["batch_stats"]["encoder"], v["batch_stats"]["encoder"]
    assert bool(jnp.all(new["bn1"]["mean"] != old["bn1"]["mean"]))
    assert bool(
        jnp.all(new["layer1_0"]["bn1"]["mean"] == old["layer1_0"]["bn1"]["mean"])
    )  # only the stem ran


def test_feature_net_has_no_input_normalisation(feature_tiny):
    v = feature_tiny.variables
    x = _images(10)
    enc_vars = {"params": v["params"]["encoder"], "batch_stats": v["batch_stats"]["encoder"]}
    ref = ResNetEncoder(50, 1, normalize_input=False, **TINY).apply(
        enc_vars, x, method=ResNetEncoder.stem
    )
    np.testing.assert_allclose(
        feature_tiny.model.apply(v, x, method=FeatureNet.features), ref, rtol=1e-5, atol=1e-6
    )


def test_pose_net_outputs_and_scaling(pose_tiny):
    pair = _images(11, (B, 32, 96, 6))
    v = pose_tiny.variables
    (axis, trans), _, _ = pose_tiny.eval(v, pair)
    assert axis.shape == trans.shape == (B, 3) and axis.dtype == jnp.float32
    # Zero kernel in the last 1x1 conv: every pixel outputs the bias, so pose = 0.01 * bias.
    bias = jnp.arange(1.0, 7.0)
    params = jax.tree_util.tree_map(lambda a: a, v["params"])
    params["decoder"]["conv3"] = {
        "kernel": jnp.zeros_like(params["decoder"]["conv3"]["kernel"]),
        "bias": bias,
    }
    (axis0, trans0), _, _ = pose_tiny.eval(
        {"params": params, "batch_stats": v["batch_stats"]}, pair
    )
    np.testing.assert_allclose(axis0, np.tile([0.01, 0.02, 0.03], (B, 1)), rtol=1e-6)
    np.testing.assert_allclose(trans0, np.tile([0.04, 0.05, 0.06], (B, 1)), rtol=1e-6)


def test_resnet18_encoder_depth_net_and_monodepth2_decoder():
    x = _images(12)
    for decoder, first in (("featdepth", 1), ("monodepth2", 0)):
        model = DepthNet(
            18, decoder, decoder_channels=16 if decoder == "featdepth" else (4, 4, 8, 8, 16), **TINY
        )
        v = jax.eval_shape(lambda x: model.init(KEY, x, train=False), x)
        assert v["params"]["encoder"]["layer1_0"].keys() == {
            "conv1",
            "bn1",
            "conv2",
            "bn2",
        }  # basic block
        out = jax.eval_shape(lambda v, x: model.apply(v, x, train=False), v, x)
        assert [d.shape for d in out] == [
            (B, H // 2**s, W // 2**s, 1) for s in range(first, first + 4)
        ]
    # Run the Monodepth2 variant once for real: finite sigmoid outputs.
    model = DepthNet(18, "monodepth2", decoder_channels=(4, 4, 8, 8, 16), **TINY)
    v = _random_variables(model, x.shape)
    out = fast_jit(lambda v, x: model.apply(v, x, train=False))(v, x)
    assert all(bool(jnp.all((d > 0) & (d < 1))) for d in out)


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "model, shape, fragment",
    [
        (DepthNet(50, **TINY), (1, 64, 96, 4), "expected 3 input channels"),
        (DepthNet(50, **TINY), (1, 80, 96, 3), "H=80"),
        (DepthNet(50, **TINY), (1, 32, 96, 3), "at least 64"),
        (DepthNet(50, **TINY), (64, 96, 3), "expected images of shape"),
        (FeatureNet(50, **TINY), (1, 64, 100, 3), "W=100"),
        (PoseNet(18, 2, **TINY), (1, 64, 96, 3), "expected 6 input channels"),
        (DepthNet(50, "dense", **TINY), (1, 64, 96, 3), "decoder must be one of"),
    ],
)
def test_bad_input_raises_value_error(model, shape, fragment):
    x = jax.ShapeDtypeStruct(shape, jnp.float32)
    with pytest.raises(ValueError, match=fragment) as info:
        jax.eval_shape(lambda x: model.init(KEY, x, train=False), x)
    if "decoder must" not in fragment:
        assert str(tuple(shape)) in str(info.value)  # names the shape that was given


def test_bad_encoder_depth_raises():
    with pytest.raises(ValueError, match="num_layers=20"):
        encoder_channels(20)


# ------------------------------------------------------------------------------------------------
# bfloat16 compute
# ------------------------------------------------------------------------------------------------


def test_bf16_compute_float32_params_close_outputs(depth_tiny):
    x = _images(13)
    model16 = DepthNet(50, "featdepth", dtype=jnp.bfloat16, decoder_channels=16, **TINY)
    v16 = _abstract_variables(model16, x.shape)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(v16))
    # Same parameters as the float32 fixture, so the outputs must agree up to bf16 rounding.
    v = depth_tiny.variables
    wanted = lambda m, _: m.name in ("encoder", "iconv3")  # noqa: E731
    out16, inter = fast_jit(
        lambda v, x: model16.apply(
            v, x, train=False, capture_intermediates=wanted, mutable=["intermediates"]
        )
    )(v, x)
    out32, _, _ = depth_tiny.eval(v, x)
    for a, b in zip(out16, out32):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, atol=3e-2)
        assert float(jnp.max(jnp.abs(a - b))) > 0  # bf16 really was used
    inter = inter["intermediates"]
    assert inter["decoder"]["iconv3"]["__call__"][0].dtype == jnp.bfloat16
    assert all(f.dtype == jnp.bfloat16 for f in inter["encoder"]["__call__"][0])
