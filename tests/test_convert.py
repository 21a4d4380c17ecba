"""Weight import (fmdepth_jax.weights.convert) checked against PyTorch reference modules.

The parity tests build the reference networks in PyTorch (tests/torch_reference.py: same module
names, hence the same state-dict keys as the FeatDepth / Monodepth2 / torchvision checkpoints),
give them random weights and non-trivial BatchNorm statistics, convert their state dicts and
require our Flax models to reproduce every output (all disparity scales, reconstructions,
features, pose vectors) to rtol 1e-4, in eval mode and in train mode.

Train mode: BatchNorm uses batch statistics in both frameworks; dropout (only in the FeatDepth
depth decoder) is disabled on both sides, p=0 in torch and nn.Dropout intercepted to the identity
in Flax, so the whole DepthNet is still the module under test. Updated running statistics are
compared directly against torch's, variances included (both average the unbiased batch variance,
0.9 v + 0.1 * s2 * n/(n-1); the factor is large at these tiny sizes, n = 8 values per channel in
layer4, so a biased update would fail).

Tests that need torch skip without it; the .safetensors / .npz tests do not need it.
"""

from __future__ import annotations

import copy
import logging
import os
import pathlib
import subprocess
import sys

import flax.linen as nn
import jax
import numpy as np
import pytest

from fmdepth_jax.models import DepthNet, FeatureNet, PoseNet, ResNetEncoder
from fmdepth_jax.weights import convert as C
from fmdepth_jax.weights.convert.mapping import _flatten, _torch_shape

B, H, W = 2, 64, 64
RTOL = 1e-4
REPO = pathlib.Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# helpers


