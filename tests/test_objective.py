"""Tests of fmdepth_jax.objective on a synthetic scene with known depth and motion.

The scene is a fronto-parallel textured plane at depth 2 seen by the target camera. Each source
camera is translated by t (target -> source: X' = X + t), so in the source view the plane is again
fronto-parallel, at depth 2 + t_z; the source image is therefore the target warped with that
constant depth and the inverse motion. Warping the sources back with the true depth must explain
the target better than a wrong depth does.

Compiled functions are shared through module-scope fixtures (each distinct config compiles once).
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import geometry, losses
from fmdepth_jax.objective import ObjectiveConfig, autoencoder_objective, featdepth_objective

B, H, W = 2, 32, 96
TRUE_DEPTH = 2.0
WRONG_DEPTHS = (0.8, 5.0)


def _sigmoid_for_depth(depth, min_depth=0.1, max_depth=100.0):
    """Inverse of docs/method.md §2.4: the sigmoid output s whose depth is `depth`."""
    return (1.0 / depth - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


def _translation(t):
    """[B,3] -> [B,4,4] pure translations X' = X + t."""
    t = jnp.asarray(t, jnp.float32)
    return jnp.eye(4, dtype=jnp.float32)[None].repeat(t.shape[0], 0).at[:, :3, 3].set(t)


