"""Tests of fmdepth_jax.losses against independent expectations.

The numpy references below are written from the formulas of docs/method.md §4 and §5 with explicit
loops (SSIM windows, reflection by index arithmetic) or numpy's own primitives (np.diff), not from
the JAX code.
"""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fmdepth_jax import losses

B, H, W, C = 2, 16, 48, 3

_STATIC = {
    "orders",
    "edge_coef",
    "normalize",
    "ssim_weight",
    "use_robust_l1",
    "alpha",
    "beta",
    "height",
    "width",
    "cascade",
}


class _Jitted:
    """``L.name`` is ``losses.name`` under jit (config-like arguments static), built once.

    Eager dispatch of these many small ops is much slower on CPU than one compiled program.
    """

    def __init__(self):
        self._cache = {}

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in self._cache:
            fn = getattr(losses, name)
            static = [p for p in inspect.signature(fn).parameters if p in _STATIC]
            self._cache[name] = jax.jit(fn, static_argnames=static)
        return self._cache[name]


L = _Jitted()


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.05, 0.95, (B, H, W, C)).astype(np.float32)
    # y correlated with x so SSIM is in a realistic range, not near zero everywhere.
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1).astype(np.float32)
    return x, y


# ---------------------------------------------------------------- numpy references
def _reflect(i, n):
    """Index of a reflection-padded (edge not repeated) array of length n."""
    if i < 0:
        return -i
    if i >= n:
        return 2 * (n - 1) - i
    return i


def np_ssim_loss(x, y):
    x = x.astype(np.float64)
    y = y.astype(np.float64)
    b, h, w, c = x.shape
    out = np.zeros((b, h, w, c))
    c1, c2 = 0.01**2, 0.03**2
    for i in range(h):
        for j in range(w):
            rows = [_reflect(i + d, h) for d in (-1, 0, 1)]
            cols = [_reflect(j + d, w) for d in (-1, 0, 1)]
            wx = np.stack([x[:, r, q] for r in rows for q in cols])  # [9,B,C]
            wy = np.stack([y[:, r, q] for r in rows for q in cols])
            mx, my = wx.mean(0), wy.mean(0)
            sx = (wx**2).mean(0) - mx**2
            sy = (wy**2).mean(0) - my**2
            sxy = (wx * wy).mean(0) - mx * my
            ssim = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sx + sy + c2))
            out[:, i, j] = np.clip((1 - ssim) / 2, 0, 1)
    return out.mean(-1)


def np_robust_l1(x, y):
    return np.sqrt((x.astype(np.float64) - y) ** 2 + 1e-6).mean(-1)