def flat(tree, prefix=()):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict) or hasattr(v, "items"):
            out.update(flat(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = np.asarray(v)
    return out


def assert_close(actual, expected, what, rtol=RTOL):
    """rtol 1e-4 with an absolute floor of 1e-5 of the largest |expected| (for values near 0)."""
    actual = np.asarray(actual, np.float64)
    expected = np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, (
        f"{what}: shape {actual.shape} vs reference {expected.shape}"
    )
    np.testing.assert_allclose(
        actual, expected, rtol=rtol, atol=1e-5 * np.abs(expected).max(), err_msg=what
    )


def assert_trees_close(actual, expected, what, rtol=RTOL):
    fa, fe = flat(actual), flat(expected)
    assert fa.keys() == fe.keys(), f"{what}: leaves differ: {sorted(set(fa) ^ set(fe))[:5]}"
    for path in fe:
        assert_close(fa[path], fe[path], f"{what} {'/'.join(path)}", rtol)


def skip_dropout(next_fun, args, kwargs, context):
    """nn.intercept_methods hook: every flax nn.Dropout call returns its input unchanged."""
    if isinstance(context.module, nn.Dropout) and context.method_name == "__call__":
        return args[0]
    return next_fun(*args, **kwargs)


_JITTED = {}
# Compile time dominates these tests on a shared 2-core CPU; XLA's backend optimisations buy
# nothing for one forward pass at 64x64 (the numerics are the same operations, unfused).
_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def flax_apply(model, variables, x, *, train, method=None):
    """Jitted model.apply (compiled once per model/mode); train=True returns
    (outputs, updated batch_stats) with dropout disabled."""
    key = (repr(model), train, getattr(method, "__name__", None))
    if key not in _JITTED:

        def f(v, x):
            if not train:
                return model.apply(v, x, train=False, method=method)
            with nn.intercept_methods(skip_dropout):
                out, updates = model.apply(v, x, train=True, mutable=["batch_stats"])
            return out, updates["batch_stats"]

        _JITTED[key] = jax.jit(f, compiler_options=_COMPILER_OPTIONS)
    return jax.device_get(_JITTED[key](variables, x))


def torch_train_run(R, model, run):
    """run(copy) in train mode with dropout p=0 on a deep copy of `model`.

    Returns (outputs, state dict after the update, {bn module name: values per channel n}).
    """
    import torch

    trained = copy.deepcopy(model).train()
    for m in trained.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    box = {}

    def go(mod):
        with torch.no_grad():
            box["out"] = run(mod)

    counts = R.batchnorm_sample_counts(trained, go)
    return box["out"], trained.state_dict(), counts


def torch_running_stats(new_sd):
    """torch's updated state dict as numpy arrays."""
    return {k: v.detach().numpy().copy() for k, v in new_sd.items()}


def numpy_sd(module):
    return {k: v.detach().numpy() for k, v in module.state_dict().items()}


# ------------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def R():
    """tests/torch_reference.py (skips the test without torch)."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(2)  # the machine is shared
    torch.manual_seed(0)
    import torch_reference

    return torch_reference


@pytest.fixture(scope="module")
def images():
    return np.random.RandomState(1).rand(B, H, W, 3).astype(np.float32)


@pytest.fixture(scope="module")
def pairs():
    return np.random.RandomState(2).rand(B, H, W, 6).astype(np.float32)


def _calibration(mod):
    import torch

    g = torch.Generator().manual_seed(7)
    outs = [
        mod.depth(torch.rand(B, 3, H, W, generator=g)),
        mod.pose(torch.rand(B, 6, H, W, generator=g)),
    ]
    if hasattr(mod, "extractor"):
        outs.append(mod.extractor(torch.rand(B, 3, H, W, generator=g)))
    return outs


@pytest.fixture(scope="module")
def featdepth18(R):
    """mono_fm-layout torch model (ResNet-18 depth and pose, with extractor), eval mode."""
    model = R.FeatDepthModel(18, 18, with_extractor=True).eval()
    R.randomize_batchnorm_(model, _calibration, seed=3)
    return model


@pytest.fixture(scope="module")
def featdepth18_vars(featdepth18):
    """Converted through a DataParallel-style mmcv checkpoint dict (state_dict container, module. prefix)."""
    ckpt = {
        "meta": {"epoch": 3, "config": "cfg_kitti_fm"},
        "optimizer": {"state": {}},
        "state_dict": {"module." + k: v for k, v in featdepth18.state_dict().items()},
    }
    return C.featdepth_checkpoint_to_flax(C.unwrap_state_dict(ckpt))


@pytest.fixture(scope="module")
def autoencoder18(R):
    model = R.AutoencoderModel(18).eval()
    R.randomize_batchnorm_(model, lambda m: m(R.torch.rand(B, 3, H, W)), seed=4)
    return model


# ------------------------------------------------------------------------------------------------
# parity: FeatDepth depth net


def test_featdepth_depthnet_matches_reference_in_eval_mode(
    R, featdepth18, featdepth18_vars, images
):
    import torch

    with torch.no_grad():
        ref = [R.to_nhwc(d) for d in featdepth18.depth(R.to_nchw(images))]
    model = DepthNet(num_layers=18, decoder="featdepth")
    out = flax_apply(model, featdepth18_vars["depth"], images, train=False)
    assert [o.shape for o in out] == [
        (B, H // 2, W // 2, 1),
        (B, H // 4, W // 4, 1),
        (B, H // 8, W // 8, 1),
        (B, H // 16, W // 16, 1),
    ]
    for s, (o, r) in enumerate(zip(out, ref)):
        assert r.std() > 1e-4, (
            f"scale {s}: reference output is constant, the comparison would prove nothing"
        )
        assert_close(o, r, f"disparity scale {s}")

    # The comparison is sensitive: the same weights with each 3x3 kernel's spatial axes swapped
    # (a plausible layout bug) miss the reference by far more than the tolerance.
    wrong = jax.tree_util.tree_map(
        lambda a: np.swapaxes(a, 0, 1) if a.ndim == 4 and a.shape[0] == 3 else a,
        featdepth18_vars["depth"],
    )
    bad = flax_apply(model, wrong, images, train=False)
    assert max(np.abs(b - r).max() / np.abs(r).max() for b, r in zip(bad, ref)) > 100 * RTOL


def test_featdepth_depthnet_matches_reference_in_train_mode(
    R, featdepth18, featdepth18_vars, images
):
    ref, new_sd, counts = torch_train_run(R, featdepth18, lambda m: m.depth(R.to_nchw(images)))
    out, new_stats = flax_apply(
        DepthNet(num_layers=18), featdepth18_vars["depth"], images, train=True
    )
    for s, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"train-mode disparity scale {s}")
    assert (
        len([k for k in counts if k.startswith("DepthEncoder.")]) == 20
    )  # every BN of the ResNet-18 ran
    expected = C.featdepth_checkpoint_to_flax(torch_running_stats(new_sd))["depth"]["batch_stats"]
    assert_trees_close(new_stats, expected, "updated batch_stats")
    # ... and the statistics did move (the check above is not comparing the old values).
    old = flat(featdepth18_vars["depth"]["batch_stats"])
    assert all(np.abs(flat(new_stats)[p] - old[p]).max() > 1e-4 for p in old)


def test_pose_net_matches_reference_in_eval_and_train_mode(R, featdepth18, featdepth18_vars, pairs):
    import torch

    model = PoseNet(num_layers=18, num_input_images=2)
    with torch.no_grad():
        ref = featdepth18.pose(R.to_nchw(pairs))
    out = flax_apply(model, featdepth18_vars["pose"], pairs, train=False)
    for name, o, r in zip(("axis_angle", "translation"), out, ref):
        assert o.shape == (B, 3)
        assert r.numpy().std() > 0
        assert_close(o, r.numpy(), f"eval {name}")

    ref, new_sd, counts = torch_train_run(R, featdepth18, lambda m: m.pose(R.to_nchw(pairs)))
    out, new_stats = flax_apply(model, featdepth18_vars["pose"], pairs, train=True)
    for name, o, r in zip(("axis_angle", "translation"), out, ref):
        assert_close(o, r.numpy(), f"train {name}")
    expected = C.featdepth_checkpoint_to_flax(torch_running_stats(new_sd))["pose"]["batch_stats"]
    assert_trees_close(new_stats, expected, "pose updated batch_stats")


def test_extractor_gives_the_reference_feature_metric_features(
    R, featdepth18, featdepth18_vars, images
):
    import torch

    with torch.no_grad():
        ref = R.to_nhwc(featdepth18.extractor(R.to_nchw(images))[0])
    phi = flax_apply(
        FeatureNet(num_layers=18),
        featdepth18_vars["extractor"],
        images,
        train=False,
        method=FeatureNet.features,
    )
    assert phi.shape == (B, H // 2, W // 2, 64)
    assert_close(phi, ref, "phi = relu(bn1(conv1(x)))")


@pytest.fixture(scope="module")
def monodepth2_18(R):
    """Baseline layout: ResNet-18 DepthEncoder + Monodepth2 DepthDecoder; (torch model, converted vars)."""
    ref_model = R.FeatDepthModel(18, 18, decoder="monodepth2").eval()
    R.randomize_batchnorm_(ref_model, _calibration, seed=5)
    return ref_model, C.featdepth_checkpoint_to_flax(ref_model.state_dict())


def test_monodepth2_decoder_matches_reference_in_eval_mode(R, monodepth2_18, images):
    import torch

    ref_model, variables = monodepth2_18
    model = DepthNet(num_layers=18, decoder="monodepth2")
    with torch.no_grad():
        ref = ref_model.depth(R.to_nchw(images))
    out = flax_apply(model, variables["depth"], images, train=False)
    assert [o.shape[1] for o in out] == [H, H // 2, H // 4, H // 8]
    for s, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"monodepth2 disparity scale {s}")


def test_monodepth2_decoder_matches_reference_in_train_mode(R, monodepth2_18, images):
    ref_model, variables = monodepth2_18
    model = DepthNet(num_layers=18, decoder="monodepth2")
    ref, new_sd, counts = torch_train_run(R, ref_model, lambda m: m.depth(R.to_nchw(images)))
    out, new_stats = flax_apply(model, variables["depth"], images, train=True)
    for s, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"train-mode monodepth2 disparity scale {s}")
    expected = C.featdepth_checkpoint_to_flax(torch_running_stats(new_sd))["depth"]["batch_stats"]
    assert_trees_close(new_stats, expected, "monodepth2 updated batch_stats")


# ------------------------------------------------------------------------------------------------
# parity: auto-encoder (FeatureNet)


def _check_autoencoder(R, out, ref):
    (features, recs), (ref_features, ref_recs) = out, ref
    assert len(features) == 5 and len(recs) == 4
    for i, (f, r) in enumerate(zip(features, ref_features)):
        assert_close(f, R.to_nhwc(r), f"feature f{i}")
    for s, (o, r) in enumerate(zip(recs, ref_recs)):
        assert o.shape == (B, H >> s, W >> s, 3)
        assert_close(o, R.to_nhwc(r), f"reconstruction scale {s}")


def test_feature_net_matches_reference_autoencoder_in_eval_mode(R, autoencoder18, images):
    import torch

    ckpt = {"state_dict": autoencoder18.state_dict()}
    variables = C.autoencoder_checkpoint_to_flax(C.unwrap_state_dict(ckpt))
    with torch.no_grad():
        ref = autoencoder18(R.to_nchw(images))
    _check_autoencoder(
        R, flax_apply(FeatureNet(num_layers=18), variables, images, train=False), ref
    )


def test_feature_net_matches_reference_autoencoder_in_train_mode(R, autoencoder18, images):
    variables = C.autoencoder_checkpoint_to_flax(autoencoder18.state_dict())
    ref, new_sd, counts = torch_train_run(R, autoencoder18, lambda m: m(R.to_nchw(images)))
    out, new_stats = flax_apply(FeatureNet(num_layers=18), variables, images, train=True)
    _check_autoencoder(R, out, ref)
    expected = C.autoencoder_checkpoint_to_flax(torch_running_stats(new_sd))["batch_stats"]
    assert_trees_close(new_stats, expected, "auto-encoder updated batch_stats")


def test_joint_checkpoint_also_yields_the_feature_net(R, featdepth18, autoencoder18):
    """mono_fm_joint: DepthEncoder/... plus Encoder/Decoder -> 'feature' = the auto-encoder's variables."""
    sd = {**featdepth18.state_dict(), **autoencoder18.state_dict()}
    del_keys = [k for k in sd if k.startswith("extractor.")]
    for k in del_keys:
        del sd[k]
    out = C.featdepth_checkpoint_to_flax(sd)
    assert set(out) == {"depth", "pose", "feature"}
    assert_trees_close(
        out["feature"], C.autoencoder_checkpoint_to_flax(autoencoder18.state_dict()), "feature"
    )


# ------------------------------------------------------------------------------------------------
# parity: ResNet-50 (the paper's depth and feature encoders)


@pytest.mark.slow
def test_resnet50_featdepth_depthnet_matches_reference_eval_and_train(R, images):
    import torch

    ref_model = R.FeatDepthModel(50, 18).eval()
    R.randomize_batchnorm_(ref_model, _calibration, seed=6)
    variables = C.featdepth_checkpoint_to_flax(ref_model.state_dict(), depth_num_layers=50)["depth"]
    model = DepthNet(num_layers=50)
    with torch.no_grad():
        ref = ref_model.depth(R.to_nchw(images))
    out = flax_apply(model, variables, images, train=False)
    for s, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"ResNet-50 disparity scale {s}")

    ref, new_sd, counts = torch_train_run(R, ref_model, lambda m: m.depth(R.to_nchw(images)))
    out, new_stats = flax_apply(model, variables, images, train=True)
    for s, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"train-mode ResNet-50 disparity scale {s}")
    expected = C.featdepth_checkpoint_to_flax(torch_running_stats(new_sd))["depth"]["batch_stats"]
    # 3e-4: the batch variance is E[x^2] - mean^2 in float32 (flax's formula), whose relative error
    # grows as mean^2 / variance, large for a few of layer4's 2048 channels; the biased update that
    # this guards against is 1/7 off there in the batch's share (8 values per channel)
    assert_trees_close(new_stats, expected, "ResNet-50 updated batch_stats", rtol=3e-4)


