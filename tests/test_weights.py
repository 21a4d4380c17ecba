"""fmdepth_jax.weights: every form of weights lands in the right sub-tree, or fails naming why.

Sources are written the way users get them: torch modules laid out like the reference checkpoints
(tests/torch_reference.py, seeded random weights and non-trivial BatchNorm statistics) saved with
torch.save, the converter's .msgpack files (its command line), a run folder written by the
checkpointer, a Monodepth2 weights folder. The expectation is always independent of the loader:
the converter's own output for the same file, the tensors written, or torch's forward pass.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from fmdepth_jax import config_base, system, weights
from fmdepth_jax.models import ResNetEncoder
from fmdepth_jax.train import checkpointing, training
from fmdepth_jax.weights import convert as C

H = W = 64


@pytest.fixture(scope="module")
def R():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(2)
    torch.manual_seed(0)
    import torch_reference

    return torch_reference


def _config(depth=18, pose=18, feature=18, decoder="featdepth", frame_ids=(0, -1, 1, "s")):
    c = config_base.base_config()
    c.data.height = c.data.pose_height = H
    c.data.width = c.data.pose_width = W
    c.data.frame_ids = frame_ids
    c.model.depth_layers, c.model.pose_layers, c.model.feature_layers = depth, pose, feature
    c.model.depth_decoder = decoder
    return c


def _template(config):
    """Parameter and batch-statistic shapes of a config's networks (traced, nothing compiled)."""
    return system.variable_shapes(system.build_networks(config), config.data)


def _flat(tree, prefix=()):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat(v, prefix + (k,)))
        return out
    return {prefix: np.asarray(tree)}


def assert_same(actual, expected, what):
    a, e = _flat(actual), _flat(expected)
    assert sorted(a) == sorted(e), what
    for k in e:
        np.testing.assert_array_equal(a[k], e[k], err_msg=f"{what}: {'/'.join(k)}")


def _calibrate(R, model):
    g = R.torch.Generator().manual_seed(7)
    outs = [
        model.depth(R.torch.rand(2, 3, H, W, generator=g)),
        model.pose(R.torch.rand(2, 6, H, W, generator=g)),
    ]
    if hasattr(model, "extractor"):
        outs.append(model.extractor(R.torch.rand(2, 3, H, W, generator=g)))
    return outs


@pytest.fixture(scope="module")
def files(R, tmp_path_factory):
    """The PyTorch files of every kind, and their converted .msgpack twins."""
    torch = R.torch
    base = tmp_path_factory.mktemp("weights")
    featdepth = R.FeatDepthModel(18, 18, with_extractor=True).eval()
    R.randomize_batchnorm_(featdepth, lambda m: _calibrate(R, m), seed=3)
    torch.save(
        {"state_dict": featdepth.state_dict(), "meta": {"epoch": 40}}, base / "featdepth.pth"
    )
    auto = R.AutoencoderModel(18).eval()
    R.randomize_batchnorm_(auto, lambda m: m(torch.rand(2, 3, H, W)), seed=4)
    torch.save({"state_dict": auto.state_dict()}, base / "autoencoder.pth")
    resnet18, resnet50 = R.ResNet(18).eval(), R.ResNet(50).eval()
    for seed, net in ((5, resnet18), (6, resnet50)):
        R.randomize_batchnorm_(net, lambda m: m(torch.rand(2, 3, H, W)), seed=seed)
    torch.save(resnet18.state_dict(), base / "resnet18.pth")
    np.savez(base / "resnet50.npz", **{k: v.numpy() for k, v in resnet50.state_dict().items()})
    md2 = R.FeatDepthModel(18, 18, decoder="monodepth2").eval()
    R.randomize_batchnorm_(md2, lambda m: _calibrate(R, m), seed=9)
    (base / "md2").mkdir()
    torch.save(
        {
            k[len("DepthEncoder.") :]: v
            for k, v in md2.state_dict().items()
            if k.startswith("DepthEncoder.")
        },
        base / "md2" / "encoder.pth",
    )
    torch.save(
        {
            k[len("DepthDecoder.") :]: v
            for k, v in md2.state_dict().items()
            if k.startswith("DepthDecoder.")
        },
        base / "md2" / "depth.pth",
    )
    for name in ("featdepth", "autoencoder"):
        assert C.main([str(base / f"{name}.pth"), str(base / f"{name}.msgpack")]) == 0
    assert C.main([str(base / "resnet18.pth"), str(base / "resnet18.msgpack")]) == 0
    return dict(
        base=base, featdepth=featdepth, auto=auto, resnet18=resnet18, resnet50=resnet50, md2=md2
    )


