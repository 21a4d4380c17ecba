"""Parity with the authors' own PyTorch code (``../shared/reference/featdepth``, commit 550420b).

Their ``mono_fm`` (FeatDepth) and ``autoencoder`` (FeatureNet) modules are imported from the shared
folder, given seeded random weights with non-trivial BatchNorm statistics, and run on one batch;
our networks get the same weights through the converter (``fmdepth_jax.weights``), the same batch,
and are compared term by term with the authors' loss dictionaries, gradient by gradient, and after
one Adam step.

Where our value differs from theirs by design, the test computes theirs under our decision and
says so at the patch; ``docs/fidelity.md`` lists every such case:
- warps sample at the projected pixel coordinate: their ``Project`` normalises by (W-1), (H-1)
  (corner convention) and ``grid_sample`` then assumes pixel centres; with ``align_corners=True``
  their code samples where ours does;
- their frozen extractor is put in eval mode (ours is frozen, BatchNorm included; theirs stays in
  training mode when the model is);
- the decoder's dropout is off in both (a random mask cannot be compared);
- the auto-masking noise is compared under its bound (their torch.randn and our PRNG draw
  different 1e-5 noise), see ``test_m_frames_with_automasking_at_a_second_size``.

Skipped when torch or the reference folder is absent (set FMDEPTH_REFERENCE to its parent).
"""

from __future__ import annotations

import importlib
import os
import pathlib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import config_base, objective, system, weights
from fmdepth_jax.train import training
from fmdepth_jax.weights import convert as C
from suite_env import missing

torch = pytest.importorskip("torch")
REFERENCE = pathlib.Path(
    os.environ.get(
        "FMDEPTH_REFERENCE", pathlib.Path(__file__).resolve().parents[2] / "shared" / "reference"
    )
)
if not (REFERENCE / "featdepth" / "mono" / "model").is_dir():
    missing(
        f"the authors' code is not at {REFERENCE / 'featdepth'}",
        "set FMDEPTH_REFERENCE to the folder that holds featdepth/",
        allow_module_level=True,
    )

import torch_reference  # noqa: E402  (tests/ is on sys.path: conftest)

F = torch.nn.functional
# Every test here waits on a compile of ResNet-18 FeatDepth networks with their gradients (30-80 s).
pytestmark = pytest.mark.slow
POSE_SIZE = (192, 640)  # their predict_poses always resizes to this


def _import_reference(monkeypatch):
    """The authors' mono_fm and autoencoder modules, with .cuda() a no-op on this CPU machine."""
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *a, **k: self)
    monkeypatch.syspath_prepend(str(REFERENCE / "featdepth"))
    # importlib: mono/model/__init__.py rebinds the package names mono_fm, ... to the classes
    ae_net = importlib.import_module("mono.model.mono_autoencoder.net")
    fm_net = importlib.import_module("mono.model.mono_fm.net")

    class Functional(types.SimpleNamespace):
        """torch.nn.functional with the grid sampler at pixel coordinates (docs/method.md §9.1)."""

        def __getattr__(self, name):
            return getattr(F, name)

        @staticmethod
        def grid_sample(img, grid, padding_mode="zeros", **_):
            return F.grid_sample(img, grid, padding_mode=padding_mode, align_corners=True)

    class Torch(types.SimpleNamespace):
        """torch with randn -> zeros, so their auto-masking noise is off (compared under its bound)."""

        def __getattr__(self, name):
            return getattr(torch, name)

        @staticmethod
        def randn(*shape, **kw):
            return torch.zeros(*shape, **kw)

    monkeypatch.setattr(fm_net, "F", Functional())
    monkeypatch.setattr(fm_net, "torch", Torch())
    return fm_net, ae_net


@pytest.fixture(scope="module")
def reference():
    with pytest.MonkeyPatch.context() as mp:
        torch.set_num_threads(2)
        yield _import_reference(mp)


# ------------------------------------------------------------------------------------------------
# shared set-up