# ------------------------------------------------------------------------------------------------
# torchvision ResNets, conv1 tiling, linear layers


def _torch_resnet_features(resnet, x):
    f0 = resnet.relu(resnet.bn1(resnet.conv1(x)))
    f1 = resnet.layer1(resnet.maxpool(f0))
    f2 = resnet.layer2(f1)
    f3 = resnet.layer3(f2)
    return [f0, f1, f2, f3, resnet.layer4(f3)]


@pytest.fixture(scope="module")
def imagenet18(R):
    """A torchvision-layout ResNet-18 (with fc) standing in for the ImageNet weights."""
    resnet = R.ResNet(18).eval()
    R.randomize_batchnorm_(
        resnet, lambda m: _torch_resnet_features(m, R.torch.rand(B, 3, H, W)), seed=8
    )
    return resnet


def test_torchvision_resnet_converts_to_our_encoder(R, imagenet18, images, caplog):
    import torch

    with caplog.at_level(logging.INFO, logger=C.__name__):
        variables = C.torchvision_resnet_to_flax(imagenet18.state_dict())
    assert "fc.weight" in caplog.text  # dropped (unused by design), and said so
    with torch.no_grad():
        ref = _torch_resnet_features(imagenet18, R.to_nchw(images))
    out = flax_apply(ResNetEncoder(18), variables, images, train=False)
    for i, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"encoder feature f{i}")