# ------------------------------------------------------------------------------------------------
# each form into the right sub-tree


@pytest.mark.parametrize("suffix", [".pth", ".msgpack"])
def test_featdepth_checkpoint_fills_depth_pose_and_the_frozen_extractor(files, suffix, capsys):
    expected = C.featdepth_checkpoint_to_flax(C.read_state_dict(files["base"] / "featdepth.pth"))
    params, stats = _template(_config())
    path = files["base"] / f"featdepth{suffix}"
    new_params, new_stats, source = weights.load(
        params, stats, path, None, what="init_from", encoder_only_ok=("feature",)
    )
    for net in ("depth", "pose"):
        assert_same({"params": new_params[net], "batch_stats": new_stats[net]}, expected[net], net)
    # mono_fm keeps only FeatureNet's encoder: that lands there, the decoder stays as it was.
    assert_same(
        {
            "params": new_params["feature"]["encoder"],
            "batch_stats": new_stats["feature"]["encoder"],
        },
        {c: v["encoder"] for c, v in expected["extractor"].items()},
        "feature encoder",
    )
    assert isinstance(jax.tree.leaves(new_params["feature"]["decoder"])[0], jax.ShapeDtypeStruct)
    line = capsys.readouterr().out.strip()
    assert (
        line.startswith("init_from: filled depth (")
        and "feature/encoder (" in line
        and str(path) in line
    )
    # A run that needs the whole FeatureNet (joint training) refuses the encoder-only file.
    with pytest.raises(weights.WeightsError, match="holds only the feature encoder"):
        weights.fill(params, stats, source, [("feature",)], what="train.feature_init")


@pytest.mark.parametrize("suffix", [".pth", ".msgpack"])
def test_autoencoder_checkpoint_fills_the_feature_net(files, suffix):
    expected = C.autoencoder_checkpoint_to_flax(
        C.read_state_dict(files["base"] / "autoencoder.pth")
    )
    params, stats = _template(_config())
    new_params, new_stats, _ = weights.load(
        params,
        stats,
        files["base"] / f"autoencoder{suffix}",
        [("feature",)],
        what="train.feature_init",
    )
    assert_same(
        {"params": new_params["feature"], "batch_stats": new_stats["feature"]}, expected, "feature"
    )
    # Asked for a depth network, it says what it holds instead.
    with pytest.raises(
        weights.WeightsError, match=r"autoencoder\S*: has no depth network \(it holds feature"
    ):
        weights.load(
            params, stats, files["base"] / f"autoencoder{suffix}", [("depth",)], what="--checkpoint"
        )


def test_run_folder_orbax_folder_and_step_folder(tmp_path):
    config = _config()
    params, stats = _template(config)
    rs = np.random.RandomState(0)
    values = jax.tree.map(lambda s: rs.standard_normal(s.shape).astype(s.dtype), (params, stats))
    run = tmp_path / "run"
    ckpt = checkpointing.Checkpointer(run / "checkpoints", async_save=False)
    ckpt.save(7, {"step": np.int32(7), "params": values[0], "batch_stats": values[1]})
    ckpt.close()
    (run / "config.json").write_text(config.to_json_best_effort())
    for path, form in (
        (run, "run folder"),
        (run / "checkpoints", "orbax checkpoint folder"),
        (run / "checkpoints" / "7", "checkpoint step 7"),
    ):
        loaded = weights.read(path)
        assert loaded.form == form and loaded.step == 7
        assert loaded.config.model.depth_layers == 18 and tuple(loaded.config.data.frame_ids) == (
            0,
            -1,
            1,
            "s",
        )
        new_params, new_stats, _ = weights.fill(
            params,
            stats,
            loaded,
            [("depth",), ("pose",), ("feature",)],
            what="init_from",
            announce=False,
        )
        assert_same(new_params, values[0], f"{form} params")
        assert_same(new_stats, values[1], f"{form} batch_stats")
    # Reading never writes: no folder or file appears in the run.
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    weights.read(run)
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_monodepth2_weights_folder_fills_depth(files):
    expected = C.monodepth2_depth_to_flax(
        C.read_state_dict(files["base"] / "md2" / "encoder.pth"),
        C.read_state_dict(files["base"] / "md2" / "depth.pth"),
    )
    params, stats = _template(_config(decoder="monodepth2"))
    loaded = weights.read(files["base"] / "md2")
    assert weights.architecture(loaded) == {
        "model.depth_layers": 18,
        "model.depth_decoder": "monodepth2",
    }
    new_params, new_stats, _ = weights.fill(
        params, stats, loaded, [("depth",)], what="--checkpoint"
    )
    assert_same(
        {"params": new_params["depth"], "batch_stats": new_stats["depth"]}, expected, "depth"
    )