def _options(height, width, frame_ids, batch):
    stereo = "s" in frame_ids
    return types.SimpleNamespace(
        depth_num_layers=18,
        pose_num_layers=18,
        depth_pretrained_path=None,
        pose_pretrained_path=None,
        extractor_pretrained_path=None,
        imgs_per_gpu=batch,
        height=height,
        width=width,
        frame_ids=list(frame_ids),
        scales=[0, 1, 2, 3],
        min_depth=0.1,
        max_depth=100.0,
        automask=not stereo,
        disp_norm=not stereo,
        perception_weight=1e-3,
        smoothness_weight=1e-3,
    )


def _their_model(fm_net, opts, seed):
    torch.manual_seed(seed)
    model = fm_net.mono_fm(opts)
    model.DepthDecoder.do.p = 0.0  # dropout off in both (a random mask cannot be compared)
    for p in model.extractor.parameters():  # frozen, as with their extractor_pretrained_path
        p.requires_grad_(False)
    g = torch.Generator().manual_seed(seed + 1)

    def calibrate(m):
        m.DepthDecoder(m.DepthEncoder(torch.rand(2, 3, opts.height, opts.width, generator=g)))
        m.PoseEncoder(torch.rand(2, 6, *POSE_SIZE, generator=g))
        m.extractor(torch.rand(2, 3, opts.height, opts.width, generator=g))

    torch_reference.randomize_batchnorm_(model, calibrate, seed=seed + 2)
    return model


def _smooth_images(rng, n, height, width):
    """Photograph-like test images: low-frequency colour fields with some fine texture, in [0, 1]."""
    coarse = rng.uniform(0.1, 0.9, (n, 3, height // 8, width // 8)).astype(np.float32)
    up = F.interpolate(
        torch.from_numpy(coarse), (height, width), mode="bilinear", align_corners=False
    )
    fine = torch.from_numpy(rng.normal(0, 0.03, (n, 3, height, width)).astype(np.float32))
    return (up + fine).clamp(0, 1)


def _batch(frame_ids, height, width, batch, seed):
    """Their inputs dict and our batch dict of the same images, intrinsics and stereo transform."""
    rng = np.random.default_rng(seed)
    inputs, ours = {}, {}
    colour, augmented = [], []
    for f in frame_ids:
        img = _smooth_images(rng, batch, height, width)
        aug = (img * 1.1 + 0.02).clamp(0, 1)  # a brightness jitter: the network inputs differ
        inputs[("color", f, 0)], inputs[("color_aug", f, 0)] = img, aug
        colour.append(img), augmented.append(aug)
    K = np.array(
        [
            [0.58 * width, 0, 0.5 * width, 0],
            [0, 1.92 * height, 0.5 * height, 0],
            [0, 0, 1, 0],
            [0, 0, 0, 1],
        ],
        np.float32,
    )
    K = np.repeat(K[None], batch, 0)
    inputs["K"] = torch.from_numpy(K)
    inputs["inv_K"] = torch.from_numpy(np.linalg.pinv(K).astype(np.float32))
    stereo_T = np.repeat(np.eye(4, dtype=np.float32)[None], batch, 0)
    stereo_T[:, 0, 3] = np.where(
        np.arange(batch) % 2 == 0, -0.015, 0.015
    )  # left, then a flipped one
    inputs["stereo_T"] = torch.from_numpy(stereo_T)

    def nhwc(frames):
        return jnp.asarray(torch.stack(frames, 1).permute(0, 1, 3, 4, 2).numpy())

    pose = [
        F.interpolate(a, list(POSE_SIZE), mode="bilinear", align_corners=False) for a in augmented
    ]
    ours = {
        "images": nhwc(colour),
        "images_aug": nhwc(augmented),
        "pose_images_aug": nhwc(pose),
        "K": jnp.asarray(K[:, :3, :3]),
        "stereo_T": jnp.asarray(stereo_T),
    }
    return inputs, ours


def _our_config(height, width, frame_ids):
    c = config_base.base_config()
    c.data.height, c.data.width = height, width
    c.data.pose_height, c.data.pose_width = POSE_SIZE
    c.data.frame_ids = tuple(frame_ids)
    c.model.depth_layers = c.model.pose_layers = c.model.feature_layers = 18
    c.model.depth_kwargs = {"dropout_rate": 0.0}
    c.model.pose_pairs = "separate"  # their predict_poses runs PoseNet once per pair
    c.train.feature_mode = "frozen"
    return c


def _state_dict(model):
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _our_variables(config, model, tmp_path):
    """Our params and batch statistics from their model, through the checkpoint reader."""
    nets = system.build_networks(config)
    params, stats = system.variable_shapes(nets, config.data)
    params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), params)
    stats = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), stats)
    path = tmp_path / "featdepth.pth"
    torch.save({"state_dict": model.state_dict()}, path)
    params, stats, _ = weights.load(
        params, stats, path, None, what="the reference model", encoder_only_ok=("feature",)
    )
    return nets, params, stats