def test_pose_conv1_is_the_imagenet_kernel_tiled_and_halved(R, imagenet18, images):
    import torch

    variables = C.torchvision_resnet_to_flax(imagenet18.state_dict(), num_input_images=2)
    w = imagenet18.conv1.weight.detach().numpy()  # [64, 3, 7, 7]
    k = variables["params"]["conv1"]["kernel"]  # [7, 7, 6, 64]
    assert k.shape == (7, 7, 6, 64)
    for c in range(6):  # input channel c of the pair sees ImageNet channel c % 3, halved
        np.testing.assert_array_equal(k[:, :, c, :], w[:, c % 3].transpose(1, 2, 0) / 2)
    # Behaviour: the same image twice gives the ImageNet network's features.
    with torch.no_grad():
        ref = _torch_resnet_features(imagenet18, R.to_nchw(images))
    out = flax_apply(
        ResNetEncoder(18, num_input_images=2),
        variables,
        np.concatenate([images, images], axis=-1),
        train=False,
    )
    for i, (o, r) in enumerate(zip(out, ref)):
        assert_close(o, R.to_nhwc(r), f"pair-of-identical-images feature f{i}")


def test_linear_weights_are_transposed(R):
    import torch

    lin = torch.nn.Linear(5, 4)
    x = np.random.RandomState(3).randn(3, 5).astype(np.float32)
    template = jax.eval_shape(lambda x: nn.Dense(4).init(jax.random.PRNGKey(0), x), x)
    mapping = C.mapping_for(template, {"": ("", lambda path: "fc")})
    assert mapping["fc.weight"].transform == "linear"
    variables = C.load_into(template, {f"fc.{k}": v for k, v in numpy_sd(lin).items()}, mapping)
    with torch.no_grad():
        ref = lin(torch.from_numpy(x)).numpy()
    assert_close(nn.Dense(4).apply(variables, x), ref, "Dense vs Linear")