def np_area(img, h, w):
    b, hh, ww, c = img.shape
    return img.reshape(b, h, hh // h, w, ww // w, c).mean(axis=(2, 4))


def np_smoothness(x, img, orders, coef):
    """Edge-aware smoothness with np.diff: dx along axis 2, dy along axis 1."""
    x = x.astype(np.float64)
    img = np_area(img.astype(np.float64), x.shape[1], x.shape[2])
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
    total = 0.0
    for op in ops:
        weight = np.exp(-coef * np.abs(op(img)).mean(-1, keepdims=True))
        total += (np.abs(op(x)) * weight).mean()
    return total


# ---------------------------------------------------------------- photometric maps
def test_robust_l1_and_l1_formula(images):
    x, y = images
    np.testing.assert_allclose(L.robust_l1(x, y), np_robust_l1(x, y), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(L.l1(x, y), np.abs(x - y).mean(-1), rtol=1e-5, atol=1e-7)
    # Identical inputs: rho = sqrt(1e-6) = 1e-3 exactly, plain L1 = 0.
    np.testing.assert_allclose(L.robust_l1(x, x), 1e-3, rtol=1e-5)
    assert float(jnp.abs(L.l1(x, x)).max()) == 0.0


@pytest.mark.parametrize("shape", [(1, 2, 2, 3), (2, 2, 5, 1), (1, 5, 2, 4), (1, 3, 3, 2)])
def test_ssim_loss_on_the_smallest_maps_matches_loop_reference(shape):
    # Two-pixel axes are where reflection padding folds back onto the map itself.
    rng = np.random.default_rng(sum(shape))
    x, y = (rng.uniform(size=shape).astype(np.float32) for _ in range(2))
    np.testing.assert_allclose(L.ssim_loss(x, y), np_ssim_loss(x, y), atol=2e-5)


def test_ssim_loss_matches_loop_reference(images):
    x, y = images
    got = np.asarray(L.ssim_loss(x, y))
    assert got.shape == (B, H, W)
    np.testing.assert_allclose(got, np_ssim_loss(x, y), atol=2e-5)
    # A map against itself is perfectly similar.
    np.testing.assert_allclose(L.ssim_loss(x, x), 0.0, atol=1e-5)


@pytest.mark.parametrize("use_robust", [True, False])
def test_photometric_error_matches_reference(images, use_robust):
    x, y = images
    rho = np_robust_l1(x, y) if use_robust else np.abs(x.astype(np.float64) - y).mean(-1)
    want = 0.85 * np_ssim_loss(x, y) + 0.15 * rho
    got = L.photometric_error(x, y, ssim_weight=0.85, use_robust_l1=use_robust)
    np.testing.assert_allclose(got, want, atol=2e-5)
    # The default arguments are the FeatDepth ones.
    np.testing.assert_allclose(
        L.photometric_error(x, y), 0.85 * np_ssim_loss(x, y) + 0.15 * np_robust_l1(x, y), atol=2e-5
    )


@pytest.mark.parametrize("use_robust", [True, False])
def test_photometric_error_many_equals_per_candidate(images, use_robust):
    x, y = images
    rng = np.random.default_rng(9)
    cands = np.clip(x[:, None] + rng.normal(0, 0.1, (B, 3) + x.shape[1:]), 0, 1).astype(np.float32)
    got = np.asarray(L.photometric_error_many(cands, y, ssim_weight=0.85, use_robust_l1=use_robust))
    assert got.shape == (B, 3, H, W)
    rho = np_robust_l1 if use_robust else (lambda a, b: np.abs(a.astype(np.float64) - b).mean(-1))
    for k in range(3):
        want = 0.85 * np_ssim_loss(cands[:, k], y) + 0.15 * rho(cands[:, k], y)
        np.testing.assert_allclose(got[:, k], want, atol=2e-5)


def test_feature_metric_error_is_channel_mean_rho():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(B, 4, 6, 8)).astype(np.float32)
    b = rng.normal(size=(B, 4, 6, 8)).astype(np.float32)
    np.testing.assert_allclose(L.feature_metric_error(a, b), np_robust_l1(a, b), rtol=1e-5)


# ---------------------------------------------------------------- resizing
def test_area_resize_block_mean_and_adaptive_windows():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(B, 8, 12, 3)).astype(np.float32)
    np.testing.assert_allclose(L.area_resize(x, 4, 3), np_area(x, 4, 3), rtol=1e-5, atol=1e-6)
    # Non-integer factor 8 -> 3 rows: torch's adaptive windows are [0,3), [2,6), [5,8).
    got = np.asarray(L.area_resize(x, 3, 12))
    want = np.stack([x[:, 0:3].mean(1), x[:, 2:6].mean(1), x[:, 5:8].mean(1)], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_bilinear_resize_half_pixel_with_edge_clamp():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(1, 3, 4, 1)).astype(np.float32)
    got = np.asarray(L.bilinear_resize(x, 6, 8))[0, ..., 0]

    def interp_1d(n_in, n_out):
        m = np.zeros((n_out, n_in))
        for i in range(n_out):
            s = min(max((i + 0.5) * n_in / n_out - 0.5, 0.0), n_in - 1)
            i0 = int(np.floor(s))
            i1 = min(i0 + 1, n_in - 1)
            m[i, i0] += 1 - (s - i0)
            m[i, i1] += s - i0
        return m

    want = interp_1d(3, 6) @ x[0, ..., 0] @ interp_1d(4, 8).T
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- min reprojection
def test_min_reprojection_hand_built():
    reproj = np.array([[[[1.0, 5.0, 3.0]], [[4.0, 2.0, 6.0]]]], np.float32)  # [1,2,1,3]
    ident = np.array([[[[0.5, 9.0, 9.0]], [[9.0, 9.0, 2.9]]]], np.float32)
    m, mask = L.min_reprojection(jnp.asarray(reproj), None)
    np.testing.assert_allclose(m, [[[1.0, 2.0, 3.0]]])
    assert mask.dtype == jnp.bool_ and bool(mask.all())
    m, mask = L.min_reprojection(jnp.asarray(reproj), jnp.asarray(ident), jax.random.key(0))
    np.testing.assert_allclose(m, [[[0.5, 2.0, 2.9]]], atol=1e-4)
    np.testing.assert_array_equal(mask, [[[False, True, False]]])