def _as_flax_tree(model, values):
    """``values`` (name -> array, e.g. gradients) laid out as our params, through the converter."""
    sd = _state_dict(model)
    sd.update(values)
    return C.featdepth_checkpoint_to_flax(sd)


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


def _theirs(loss_dict, name, scale):
    return float(loss_dict[(name, scale)])


# ------------------------------------------------------------------------------------------------
# FeatDepth, MS frames with the stereo transform, 64x192


@pytest.fixture(scope="module")
def ms_case(reference, tmp_path_factory):
    fm_net, _ = reference
    frame_ids, (h, w), b = (0, -1, 1, "s"), (64, 192), 2
    opts = _options(h, w, frame_ids, b)
    model = _their_model(fm_net, opts, seed=11)
    inputs, batch = _batch(frame_ids, h, w, b, seed=12)
    config = _our_config(h, w, frame_ids)
    nets, params, stats = _our_variables(config, model, tmp_path_factory.mktemp("ms"))

    # theirs, eval mode first (outputs only), then one training-mode pass with the losses
    model.eval()
    with torch.no_grad():
        eval_disp = model(inputs)
        eval_poses = model.predict_poses(inputs)
    model.train()
    model.extractor.eval()  # our FeatureNet is frozen, BatchNorm included (docs/method.md §9.2)
    outputs, loss_dict = model(inputs)
    total = sum(loss_dict.values())
    total.backward()
    grads = {n: p.grad.numpy().copy() for n, p in model.named_parameters() if p.grad is not None}

    # ours
    def loss_fn(trainable):
        full = dict(params, **trainable)
        return system.batch_objective(nets, full, stats, batch, jax.random.key(0), train=True)

    trainable = {"depth": params["depth"], "pose": params["pose"]}
    (our_total, (terms, new_stats)), our_grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
        trainable
    )

    def forward(params, stats, batch):
        """The networks' outputs in eval and train mode, one program (not hundreds of eager ones)."""
        depth_vars = {"params": params["depth"], "batch_stats": stats["depth"]}
        eval_disp = nets.depth.apply(depth_vars, batch["images_aug"][:, 0], train=False)
        eval_T, _ = system.predict_poses(nets, params, stats, batch["pose_images_aug"], train=False)
        train_disp, _ = nets.depth.apply(
            depth_vars, batch["images_aug"][:, 0], train=True, mutable=["batch_stats"]
        )
        return eval_disp, eval_T, train_disp

    our_eval_disp, our_eval_T, our_train_disp = jax.jit(forward)(params, stats, batch)
    return types.SimpleNamespace(
        model=model,
        opts=opts,
        inputs=inputs,
        batch=batch,
        config=config,
        nets=nets,
        params=params,
        stats=stats,
        eval_disp=eval_disp,
        eval_poses=eval_poses,
        outputs=outputs,
        loss_dict=loss_dict,
        total=float(total.detach()),
        grads=grads,
        our_total=float(our_total),
        terms=terms,
        new_stats=new_stats,
        our_grads=our_grads,
        our_eval_disp=our_eval_disp,
        our_eval_T=our_eval_T,
        our_train_disp=our_train_disp,
    )


def _their_disp(outputs, s):
    return outputs[("disp", 0, s)].detach().permute(0, 2, 3, 1).numpy()