# ------------------------------------------------------------------------------------------------
# errors: every key accounted for


def _sd18(featdepth18):
    return {k: v.detach().numpy() for k, v in featdepth18.state_dict().items()}


def test_missing_key_is_named_with_its_expected_shape(featdepth18):
    sd = _sd18(featdepth18)
    del sd["DepthDecoder.crp3.0.2_pointwise.conv.weight"]
    with pytest.raises(C.ConversionError) as e:
        C.featdepth_checkpoint_to_flax(sd)
    msg = str(e.value)
    assert "missing keys (1)" in msg
    assert "DepthDecoder.crp3.0.2_pointwise.conv.weight" in msg and "(256, 256, 1, 1)" in msg


def test_unexpected_key_raises_unless_ignored(featdepth18, caplog):
    sd = _sd18(featdepth18)
    sd["DepthDecoder.extra_head.conv.weight"] = np.zeros((1, 256, 3, 3), np.float32)
    sd["DepthEncoder.encoder.layer9.0.bn1.num_batches_tracked"] = np.array(5)
    with pytest.raises(C.ConversionError) as e:
        C.featdepth_checkpoint_to_flax(sd)
    msg = str(e.value)
    assert (
        "unexpected keys (2;" in msg and "DepthDecoder.extra_head.conv.weight (1, 256, 3, 3)" in msg
    )
    assert "layer9.0.bn1.num_batches_tracked" in msg  # a counter of no loaded BatchNorm is an extra
    assert "ignore_extras" in msg
    with caplog.at_level(logging.WARNING, logger=C.__name__):
        out = C.featdepth_checkpoint_to_flax(sd, ignore_extras=True)
    assert "DepthDecoder.extra_head.conv.weight" in caplog.text
    assert set(out) == {"depth", "pose", "extractor"}