def test_min_reprojection_noise_breaks_ties_at_1e5():
    shape = (2, 1, 32, 32)
    value = jnp.full(shape, 0.25, jnp.float32)
    # Without a key, an exact tie resolves to the identity (stacked first).
    _, mask = L.min_reprojection(value, value, None)
    assert not bool(mask.any())
    m, mask = L.min_reprojection(value, value, jax.random.key(1))
    frac = float(mask.mean())
    assert 0.3 < frac < 0.7, frac  # the noise sign decides: about half of the pixels each way
    assert float(jnp.abs(m - 0.25).max()) < 6e-5  # perturbation of order 1e-5 only
    # Where the warp wins, the value is the warp's exactly; elsewhere it is identity + noise.
    np.testing.assert_array_equal(np.asarray(m)[np.asarray(mask)], 0.25)


def test_min_reprojection_gradient_goes_to_chosen_entry():
    reproj = jnp.array([[[[1.0, 5.0]], [[4.0, 2.0]]]])
    g = jax.grad(lambda r: L.min_reprojection(r, None)[0].sum())(reproj)
    np.testing.assert_array_equal(g, [[[[1.0, 0.0]], [[0.0, 1.0]]]])


# ---------------------------------------------------------------- smoothness
def _ramp(a, b, h=H // 2, w=W // 2, c0=0.3):
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.broadcast_to((c0 + a * xx + b * yy)[None, :, :, None], (B, h, w, 1)).astype(
        np.float32
    )


def test_smoothness_constant_is_zero(images):
    x, _ = images
    disp = np.full((B, H // 2, W // 2, 1), 0.4, np.float32)
    for orders in [(1,), (2,), (1, 2)]:
        assert float(L.featdepth_smoothness(disp, x, normalize=False, orders=orders)) == 0.0
        # Normalised (values ~1): only float32 rounding of the division remains (ulp ~1.2e-7).
        assert float(L.featdepth_smoothness(disp, x, orders=orders)) == pytest.approx(0.0, abs=1e-6)
    assert float(L.monodepth2_smoothness(disp, x)) == pytest.approx(0.0, abs=1e-6)


def test_smoothness_linear_ramp_hand_computed():
    a, b = 0.01, 0.02
    disp = _ramp(a, b)
    flat = np.full((B, H, W, 3), 0.5, np.float32)  # flat image: every edge weight is 1
    second = L.featdepth_smoothness(disp, flat, normalize=False, orders=(2,))
    assert float(second) == pytest.approx(0.0, abs=1e-7)
    first = L.featdepth_smoothness(disp, flat, normalize=False, orders=(1,))
    assert float(first) == pytest.approx(a + b, rel=1e-5)
    both = L.featdepth_smoothness(disp, flat, normalize=False, orders=(1, 2))
    assert float(both) == pytest.approx(a + b, rel=1e-5)
    # Mean normalisation divides the slopes by the mean disparity.
    mean = disp.mean()
    normed = L.featdepth_smoothness(disp, flat, normalize=True, orders=(1,))
    assert float(normed) == pytest.approx((a + b) / mean, rel=1e-4)
    assert float(L.monodepth2_smoothness(disp, flat)) == pytest.approx((a + b) / mean, rel=1e-4)


def test_smoothness_edge_weights_drop_at_image_edge():
    a = 0.01
    h, w = H // 2, W // 2
    disp = _ramp(a, 0.0, h, w)
    # Step of height 0.6 between columns k-1 and k of the half-resolution image; built at full
    # resolution in 2x2 blocks so that the area downsampling keeps it exact.
    k, step = 7, 0.6
    small = np.full((B, h, w, 3), 0.2, np.float32)
    small[:, :, k:] += step
    image = np.repeat(np.repeat(small, 2, axis=1), 2, axis=2)
    for coef, fn in [
        (0.5, lambda d, i: L.featdepth_smoothness(d, i, normalize=False, orders=(1,))),
        (1.0, lambda d, i: L.edge_aware_smoothness(d, i, orders=(1,), edge_coef=1.0)),
    ]:
        # Only the dx term at the step has weight exp(-coef * step); dy of a horizontal ramp is 0.
        want = a * ((w - 2) + np.exp(-coef * step)) / (w - 1)
        got = float(fn(disp, image))
        assert got == pytest.approx(want, rel=1e-5)
        assert got < a  # lower than over a flat image
    # Monodepth2's variant uses coefficient 1 on the normalised disparity.
    want = a / disp.mean() * ((w - 2) + np.exp(-step)) / (w - 1)
    assert float(L.monodepth2_smoothness(disp, image)) == pytest.approx(want, rel=1e-4)


@pytest.mark.parametrize("orders,coef", [((1,), 0.5), ((2,), 1.0), ((1, 2), 0.5)])
def test_smoothness_matches_numpy_diff_reference(images, orders, coef):
    x, _ = images
    rng = np.random.default_rng(4)
    feat = rng.normal(size=(B, H // 4, W // 4, 5)).astype(np.float32)
    got = L.edge_aware_smoothness(feat, x, orders=orders, edge_coef=coef)
    np.testing.assert_allclose(got, np_smoothness(feat, x, orders, coef), rtol=1e-5)


# ---------------------------------------------------------------- FeatureNet losses
def test_feature_regularization_weights_and_signs(images):
    x, _ = images
    rng = np.random.default_rng(5)
    feats = [rng.normal(size=(B, H // 2**i, W // 2**i, 4)).astype(np.float32) for i in range(3)]
    alpha, beta = 2e-3, 3e-3
    dis, cvt = L.feature_regularization(feats, x, alpha=alpha, beta=beta)
    want_dis = sum(
        -alpha * np_smoothness(f, x, (1,), 1.0) / (2**i * 3) for i, f in enumerate(feats)
    )
    want_cvt = sum(beta * np_smoothness(f, x, (2,), 1.0) / (2**i * 3) for i, f in enumerate(feats))
    assert float(dis) == pytest.approx(want_dis, rel=1e-5)
    assert float(cvt) == pytest.approx(want_cvt, rel=1e-5)
    assert float(dis) < 0 < float(cvt)


def test_smoothness_of_maps_too_small_for_a_difference(images):
    x, _ = images
    rng = np.random.default_rng(8)
    row = rng.normal(size=(B, 1, 3, 4)).astype(np.float32)  # e.g. the H/32 feature of a 32x96 image
    # No vertical differences exist: only dx (first order) and dxx (second order) terms remain.
    got1 = L.edge_aware_smoothness(row, x, orders=(1,), edge_coef=1.0)
    img = np_area(x.astype(np.float64), 1, 3)
    want1 = (
        np.abs(np.diff(row, axis=2)) * np.exp(-np.abs(np.diff(img, axis=2)).mean(-1, keepdims=True))
    ).mean()
    assert float(got1) == pytest.approx(want1, rel=1e-5)
    got2 = L.edge_aware_smoothness(row, x, orders=(2,), edge_coef=1.0)
    w2 = np.exp(-np.abs(np.diff(img, n=2, axis=2)).mean(-1, keepdims=True))
    assert float(got2) == pytest.approx((np.abs(np.diff(row, n=2, axis=2)) * w2).mean(), rel=1e-5)
    assert np.isfinite(
        float(L.convergent_loss(rng.normal(size=(B, 1, 1, 4)).astype(np.float32), x))
    )


def test_reconstruction_loss_perfect_and_imperfect(images):
    x, _ = images

    def half_pixel_bilinear_even_factor(img, f):
        # For an even factor f the half-pixel sample of output i lies midway between input pixels
        # f*i + f/2 - 1 and f*i + f/2 along each axis: a 2x2 average.
        lo = f // 2 - 1
        rows = 0.5 * (img[:, lo::f] + img[:, lo + 1 :: f])
        return 0.5 * (rows[:, :, lo::f] + rows[:, :, lo + 1 :: f])

    def box_mean(img, f):
        # halving f/2 times, each a 2x2 mean, averages the whole f x f cell
        b, h, w, c = img.shape
        return img.reshape(b, h // f, f, w // f, f, c).mean(axis=(2, 4))

    # Perfect reconstructions: SSIM loss 0, robust L1 = 1e-3 -> 0.15e-3 per scale, averaged (to
    # 1e-6: float32 SSIM of equal maps is 1 only up to the cancellation in E[x^2] - mu^2).
    perfect = pytest.approx(0.15e-3, abs=1e-6)
    # cascade (the authors' FeatureNet pre-training): each target halved from the previous one
    cascade = [x] + [box_mean(x, 2**s) for s in (1, 2, 3)]
    assert float(L.reconstruction_loss(cascade, x)) == perfect
    worse = [r * 0.7 for r in cascade]
    assert float(L.reconstruction_loss(worse, x)) > 10 * 0.15e-3
    # direct (their joint model): each target sampled straight from the full image
    direct = [x] + [half_pixel_bilinear_even_factor(x, 2**s) for s in (1, 2, 3)]
    assert float(L.reconstruction_loss(direct, x, cascade=False)) == perfect
    # the two differ from H/4 on (at H/2 both are the 2x2 mean)
    assert float(L.reconstruction_loss(direct, x)) > 2 * 0.15e-3
    assert float(L.reconstruction_loss(cascade[:2], x, cascade=False)) == perfect


def test_abs_zero_subgradient_has_torchs_gradient():
    x = jnp.array([-2.0, -0.5, 0.0, 0.0, 0.5, 3.0])
    np.testing.assert_array_equal(losses.abs_zero_subgradient(x), np.abs(np.asarray(x)))
    g = jax.grad(lambda v: losses.abs_zero_subgradient(v).sum())(x)
    np.testing.assert_array_equal(g, [-1, -1, 0, 0, 1, 1])  # torch.abs: sign(x), 0 at 0
    assert float(jax.grad(jnp.abs)(0.0)) == 1.0  # why the function exists


def test_smoothness_gradient_is_zero_on_flat_features():
    """A feature map with equal neighbours (a ReLU's zeros) gets no gradient from L_dis / L_cvt."""
    img = jnp.asarray(np.random.default_rng(3).uniform(size=(1, 8, 8, 3)), jnp.float32)
    flat = jnp.zeros((1, 8, 8, 2))
    for fn in (losses.discriminative_loss, losses.convergent_loss):
        g = jax.grad(lambda f: fn(f, img))(flat)
        np.testing.assert_array_equal(g, np.zeros_like(g))


# ---------------------------------------------------------------- gradients
@pytest.fixture(scope="module")
def small():
    rng = np.random.default_rng(6)
    x = rng.uniform(0.1, 0.9, (1, 6, 7, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0.05, 0.95)
    return x, y


def test_check_grads_photometric_maps(small):
    x, y = small
    with jax.enable_x64(True):
        x, y = jnp.asarray(x, jnp.float64), jnp.asarray(y, jnp.float64)
        for fn in [
            losses.robust_l1,
            losses.l1,
            losses.ssim_loss,
            losses.photometric_error,
            losses.feature_metric_error,
        ]:
            # jit: check_grads evaluates the function many times; eager dispatch is far slower.
            check_grads(jax.jit(fn), (x, y), order=1, modes=("rev",), atol=1e-5, rtol=1e-4)
        many = jnp.stack([x, 0.5 * (x + y)], axis=1)  # [1,2,6,7,3]
        check_grads(
            jax.jit(losses.photometric_error_many),
            (many, y),
            order=1,
            modes=("rev",),
            atol=1e-5,
            rtol=1e-4,
        )


def test_check_grads_min_reprojection_and_smoothness(small):
    x, y = small
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        reproj = jnp.asarray(rng.uniform(0.1, 1.0, (1, 3, 6, 7)))
        ident = jnp.asarray(rng.uniform(0.1, 1.0, (1, 3, 6, 7)))
        check_grads(
            jax.jit(lambda r, i: losses.min_reprojection(r, i)[0]),
            (reproj, ident),
            order=1,
            modes=("rev",),
        )
        img = jnp.asarray(np.repeat(np.repeat(x, 2, 1), 2, 2))  # [1,12,14,3]
        # Random maps have some differences within ~1e-4 of the |.| kink: keep the finite
        # difference step well below that (float64 makes this accurate).
        disp = jnp.asarray(rng.uniform(0.1, 0.9, (1, 6, 7, 1)))
        for fn in [losses.featdepth_smoothness, losses.monodepth2_smoothness]:
            check_grads(jax.jit(fn), (disp, img), order=1, modes=("rev",), eps=1e-6)
        feats = (
            jnp.asarray(rng.normal(size=(1, 6, 7, 4))),
            jnp.asarray(rng.normal(size=(1, 3, 3, 4))),
        )
        check_grads(
            jax.jit(lambda f0, f1: sum(losses.feature_regularization((f0, f1), img))),
            feats,
            order=1,
            modes=("rev",),
            eps=1e-6,
        )
        recs = (jnp.asarray(y), jnp.asarray(y[:, ::2, ::2]))
        check_grads(
            jax.jit(lambda r0, r1: losses.reconstruction_loss((r0, r1), jnp.asarray(x))),
            recs,
            order=1,
            modes=("rev",),
        )