def test_networks_agree_in_eval_and_train_mode(ms_case):
    c = ms_case
    for s in range(4):
        np.testing.assert_allclose(
            c.our_eval_disp[s],
            _their_disp(c.eval_disp, s),
            rtol=1e-4,
            atol=1e-5,
            err_msg=f"eval-mode disparity, scale {s}",
        )
        np.testing.assert_allclose(
            c.our_train_disp[s],
            _their_disp(c.outputs, s),
            rtol=1e-4,
            atol=1e-5,
            err_msg=f"train-mode disparity (batch statistics), scale {s}",
        )
    for i, f in enumerate((-1, 1)):
        np.testing.assert_allclose(
            c.our_eval_T[:, i],
            c.eval_poses[("cam_T_cam", 0, f)].numpy(),
            atol=1e-6,
            err_msg=f"eval-mode pose, frame {f}",
        )


def test_running_statistics_after_a_training_pass(ms_case):
    """BatchNorm running statistics after one training-mode pass: DepthNet once, PoseNet once per
    pair (model.pose_pairs='separate', the authors' order), torch's unbiased running variance."""
    c = ms_case
    theirs = C.featdepth_checkpoint_to_flax(_state_dict(c.model))
    for name in ("depth", "pose"):
        a = jax.tree.leaves(c.new_stats[name])
        e = jax.tree.leaves(theirs[name]["batch_stats"])
        assert len(a) == len(e) > 10
        for x, y in zip(a, e):
            np.testing.assert_allclose(
                x, y, rtol=2e-4, atol=1e-5, err_msg=f"{name} running statistics"
            )


def test_every_loss_term_equals_mono_fm(ms_case):
    c = ms_case
    t, ld, n = c.terms, c.loss_dict, 4
    for s in range(n):
        assert float(t[f"photometric_s{s}"]) / n == pytest.approx(
            _theirs(ld, "min_reconstruct_loss", s), rel=1e-4
        )
        assert 1e-3 * float(t[f"smoothness_s{s}"]) / (2**s * n) == pytest.approx(
            _theirs(ld, "smooth_loss", s), rel=1e-4
        )
        # theirs computes the feature-metric term in every scale (from the scale-0 disparity, so the
        # same value each time) and divides by 4; ours computes it once
        assert float(t["feature_metric"]) / n == pytest.approx(
            _theirs(ld, "min_perceptional_loss", s), rel=1e-4
        )
    their_fm = sum(_theirs(ld, "min_perceptional_loss", s) for s in range(n))
    assert float(t["feature_metric"]) == pytest.approx(their_fm, rel=1e-4)
    assert float(t["feature_metric"]) > 0 and float(t["smoothness"]) > 0
    assert c.our_total == pytest.approx(c.total, rel=1e-4)


def _compare_gradients(ours, theirs, what):
    a, e = _flat(ours), _flat(theirs)
    cosine = float(a @ e / (np.linalg.norm(a) * np.linalg.norm(e)))
    rel_norm = abs(np.linalg.norm(a) / np.linalg.norm(e) - 1)
    assert cosine >= 0.9999, f"{what}: cosine {cosine:.6f}"
    assert rel_norm <= 1e-3, f"{what}: relative norm difference {rel_norm:.2e}"


def test_gradients_of_the_total_agree(ms_case):
    c = ms_case
    theirs = _as_flax_tree(c.model, c.grads)
    for name in ("depth", "pose"):
        _compare_gradients(c.our_grads[name], theirs[name]["params"], f"{name} gradient")