def test_unknown_top_level_module_raises(featdepth18):
    sd = _sd18(featdepth18)
    sd["Discriminator.conv.weight"] = np.zeros((2, 2, 1, 1), np.float32)
    with pytest.raises(
        C.ConversionError, match=r"outside the known FeatDepth modules: Discriminator\.conv\.weight"
    ):
        C.featdepth_checkpoint_to_flax(sd)


def test_misshaped_key_reports_expected_and_actual_shape(featdepth18):
    sd = _sd18(featdepth18)
    sd["DepthDecoder.iconv3.conv.weight"] = np.zeros((256, 257, 3, 3), np.float32)
    sd["PoseEncoder.encoder.bn1.running_var"] = np.ones((32,), np.float32)
    with pytest.raises(C.ConversionError) as e:
        C.featdepth_checkpoint_to_flax(sd)
    msg = str(e.value)
    assert "DepthDecoder.iconv3.conv.weight: expected torch shape (256, 513, 3, 3)" in msg
    assert "got (256, 257, 3, 3)" in msg
    # The pose net is converted after the depth net: fix the depth error and the pose one shows.
    sd["DepthDecoder.iconv3.conv.weight"] = featdepth18.state_dict()[
        "DepthDecoder.iconv3.conv.weight"
    ].numpy()
    with pytest.raises(
        C.ConversionError,
        match=r"PoseEncoder\.encoder\.bn1\.running_var: expected torch shape "
        r"\(64,\).*got \(32,\)",
    ):
        C.featdepth_checkpoint_to_flax(sd)


def test_other_architecture_is_recognised_and_named(R, imagenet18, featdepth18):
    with pytest.raises(C.ConversionError) as e:
        C.torchvision_resnet_to_flax(imagenet18.state_dict(), num_layers=50)
    msg = str(e.value)
    assert "ResNet-18" in msg and "basic blocks 2-2-2-2" in msg and "ResNet-50 was expected" in msg
    assert "num_layers=18" in msg
    with pytest.raises(
        C.ConversionError, match=r"DepthEncoder looks like ResNet-18 .* ResNet-50 was expected"
    ):
        C.featdepth_checkpoint_to_flax(featdepth18.state_dict(), depth_num_layers=50)
    r34 = R.ResNet(34)
    with pytest.raises(C.ConversionError, match=r"ResNet-34 \(basic blocks 3-4-6-3"):
        C.torchvision_resnet_to_flax(r34.state_dict(), num_layers=50)
    # The generic loader, given a template of another depth, says so too (besides listing the keys).
    template = C.encoder_template(50)
    mapping = C.mapping_for(template, {"": ("", C.resnet_module_name)})
    with pytest.raises(
        C.ConversionError,
        match=r"looks like ResNet-18 \(basic .*the model has ResNet-50 "
        r"\(bottleneck blocks 3-4-6-3",
    ):
        C.load_into(template, numpy_sd(imagenet18), mapping, drop=lambda k: k.startswith("fc."))
    bottleneck50 = C.resnet_layout(R.ResNet(50).state_dict())
    assert (bottleneck50.num_layers, bottleneck50.block, bottleneck50.stage_sizes) == (
        50,
        "bottleneck",
        (3, 4, 6, 3),
    )


def test_checkpoint_kinds_are_told_apart(featdepth18, autoencoder18, imagenet18):
    with pytest.raises(C.ConversionError, match="looks like an auto-encoder checkpoint"):
        C.featdepth_checkpoint_to_flax(autoencoder18.state_dict())
    with pytest.raises(C.ConversionError, match="looks like a FeatDepth training checkpoint"):
        C.autoencoder_checkpoint_to_flax(featdepth18.state_dict())
    assert C.detect_kind(featdepth18.state_dict()) == "featdepth"
    assert C.detect_kind(autoencoder18.state_dict()) == "autoencoder"
    assert C.detect_kind(imagenet18.state_dict()) == "torchvision"
    with pytest.raises(C.ConversionError, match="cannot tell what this checkpoint is"):
        C.detect_kind({"foo.weight": np.zeros(3)})