def _phi(images):
    """A fixed stand-in for FeatureNet's conv1 stage: [N,H,W,3] -> [N,H/2,W/2,8]."""
    mix = jnp.asarray(np.random.default_rng(42).normal(size=(3, 8)), jnp.float32)
    return jnp.tanh(losses.area_resize(images, images.shape[1] // 2, images.shape[2] // 2) @ mix)


@jax.jit
def _build_scene(coarse_noise, fine_noise, t_prev, t_next):
    coarse = jax.image.resize(coarse_noise, (B, H, W, 3), "cubic")
    fine = jax.image.resize(fine_noise, (B, H, W, 3), "linear")
    target = jnp.clip(0.6 * coarse + 0.4 * fine, 0.0, 1.0)
    K = jnp.asarray(
        np.broadcast_to(geometry.scale_intrinsics(geometry.KITTI_NORMALIZED_K, H, W), (B, 3, 3))
    )
    T_stereo = geometry.stereo_transform(
        jnp.array([-1.0, 1.0]), jnp.array([1.0, -1.0]), baseline=0.1
    )
    T_list = [_translation(t_prev), _translation(t_next), T_stereo]
    sources = []
    for T in T_list:
        depth_in_source = jnp.broadcast_to((TRUE_DEPTH + T[:, 2, 3])[:, None, None], (B, H, W))
        T_inv = T.at[:, :3, 3].multiply(-1.0)  # exact inverse of a pure translation
        src, _ = geometry.warp(target, depth_in_source, K, T_inv)
        sources.append(src)
    sources = jnp.stack(sources, axis=1)  # [B,3,H,W,3]
    source_T = jnp.stack(T_list, axis=1)  # [B,3,4,4]
    phi_target = _phi(target)
    phi_sources = _phi(sources.reshape(-1, H, W, 3)).reshape(B, 3, H // 2, W // 2, 8)
    return dict(
        target=target,
        sources=sources,
        source_T=source_T,
        K=K,
        phi_target=phi_target,
        phi_sources=phi_sources,
    )


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    # Two temporal neighbours (a few pixels of parallax at depth 2) and a stereo partner.
    t_prev = np.array([[0.12, 0.0, 0.10], [0.10, 0.01, 0.08]], np.float32)
    t_next = np.array([[-0.10, 0.02, -0.10], [-0.12, 0.0, -0.05]], np.float32)
    return _build_scene(
        rng.uniform(0, 1, (B, 8, 24, 3)).astype(np.float32),
        rng.uniform(0, 1, (B, 16, 48, 3)).astype(np.float32),
        t_prev,
        t_next,
    )


def _disparities(depth, shapes):
    """Constant-depth sigmoid maps plus a mild texture so the smoothness is not trivially 0."""
    rng = np.random.default_rng(1)
    out = []
    for h, w in shapes:
        base = _sigmoid_for_depth(depth)
        out.append(
            jnp.asarray(base * (1.0 + 0.01 * rng.standard_normal((B, h, w, 1))), jnp.float32)
        )
    return tuple(out)


FEATDEPTH_SHAPES = [(H // 2 ** (s + 1), W // 2 ** (s + 1)) for s in range(4)]  # H/2 .. H/16
MONODEPTH2_SHAPES = [(H // 2**s, W // 2**s) for s in range(4)]  # H .. H/8

BASE = ObjectiveConfig()  # mono: auto-masking, FeatDepth smoothness, feature-metric term
NO_AUTOMASK = ObjectiveConfig(automask=False)
PHOTOMETRIC_ONLY = ObjectiveConfig(smoothness="none", use_feature_metric=False)
MONODEPTH2 = ObjectiveConfig(smoothness="monodepth2", use_robust_l1=False)


class _Compiled:
    """One jitted objective per config, built on first use and kept for the module.

    Each is wrapped in ``chex.assert_max_traces(n=1)``: every later call in any test (new values,
    same shapes) must reuse the first trace.
    """

    def __init__(self):
        self.cache = {}

    def __call__(self, config):
        if config not in self.cache:

            def fn(d, sc, key):
                return featdepth_objective(
                    d,
                    sc["target"],
                    sc["sources"],
                    sc["source_T"],
                    sc["K"],
                    sc["phi_target"],
                    sc["phi_sources"],
                    config=config,
                    rng=key,
                )

            # chex keys its trace counter on the function's name (and source/stack): one per config.
            fn.__name__ = f"objective_{len(self.cache)}"
            self.cache[config] = jax.jit(chex.assert_max_traces(fn, n=1))
        return self.cache[config]


@pytest.fixture(scope="module")
def compiled():
    chex.clear_trace_counter()
    return _Compiled()


def np_smoothness(x, image, orders, coef, normalize):
    """docs/method.md §4.3 in numpy (np.diff; the image block-averaged to x's size)."""
    x = np.asarray(x, np.float64)
    if normalize:
        x = x / (x.mean(axis=(1, 2), keepdims=True) + 1e-7)
    b, hh, ww, c = image.shape
    h, w = x.shape[1:3]
    img = np.asarray(image, np.float64).reshape(b, h, hh // h, w, ww // w, c).mean(axis=(2, 4))
    ops = []
    if 1 in orders:
        ops += [lambda a: np.diff(a, axis=2), lambda a: np.diff(a, axis=1)]
    if 2 in orders:
        ops += [
            lambda a: np.diff(a, n=2, axis=2),
            lambda a: np.diff(np.diff(a, axis=2), axis=1),
            lambda a: np.diff(np.diff(a, axis=1), axis=2),
            lambda a: np.diff(a, n=2, axis=1),
        ]
    # A term with no valid difference (a 1-row map has no dy) contributes 0, as documented in losses.
    return sum(
        (np.abs(op(x)) * np.exp(-coef * np.abs(op(img)).mean(-1, keepdims=True))).mean()
        for op in ops
        if op(x).size
    )


@pytest.fixture(scope="module")
def base_results(scene, compiled):
    f = compiled(BASE)
    key = jax.random.key(0)
    true = f(_disparities(TRUE_DEPTH, FEATDEPTH_SHAPES), scene, key)
    wrong = [f(_disparities(d, FEATDEPTH_SHAPES), scene, key) for d in WRONG_DEPTHS]
    return true, wrong


# ---------------------------------------------------------------- config
def test_config_defaults_resolution_and_validation():
    c = ObjectiveConfig()
    assert (c.use_automask, c.normalize, c.orders) == (True, True, (1, 2))
    ms = ObjectiveConfig(stereo=True)
    assert (ms.use_automask, ms.normalize) == (False, False)  # MS: neither (docs/method.md §4)
    assert ObjectiveConfig(stereo=True, automask=True).use_automask
    md2 = ObjectiveConfig(smoothness="monodepth2", stereo=True)
    assert (md2.orders, md2.normalize) == ((1,), True)
    assert ObjectiveConfig(smooth_orders=[2, 1]).smooth_orders == (1, 2)
    hash(ObjectiveConfig(smooth_orders=[2]))  # static jit argument: must be hashable
    for bad in [
        dict(smoothness="tv"),
        dict(smooth_orders=(3,)),
        dict(smooth_orders=()),
        dict(smoothness="monodepth2", smooth_orders=(1, 2)),
        dict(smoothness="monodepth2", normalize_disp=False),
        dict(num_scales=0),
        dict(min_depth=10.0, max_depth=1.0),
    ]:
        with pytest.raises(ValueError):
            ObjectiveConfig(**bad)


def test_input_errors_name_the_argument(scene):
    d = _disparities(TRUE_DEPTH, FEATDEPTH_SHAPES)
    args = (scene["target"], scene["sources"], scene["source_T"], scene["K"])
    with pytest.raises(ValueError, match="disparities"):
        featdepth_objective(d[:3], *args, scene["phi_target"], scene["phi_sources"], config=BASE)
    with pytest.raises(ValueError, match="phi_target"):
        featdepth_objective(d, *args, None, None, config=BASE)
    with pytest.raises(ValueError, match="source_T"):
        featdepth_objective(
            d,
            *args[:2],
            args[2][:, :2],
            args[3],
            scene["phi_target"],
            scene["phi_sources"],
            config=BASE,
        )


# ---------------------------------------------------------------- behaviour
def test_true_depth_beats_wrong_depth(base_results):
    (_, true), wrong = base_results
    for _, terms in wrong:
        for s in range(4):
            assert float(true[f"photometric_s{s}"]) < float(terms[f"photometric_s{s}"])
        assert float(true["photometric"]) < 0.8 * float(terms["photometric"])
        assert float(true["feature_metric"]) < float(terms["feature_metric"])
    # With the true depth most pixels prefer a warp over staying put.
    assert float(true["automask_fraction"]) > 0.5


def test_terms_finite_with_expected_signs(base_results):
    (total, terms), _ = base_results
    for k, v in terms.items():
        assert np.isfinite(float(v)), k
    assert float(terms["photometric"]) > 0
    assert float(terms["smoothness"]) >= 0 and float(terms["feature_metric"]) >= 0
    assert 0 <= float(terms["automask_fraction"]) <= 1 and 0 <= float(terms["valid_fraction"]) <= 1
    np.testing.assert_allclose(
        float(total),
        float(terms["photometric"] + terms["smoothness"] + terms["feature_metric"]),
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        float(terms["photometric"]),
        sum(float(terms[f"photometric_s{s}"]) for s in range(4)) / 4,
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        float(terms["smoothness"]),
        sum(1e-3 * float(terms[f"smoothness_s{s}"]) / (2**s * 4) for s in range(4)),
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        float(terms["feature_metric"]), 1e-3 * float(terms["feature_metric_raw"]), rtol=1e-6
    )


def test_matches_per_source_loop_reference(scene, compiled):
    """Without auto-masking, the objective equals docs/method.md §4.5 written out by source."""
    d = _disparities(3.0, FEATDEPTH_SHAPES)
    _, terms = compiled(NO_AUTOMASK)(d, scene, jax.random.key(0))

    @jax.jit
    def reference(d, sc):
        tgt, K = sc["target"], sc["K"]
        ph, sm = 0.0, 0.0
        for s in range(4):
            up = jax.image.resize(d[s], (B, H, W, 1), "linear", antialias=False)[..., 0]
            depth = 1.0 / (0.01 + (10.0 - 0.01) * up)
            errs = [
                losses.photometric_error(
                    geometry.warp(sc["sources"][:, j], depth, K, sc["source_T"][:, j])[0], tgt
                )
                for j in range(3)
            ]
            ph += jnp.min(jnp.stack(errs), axis=0).mean() / 4
            sm += (
                1e-3
                * losses.featdepth_smoothness(d[s], tgt, normalize=True, orders=(1, 2))
                / (2**s * 4)
            )
        up = jax.image.resize(d[0], (B, H // 2, W // 2, 1), "linear", antialias=False)[..., 0]
        depth = 1.0 / (0.01 + (10.0 - 0.01) * up)
        K_half = K.at[:, :2].multiply(0.5)
        fms = [
            losses.robust_l1(
                sc["phi_target"],
                geometry.warp(sc["phi_sources"][:, j], depth, K_half, sc["source_T"][:, j])[0],
            )
            for j in range(3)
        ]
        return ph, sm, 1e-3 * jnp.min(jnp.stack(fms), axis=0).mean()

    ph, sm, fm = reference(d, scene)
    np.testing.assert_allclose(float(terms["photometric"]), float(ph), rtol=1e-5)
    np.testing.assert_allclose(float(terms["smoothness"]), float(sm), rtol=1e-5)
    np.testing.assert_allclose(float(terms["feature_metric"]), float(fm), rtol=1e-5)
    assert "automask_fraction" not in terms


def test_switches_change_only_their_terms(scene, compiled, base_results):
    (_, base), _ = base_results
    d = _disparities(TRUE_DEPTH, FEATDEPTH_SHAPES)
    key = jax.random.key(0)  # same key as base_results: the same auto-masking noise
    _, no_mask = compiled(NO_AUTOMASK)(d, scene, key)
    _, ph_only = compiled(PHOTOMETRIC_ONLY)(d, scene, key)
    # Auto-masking only touches the photometric terms; its minimum runs over more candidates.
    for k in ["smoothness", "feature_metric"] + [f"smoothness_s{s}" for s in range(4)]:
        assert float(no_mask[k]) == pytest.approx(float(base[k]), rel=1e-6), k
    for s in range(4):
        assert float(base[f"photometric_s{s}"]) <= float(no_mask[f"photometric_s{s}"]) + 1e-4
    assert float(base["photometric"]) < float(no_mask["photometric"])
    # Photometric only: exact zeros elsewhere, the photometric terms unchanged.
    assert float(ph_only["smoothness"]) == 0.0 and float(ph_only["feature_metric"]) == 0.0
    for k in ["photometric", "automask_fraction"] + [f"photometric_s{s}" for s in range(4)]:
        assert float(ph_only[k]) == pytest.approx(float(base[k]), rel=1e-6), k
    assert float(ph_only["total"]) == pytest.approx(float(base["photometric"]), rel=1e-6)


def test_monodepth2_decoder_and_variant(scene, compiled):
    """Disparities at H..H/8 (the FM term resizes scale 0 to H/2); Monodepth2 smoothness and L1."""
    f = compiled(MONODEPTH2)
    key = jax.random.key(3)
    d_true = _disparities(TRUE_DEPTH, MONODEPTH2_SHAPES)
    _, true = f(d_true, scene, key)
    for depth in WRONG_DEPTHS:
        _, wrong = f(_disparities(depth, MONODEPTH2_SHAPES), scene, key)
        assert float(true["photometric"]) < float(wrong["photometric"])
        assert float(true["feature_metric"]) < float(wrong["feature_metric"])
    # Monodepth2 smoothness: first order, coefficient 1, normalised even though scale 0 is at H.
    want_sm = sum(
        1e-3 * np_smoothness(d, scene["target"], (1,), 1.0, True) / (2**s * 4)
        for s, d in enumerate(d_true)
    )
    assert float(true["smoothness"]) == pytest.approx(want_sm, rel=1e-4)


def test_compiles_once_for_new_values(scene, compiled):
    step = compiled(BASE)  # wrapped in chex.assert_max_traces(n=1)
    a, _ = step(_disparities(TRUE_DEPTH, FEATDEPTH_SHAPES), scene, jax.random.key(0))
    moved = dict(scene, target=scene["target"] * 0.9)
    b, _ = step(
        _disparities(4.0, FEATDEPTH_SHAPES), moved, jax.random.key(1)
    )  # new values, same shapes
    assert float(a) != float(b)
    # A genuinely new trace of the same wrapped function would be refused.
    with pytest.raises(AssertionError, match="traced > 1"):
        step(
            _disparities(TRUE_DEPTH, FEATDEPTH_SHAPES),
            dict(scene, target=scene["target"][:, :16]),
            jax.random.key(0),
        )


@pytest.mark.slow  # compiling value_and_grad of the full objective: ~20 s CPU, ~40 s on a busy 2-core box
def test_gradient_wrt_disparities_is_finite(scene):
    def loss(d):
        return featdepth_objective(
            d,
            scene["target"],
            scene["sources"],
            scene["source_T"],
            scene["K"],
            scene["phi_target"],
            scene["phi_sources"],
            config=BASE,
            rng=jax.random.key(0),
        )[0]

    value, grads = jax.jit(jax.value_and_grad(loss))(_disparities(3.0, FEATDEPTH_SHAPES))
    assert np.isfinite(float(value))
    for s, g in enumerate(grads):
        g = np.asarray(g)
        assert g.shape == (B,) + FEATDEPTH_SHAPES[s] + (1,)
        assert np.isfinite(g).all() and np.abs(g).max() > 0, s
    # Depth 3 is too far: the gradient of the total wrt the finest disparity points to larger
    # disparity (closer, towards the true depth 2) on average.
    assert float(np.asarray(grads[0]).mean()) < 0


# ---------------------------------------------------------------- FeatureNet objective
def test_autoencoder_objective_terms(scene):
    image = scene["target"]
    rng = np.random.default_rng(5)
    feats = tuple(
        jnp.asarray(rng.normal(size=(B, H // 2 ** (i + 1), W // 2 ** (i + 1), c)), jnp.float32)
        for i, c in enumerate((4, 8, 8, 16, 16))
    )
    # Half-pixel bilinear downsampling by an even factor f averages the two middle pixels of each
    # block of f along each axis: perfect reconstructions built in numpy.
    im = np.asarray(image, np.float64)
    perfect = [im]
    for f in (2, 4, 8):
        lo = f // 2 - 1
        rows = 0.5 * (im[:, lo::f] + im[:, lo + 1 :: f])
        perfect.append(0.5 * (rows[:, :, lo::f] + rows[:, :, lo + 1 :: f]))
    perfect = tuple(jnp.asarray(p, jnp.float32) for p in perfect)
    # targets sampled straight from the image: the joint model's rule (the cascade: test_losses)
    cfg = ObjectiveConfig(alpha=2e-3, beta=3e-3, rec_weight=2.0, rec_targets="direct")
    f = jax.jit(autoencoder_objective, static_argnames="config")
    total, terms = f(perfect, image, feats, config=cfg)
    assert float(terms["rec"]) == pytest.approx(2.0 * 0.15e-3, rel=1e-3)  # SSIM 0, rho = 1e-3
    assert float(terms["dis"]) < 0 < float(terms["cvt"])
    assert float(total) == pytest.approx(
        float(terms["rec"] + terms["dis"] + terms["cvt"]), rel=1e-6
    )
    # (-alpha D1(f_i) + beta D2(f_i)) / (2^i * 5), edge coefficient 1, no normalisation.
    want_dis = sum(
        -2e-3 * np_smoothness(x, image, (1,), 1.0, False) / (2**i * 5) for i, x in enumerate(feats)
    )
    want_cvt = sum(
        3e-3 * np_smoothness(x, image, (2,), 1.0, False) / (2**i * 5) for i, x in enumerate(feats)
    )
    assert float(terms["dis"]) == pytest.approx(want_dis, rel=1e-5)
    assert float(terms["cvt"]) == pytest.approx(want_cvt, rel=1e-5)
    # L_dis rewards feature gradients: doubling the features doubles its (negative) value; worse
    # reconstructions raise L_rec.
    _, big = f(tuple(0.5 * r for r in perfect), image, tuple(2 * x for x in feats), config=cfg)
    assert float(big["dis"]) == pytest.approx(2 * float(terms["dis"]), rel=1e-5)
    assert float(big["rec"]) > 10 * float(terms["rec"])