def test_one_adam_step_gives_the_same_parameters(ms_case):
    """One step of theirs (torch Adam at the warm-up's first lr, lr/3, clip 35) and of ours
    (training.make_optimizer) from the same weights and gradients."""
    c = ms_case
    lr = 1e-4
    tx, schedule = training.make_optimizer(c.config, steps_per_epoch=1000)
    assert float(schedule(0)) == pytest.approx(lr / 3)
    trainable = {"depth": c.params["depth"], "pose": c.params["pose"]}
    updates, _ = jax.jit(tx.update)(c.our_grads, tx.init(trainable), trainable)
    ours = jax.tree.map(lambda p, u: p + u, trainable, updates)

    names = [n for n, p in c.model.named_parameters() if p.requires_grad]
    params = [p for n, p in c.model.named_parameters() if p.requires_grad]
    before = _as_flax_tree(c.model, {})
    their_grads = _as_flax_tree(c.model, c.grads)
    optimizer = torch.optim.Adam(params, lr=lr / 3, weight_decay=0)
    torch.nn.utils.clip_grad_norm_(params, 35.0)
    optimizer.step()
    after = _as_flax_tree(c.model, {n: p.detach().numpy() for n, p in zip(names, params)})
    for name in ("depth", "pose"):
        theirs_after, ours_after = _flat(after[name]["params"]), _flat(ours[name])
        moved = theirs_after - _flat(before[name]["params"])
        our_moved = ours_after - _flat(trainable[name])
        assert np.abs(moved).max() > 1e-5, f"{name}: their step moved nothing"
        # Adam's first step is -lr * g / (|g| + eps): lr/3 in size whatever |g| (above eps = 1e-8).
        # Where a gradient is small enough for the float32 round-off of two different backward
        # passes to rival it, the steps may point either way: such elements must be few, and all of
        # them of gradients well below the typical one; every other element steps as theirs. (Measured:
        # 0.2 % of DepthNet's and 1.3 % of PoseNet's elements, all under 0.08 x the RMS gradient.)
        g_theirs = _flat(their_grads[name]["params"]).astype(np.float64)
        rms = np.sqrt(np.mean(g_theirs**2))
        off = np.abs(our_moved - moved) > 0.01 * lr / 3
        worst = float(np.abs(g_theirs[off]).max() / rms) if off.any() else 0.0
        rel = np.linalg.norm(ours_after - theirs_after) / np.linalg.norm(theirs_after)
        rel_kept = np.linalg.norm((ours_after - theirs_after)[~off]) / np.linalg.norm(
            theirs_after[~off]
        )
        figures = (
            f"{name}: {off.sum()} of {off.size} elements step differently, the largest of their "
            f"gradients {worst:.3f} x the RMS; parameters differ by {rel:.2e} (relative norm), "
            f"{rel_kept:.2e} over the others"
        )
        print(figures)
        assert worst <= 0.1, figures
        assert rel_kept <= 1e-6, figures


# ------------------------------------------------------------------------------------------------
# FeatDepth, M frames with auto-masking, at another aspect ratio


def test_m_frames_with_automasking_at_a_second_size(reference, tmp_path):
    """96x160, frames [0, -1, 1], auto-masking and mean-normalised smoothness (their mono rules).

    Their identity errors get torch.randn noise, ours our PRNG's: with theirs set to zero (see
    ``_import_reference``) and ours drawn, the per-pixel minimum differs by at most the noise,
    |noise| <= 6 sigma = 6e-5 (a float32 normal never reaches 6 sigma in these few pixels).
    """
    fm_net, _ = reference
    frame_ids, (h, w), b = (0, -1, 1), (96, 160), 2
    opts = _options(h, w, frame_ids, b)
    model = _their_model(fm_net, opts, seed=21)
    inputs, batch = _batch(frame_ids, h, w, b, seed=22)
    config = _our_config(h, w, frame_ids)
    nets, params, stats = _our_variables(config, model, tmp_path)
    model.train()
    model.extractor.eval()
    with torch.no_grad():
        _, ld = model(inputs)
    (total, (terms, _)) = jax.jit(
        lambda p: system.batch_objective(nets, p, stats, batch, jax.random.key(1), train=True)
    )(params)
    assert nets.objective_config.use_automask and nets.objective_config.normalize
    noise_bound = 6 * 1e-5
    for s in range(4):
        assert (
            abs(float(terms[f"photometric_s{s}"]) / 4 - _theirs(ld, "min_reconstruct_loss", s))
            <= noise_bound / 4
        )
        assert 1e-3 * float(terms[f"smoothness_s{s}"]) / (2**s * 4) == pytest.approx(
            _theirs(ld, "smooth_loss", s), rel=1e-4
        )
    assert float(terms["feature_metric"]) == pytest.approx(
        sum(_theirs(ld, "min_perceptional_loss", s) for s in range(4)), rel=1e-4
    )
    assert 0 < float(terms["automask_fraction"]) < 1
    assert abs(float(total) - float(sum(ld.values()))) <= noise_bound + 1e-4 * float(total)