def test_torch_model_with_six_channel_conv1_is_used_as_is(R):
    enc = R.ResnetEncoder(18, num_input_images=2)
    variables = C.torchvision_resnet_to_flax(
        enc.state_dict(), num_input_images=2, prefix="encoder."
    )
    np.testing.assert_array_equal(
        variables["params"]["conv1"]["kernel"],
        enc.encoder.conv1.weight.detach().numpy().transpose(2, 3, 1, 0),
    )
    with pytest.raises(C.ConversionError, match="conv1 takes 6 input channels, expected 3 or 9"):
        C.torchvision_resnet_to_flax(enc.state_dict(), num_input_images=3)


# ------------------------------------------------------------------------------------------------
# files without torch: .safetensors and .npz


def _numpy_resnet18_state_dict(seed=0):
    """A torchvision-layout ResNet-18 state dict built from the key/shape rules, without torch."""
    rs = np.random.RandomState(seed)
    template = C.encoder_template(18)
    sd = {}
    for key, target in C.mapping_for(template, {"": ("", C.resnet_module_name)}).items():
        shape = _torch_shape(tuple(_flatten(template)[target.path].shape), target.transform)
        sd[key] = rs.rand(*shape).astype(np.float32) + (0.5 if key.endswith("running_var") else 0.0)
        if key.endswith("running_mean"):
            sd[key[: -len("running_mean")] + "num_batches_tracked"] = np.array(7, np.int64)
    sd["fc.weight"] = rs.rand(1000, 512).astype(np.float32)
    sd["fc.bias"] = rs.rand(1000).astype(np.float32)
    return sd


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_torch_free_formats_round_trip(tmp_path, suffix):
    sd = _numpy_resnet18_state_dict()
    assert "layer2.0.downsample.0.weight" in sd and "layer1.1.bn2.num_batches_tracked" in sd
    path = tmp_path / f"resnet18{suffix}"
    C.write_state_dict(sd, path)
    back = C.read_state_dict(path)
    assert back.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(back[k], sd[k])
    variables = C.torchvision_resnet_to_flax(back)
    p, s = variables["params"], variables["batch_stats"]
    # OIHW -> HWIO, element by element.
    w = sd["layer2.0.downsample.0.weight"]  # [128, 64, 1, 1]
    assert p["layer2_0"]["downsample_0"]["kernel"].shape == (1, 1, 64, 128)
    assert p["layer2_0"]["downsample_0"]["kernel"][0, 0, 5, 7] == w[7, 5, 0, 0]
    w = sd["layer3.1.conv2.weight"]
    assert p["layer3_1"]["conv2"]["kernel"][2, 0, 11, 3] == w[3, 11, 2, 0]
    np.testing.assert_array_equal(p["layer1_1"]["bn2"]["scale"], sd["layer1.1.bn2.weight"])
    np.testing.assert_array_equal(p["layer1_1"]["bn2"]["bias"], sd["layer1.1.bn2.bias"])
    np.testing.assert_array_equal(
        s["layer4_0"]["downsample_1"]["mean"], sd["layer4.0.downsample.1.running_mean"]
    )
    np.testing.assert_array_equal(s["bn1"]["var"], sd["bn1.running_var"])
    assert "fc" not in p


def test_unknown_suffix_and_missing_file_are_explained(tmp_path):
    (tmp_path / "w.h5").write_bytes(b"")
    with pytest.raises(C.ConversionError, match=r"unknown checkpoint suffix '\.h5'"):
        C.read_state_dict(tmp_path / "w.h5")
    with pytest.raises(C.ConversionError, match="no such file"):
        C.read_state_dict(tmp_path / "absent.pth")


def test_pth_without_torch_says_what_to_do(tmp_path, monkeypatch):
    path = tmp_path / "model.pth"
    path.write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    with pytest.raises(
        C.ConversionError, match=r"needs torch.*pip install torch.*\.safetensors or \.npz"
    ):
        C.read_state_dict(path)


class _NotATensor:
    pass


def test_pth_with_arbitrary_objects_is_refused(R, tmp_path):
    import torch

    path = tmp_path / "pickled.pth"
    torch.save({"state_dict": {"conv1.weight": torch.zeros(2)}, "config": _NotATensor()}, path)
    with pytest.raises(C.ConversionError, match="weights_only=True"):
        C.read_state_dict(path)