# ------------------------------------------------------------------------------------------------
# ImageNet starts


def _torch_features(R, resnet, x, normalize):
    with R.torch.no_grad():
        t = R.to_nchw(x)
        if normalize:
            t = (t - 0.45) / 0.225
        f0 = resnet.relu(resnet.bn1(resnet.conv1(t)))
        f1 = resnet.layer1(resnet.maxpool(f0))
        f2 = resnet.layer2(f1)
        f3 = resnet.layer3(f2)
        return [R.to_nhwc(f) for f in (f0, f1, f2, f3, resnet.layer4(f3))]


def _encoder_features(num_layers, variables, x, num_input_images=1, normalize=True):
    model = ResNetEncoder(num_layers, num_input_images, normalize_input=normalize)
    return model.apply(variables, x, train=False)


def test_imagenet_resnets_land_in_the_encoders(R, files):
    config = _config(depth=50, pose=18, feature=50)
    config.init.depth_encoder = str(files["base"] / "resnet50.npz")
    config.init.pose_encoder = str(files["base"] / "resnet18.pth")
    config.init.feature_encoder = str(files["base"] / "resnet18.msgpack")
    params, stats = _template(config)
    # The feature encoder here is a ResNet-50: a ResNet-18 file must be refused, naming both.
    with pytest.raises(
        weights.WeightsError,
        match=r"init.feature_encoder=.*resnet18.msgpack: its feature/encoder "
        r"does not fit.*holds ResNet-18.*builds ResNet-50",
    ):
        for field, path, targets, _ in training.initial_weight_sources(config):
            params, stats, _ = weights.fill(
                params, stats, weights.read(path), targets, what=field, announce=False
            )

    params, stats = _template(config)
    sources = training.initial_weight_sources(config)[:2]
    assert [s[0] for s in sources] == ["init.depth_encoder", "init.pose_encoder"]
    for field, path, targets, _ in sources:
        params, stats, _ = weights.fill(
            params, stats, weights.read(path), targets, what=field, announce=False
        )

    x = np.random.RandomState(3).rand(1, 32, 32, 3).astype(np.float32)
    depth_enc = {"params": params["depth"]["encoder"], "batch_stats": stats["depth"]["encoder"]}
    for got, want in zip(
        _encoder_features(50, depth_enc, x), _torch_features(R, files["resnet50"], x, True)
    ):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
    # The pose encoder: ImageNet's conv1 tiled over the two frames and halved ...
    kernel = np.asarray(params["pose"]["encoder"]["conv1"]["kernel"])
    source = files["resnet18"].conv1.weight.detach().numpy()  # [64,3,7,7]
    assert kernel.shape == (7, 7, 6, 64)
    for c in range(6):
        np.testing.assert_array_equal(kernel[:, :, c, :], source[:, c % 3].transpose(1, 2, 0) / 2)
    # ... so that the same frame twice gives ImageNet's features.
    pose_enc = {"params": params["pose"]["encoder"], "batch_stats": stats["pose"]["encoder"]}
    pair = np.concatenate([x, x], axis=-1)
    for got, want in zip(
        _encoder_features(18, pose_enc, pair, 2), _torch_features(R, files["resnet18"], x, True)
    ):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
    # The decoders were not touched (they stay to be initialised at random).
    assert all(
        isinstance(leaf, jax.ShapeDtypeStruct)
        for leaf in jax.tree.leaves(params["depth"]["decoder"])
    )


# ------------------------------------------------------------------------------------------------
# mismatches