# ------------------------------------------------------------------------------------------------
# FeatureNet: the authors' autoencoder loss


@pytest.fixture(scope="module")
def autoencoder_case(reference, tmp_path_factory):
    _, ae_net = reference
    # 96 rows: at 64 the H/32 feature is 2 rows high, and their second-order term of it is the mean
    # of an empty tensor (NaN; ours counts an empty term as 0)
    h, w, b = 96, 160, 2
    opts = types.SimpleNamespace(
        depth_num_layers=18, depth_pretrained_path=None, scales=[0, 1, 2, 3], dis=1e-3, cvt=1e-3
    )
    torch.manual_seed(31)
    model = ae_net.autoencoder(opts)
    torch_reference.randomize_batchnorm_(
        model, lambda m: m.Decoder(m.Encoder(torch.rand(2, 3, h, w)), 0), seed=32
    )
    model.count = (
        1  # their compute_losses writes pictures to a fixed path of theirs when count % 1000 == 0
    )
    rng = np.random.default_rng(33)
    image = _smooth_images(rng, b, h, w)
    model.train()
    outputs, ld = model({("color", 0, 0): image})
    total = sum(ld.values())
    total.backward()
    grads = {n: p.grad.numpy().copy() for n, p in model.named_parameters() if p.grad is not None}
    with torch.no_grad():  # their L_dis part alone: the same pass with beta = 0
        features = model.Encoder(image)
        opts.cvt = 0.0
        dis_only = model.compute_losses({("color", 0, 0): image}, outputs, features)
        opts.cvt = 1e-3

    config = _our_config(h, w, (0,))
    config.train.feature_mode = "autoencoder"
    nets = system.build_networks(config)
    template = C.autoencoder_checkpoint_to_flax(_state_dict(model))
    x = jnp.asarray(image.permute(0, 2, 3, 1).numpy())

    def loss_fn(params):
        (feats, recs), updates = nets.feature.apply(
            {"params": params, "batch_stats": template["batch_stats"]},
            x,
            train=True,
            mutable=["batch_stats"],
        )
        return objective.autoencoder_objective(recs, x, feats, config=nets.objective_config)

    (our_total, terms), our_grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
        template["params"]
    )
    sd = _state_dict(model)
    sd.update(grads)
    their_grads = C.autoencoder_checkpoint_to_flax(sd)["params"]
    return types.SimpleNamespace(
        ld=ld,
        total=float(total),
        dis_only=dis_only,
        our_total=float(our_total),
        terms=terms,
        our_grads=our_grads,
        their_grads=their_grads,
        nets=nets,
    )


def test_featurenet_terms_equal_the_autoencoders(autoencoder_case):
    c = autoencoder_case
    their_rec = sum(_theirs(c.ld, "min_reconstruct_loss", s) for s in range(4))
    their_reg = sum(_theirs(c.ld, "smooth_loss", i) for i in range(5))
    their_dis = sum(_theirs(c.dis_only, "smooth_loss", i) for i in range(5))
    assert c.nets.objective_config.rec_targets == "cascade"
    assert float(c.terms["rec"]) == pytest.approx(their_rec, rel=1e-5)
    assert float(c.terms["dis"]) == pytest.approx(their_dis, rel=1e-5)
    assert float(c.terms["cvt"]) == pytest.approx(their_reg - their_dis, rel=1e-4)
    assert c.our_total == pytest.approx(c.total, rel=1e-5)


def test_featurenet_gradients_agree(autoencoder_case):
    """Includes the subgradient of |x| at 0 in L_dis / L_cvt (0, as torch): ReLU features have many
    exactly equal neighbours."""
    _compare_gradients(
        autoencoder_case.our_grads, autoencoder_case.their_grads, "FeatureNet gradient"
    )