def test_unwrap_handles_containers_prefixes_and_non_tensors():
    sd = C.unwrap_state_dict(
        {"model": {"module.a.weight": np.ones(2), "height": 192, "use_stereo": False}}
    )
    assert list(sd) == ["a.weight"]
    with pytest.raises(C.ConversionError, match="no tensors found"):
        C.unwrap_state_dict({"state_dict": {"epoch": 1}})


# ------------------------------------------------------------------------------------------------
# CLI


def test_cli_round_trip_featdepth_pth(R, featdepth18, featdepth18_vars, tmp_path):
    import torch

    src = tmp_path / "epoch_40.pth"
    torch.save({"meta": {"epoch": 40, "iter": 1000}, "state_dict": featdepth18.state_dict()}, src)
    dst = tmp_path / "featdepth.msgpack"
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.run(
        [sys.executable, "-m", "fmdepth_jax.weights.convert", str(src), str(dst)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    loaded, meta = C.load_variables(dst, with_meta=True)
    assert meta["kind"] == "featdepth" and meta["source"] == "epoch_40.pth"
    fl, fe = flat(loaded), flat(featdepth18_vars)
    assert fl.keys() == fe.keys()
    for path in fe:
        np.testing.assert_array_equal(fl[path], fe[path], err_msg="/".join(path))
    # Summary: parameter counts as torch counts them (without the unused fc).
    n_depth = sum(
        p.numel()
        for n, p in featdepth18.named_parameters()
        if n.startswith(("DepthEncoder.", "DepthDecoder.")) and ".fc." not in n
    )
    assert f"depth: 144 tensors, {n_depth:,} params" in proc.stdout


def test_cli_torchvision_safetensors_for_a_pose_encoder(tmp_path, capsys):
    sd = _numpy_resnet18_state_dict(seed=1)
    src = tmp_path / "resnet18.safetensors"
    C.write_state_dict(sd, src)
    dst = tmp_path / "pose_encoder.msgpack"
    assert C.main([str(src), str(dst), "--kind=torchvision", "--num_input_images=2"]) == 0
    variables = C.load_variables(dst)
    np.testing.assert_allclose(
        variables["params"]["conv1"]["kernel"][:, :, 4, :],
        sd["conv1.weight"][:, 1].transpose(1, 2, 0) / 2,
        rtol=1e-7,
    )
    assert "variables: 100 tensors, 11,185,920 params" in capsys.readouterr().out
    assert C.main([str(src), str(dst), "--kind=torchvision", "--num_layers=50"]) == 2
    assert "ResNet-50 was expected" in capsys.readouterr().err


def test_load_variables_rejects_other_files(tmp_path):
    from flax import serialization

    path = tmp_path / "other.msgpack"
    path.write_bytes(serialization.msgpack_serialize({"params": {"w": np.zeros(2)}}))
    with pytest.raises(C.ConversionError, match="not a fmdepth_jax.variables file"):
        C.load_variables(path)


def test_cli_monodepth2_release_pair(R, monodepth2_18, tmp_path, capsys):
    """Monodepth2 ships encoder.pth (with 'height', 'width', 'use_stereo' entries) and depth.pth."""
    import torch

    ref_model, variables = monodepth2_18
    enc, dec = tmp_path / "encoder.pth", tmp_path / "depth.pth"
    torch.save(
        {**ref_model.DepthEncoder.state_dict(), "height": 192, "width": 640, "use_stereo": False},
        enc,
    )
    torch.save(ref_model.DepthDecoder.state_dict(), dec)
    dst = tmp_path / "md2.msgpack"
    assert C.main([str(enc), str(dst), f"--depth_decoder={dec}"]) == 0
    loaded, meta = C.load_variables(dst, with_meta=True)
    assert meta["kind"] == "monodepth2"
    fl, fe = flat(loaded), flat(variables["depth"])
    assert fl.keys() == fe.keys()
    for path in fe:
        np.testing.assert_array_equal(fl[path], fe[path], err_msg="/".join(path))
    with pytest.raises(C.ConversionError, match="no Monodepth2 depth decoder"):
        C.monodepth2_depth_to_flax(C.read_state_dict(enc), C.read_state_dict(enc))