def test_mismatches_name_the_file_and_the_subtree(files, tmp_path):
    params, stats = _template(_config(depth=50))
    with pytest.raises(
        weights.WeightsError,
        match=r"init_from=.*featdepth.pth: its depth does not fit .*holds "
        r"ResNet-18.*builds ResNet-50.*model.depth_layers",
    ):
        weights.load(params, stats, files["base"] / "featdepth.pth", None, what="init_from")
    params, stats = _template(_config(decoder="monodepth2"))
    with pytest.raises(
        weights.WeightsError, match=r"featdepth decoder.*monodepth2 decoder.*model.depth_decoder"
    ):
        weights.load(
            params, stats, files["base"] / "featdepth.pth", [("depth",)], what="--checkpoint"
        )
    # A bare ResNet as init_from: which encoder is meant is not guessed.
    with pytest.raises(
        weights.WeightsError, match="bare ResNet encoder .*pass it as init.depth_encoder"
    ):
        weights.load(params, stats, files["base"] / "resnet18.pth", None, what="init_from")
    # A test-sized network (width 8) does not take an ImageNet ResNet: the shapes are named.
    tiny = config_base.load_config("configs/synthetic.py:tiny")
    tiny.init.depth_encoder = str(files["base"] / "resnet18.pth")
    with pytest.raises(
        weights.WeightsError,
        match=r"depth/encoder does not fit.*builds \(8,\), the file has \(64,\).*"
        r"holds ResNet-18.*builds a non-standard ResNet \(basic blocks "
        r"1-1-1-1, width 8",
    ):
        training.initial_variables(tiny, system.build_networks(tiny))
    # Files with unrelated keys, of an unknown type, or missing.
    np.savez(tmp_path / "other.npz", **{"head.weight": np.zeros((3, 3), np.float32)})
    with pytest.raises(C.ConversionError, match="other.npz: cannot tell what this checkpoint is"):
        weights.read(tmp_path / "other.npz")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(weights.WeightsError, match="notes.txt: unknown weights file type"):
        weights.read(tmp_path / "notes.txt")
    with pytest.raises(weights.WeightsError, match="gone.pth: no such file or folder"):
        weights.read(tmp_path / "gone.pth")
    (tmp_path / "empty_run" / "checkpoints").mkdir(parents=True)
    with pytest.raises(weights.WeightsError, match="no complete checkpoint"):
        weights.read(tmp_path / "empty_run")


def test_kitti_configs_name_the_imagenet_files():
    for spec, fields in {
        "configs/featdepth_kitti.py:ms": ("depth", "pose"),
        "configs/featdepth_kitti.py:ms_joint": ("depth", "pose", "feature"),
        "configs/autoencoder_kitti.py": ("feature",),
        "configs/monodepth2_kitti.py": ("depth", "pose"),
    }.items():
        c = config_base.load_config(spec)
        for net in ("depth", "pose", "feature"):
            value = c.init[f"{net}_encoder"]
            if net in fields:
                layers = c.model[f"{net}_layers"]
                assert value == config_base.IMAGENET_RESNETS[layers], (spec, net)
            else:
                assert value == "", (spec, net)


# ------------------------------------------------------------------------------------------------
# evaluate / predict any checkpoint


def test_predict_on_the_authors_checkpoint_gives_torchs_depth(R, files, tmp_path):
    """The FeatDepth .pth through predict.py's path: depth equals torch's (median-normalised),
    for an image file and a folder of images; the architecture is read from the file."""
    import cv2

    from fmdepth_jax.deploy import predict

    h, w = 64, 128
    rs = np.random.RandomState(11)
    frames = (rs.rand(3, h // 8, w // 8, 3) * 255).astype(np.uint8)
    frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_CUBIC) for f in frames])
    (tmp_path / "folder").mkdir()
    paths = [
        tmp_path / "single.png",
        tmp_path / "folder" / "f0.png",
        tmp_path / "folder" / "f1.png",
    ]
    for path, frame in zip(paths, frames):
        assert cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    summary = predict.predict_files(
        files["base"] / "featdepth.pth",
        [str(paths[0]), str(tmp_path / "folder")],
        tmp_path / "out",
        batch_size=2,
        progress=False,
        height=h,
        width=w,
    )
    assert summary["stereo"] is False and sorted(summary["files"]) == ["f0", "f1", "single"]

    torch = R.torch
    model = files["featdepth"]
    with torch.no_grad():
        x = torch.from_numpy(frames.astype(np.float32) / 255.0).permute(0, 3, 1, 2)
        disp = model.depth(x)[0]  # finest sigmoid, [N,1,H/2,W/2]
        disp = torch.nn.functional.interpolate(
            disp, size=(h, w), mode="bilinear", align_corners=False
        )
    sigmoid = disp[:, 0].numpy().astype(np.float64)
    expected = 1.0 / (1.0 / 100.0 + (1.0 / 0.1 - 1.0 / 100.0) * sigmoid)  # docs/method.md §2.4
    for name, want in zip(["single", "f0", "f1"], expected):
        got = np.load(tmp_path / "out" / f"{name}.npy").astype(np.float64)
        assert got.shape == (h, w)
        got, want = got / np.median(got), want / np.median(want)
        relative = np.abs(got - want) / want
        assert np.median(relative) <= 1e-4 and relative.max() <= 1e-3, (
            name,
            np.median(relative),
            relative.max(),
        )
    meta = json.loads((tmp_path / "out" / "predictions.json").read_text())
    assert "relative depth" in meta["units"]
