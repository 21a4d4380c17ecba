"""Loss landscapes: minimum at the truth on real synthetic views, autodiff vs finite differences,
vmap vs a Python loop, and basin widths of analytic toy losses against hand-computed values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import geometry, losses
from fmdepth_jax.analysis import landscape
from fmdepth_jax.data.synthetic import FAR_DEPTH_M, SyntheticSource

H, W = 64, 192


@pytest.fixture(scope="module")
def views():
    """One synthetic target/source pair (frames n, n+1) with its true depth, pose and masks."""
    src = SyntheticSource(
        "test", num_samples=10, height=H, width=W, frame_ids=(0, 1), frames_per_world=10
    )
    s = src.load(src[3])
    images = s["images"].astype(np.float32) / 255.0
    K = geometry.scale_intrinsics(s["K_norm"][None], H, W)
    depth = s["depth_gt"][None]
    textured = ~s["textureless"][None]
    textureless = s["textureless"][None] & (depth < FAR_DEPTH_M)
    assert textured.mean() > 0.2 and textureless.mean() > 0.05, "sample lacks one of the pixel sets"
    T = s["poses_gt"][:1]
    weights = np.stack(
        [np.asarray(landscape.pixel_weights(m, depth, K, T)) for m in (textured, textureless)]
    )
    return dict(
        target=images[None, 0], source=images[None, 1], depth=depth, K=K, T=T, weights=weights
    )


def _args(v, weights=None):
    return (
        v["target"],
        v["source"],
        v["depth"],
        v["K"],
        v["T"],
        v["weights"] if weights is None else weights,
    )


# ----------------------------------------------------------------------------------------------
# the photometric landscape has its minimum at the truth on textured pixels
# ----------------------------------------------------------------------------------------------


def test_depth_landscape_minimum_at_true_scale(views):
    xs = landscape.log_scale_grid(0.5, 2.0, 33)
    values, grads = landscape.depth_landscape(*_args(views), xs)
    assert values.shape == grads.shape == (33, 2)
    step = xs[1] - xs[0]
    # Textured pixels (column 0): the minimum is at s = 1 (x = 0) up to one grid step.
    assert abs(xs[np.argmin(values[:, 0])]) <= step + 1e-9
    # ... and it is a real minimum: the loss rises clearly towards both ends of the range.
    assert values[0, 0] > values[:, 0].min() + 0.02 and values[-1, 0] > values[:, 0].min() + 0.01


@pytest.mark.parametrize("param, half_range", [("ry", 0.1), ("tx", 1.0), ("tz", 1.0), ("rx", 0.1)])
def test_pose_landscape_minimum_at_true_pose(views, param, half_range):
    xs = landscape.offset_grid(-half_range, half_range, 33)
    values, _ = landscape.pose_landscape(*_args(views), xs, param)
    assert abs(xs[np.argmin(values[:, 0])]) <= (xs[1] - xs[0]) + 1e-9


def test_pixel_weights_margin_hand_computed():
    """Constant depth D and a pure x-translation t: pixel u lands at u + fx t / D, so a pixel is kept
    iff margin <= u, u + fx t / D <= W-1-margin and margin <= v <= H-1-margin."""
    h, w, depth_m, t, margin = 8, 20, 4.0, 0.5, 2
    K = np.array([[[10.0, 0.0, 9.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]]], np.float32)
    T = np.eye(4, dtype=np.float32)[None].copy()
    T[0, 0, 3] = t  # shift of 10 * 0.5 / 4 = 1.25 px
    mask = np.ones((1, h, w), bool)
    mask[0, 4, 5] = False
    got = np.asarray(
        landscape.pixel_weights(mask, np.full((1, h, w), depth_m, np.float32), K, T, margin=margin)
    )
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    want = (
        (u >= margin)
        & (u + 1.25 <= w - 1 - margin)
        & (v >= margin)
        & (v <= h - 1 - margin)
        & mask[0]
    )
    np.testing.assert_array_equal(got[0], want.astype(np.float32))


def test_pose_parameters_roundtrip(views):
    T = jnp.asarray(views["T"])
    np.testing.assert_allclose(np.asarray(landscape.perturb_pose(T, 2, 0.0)), views["T"], atol=2e-6)
    # Offsetting tx moves only the translation's x by the offset (the pose-net parametrisation).
    moved = np.asarray(landscape.perturb_pose(T, 3, 0.25))
    np.testing.assert_allclose(moved[0, 0, 3] - views["T"][0, 0, 3], 0.25, atol=1e-6)
    np.testing.assert_allclose(moved[0, :3, :3], views["T"][0, :3, :3], atol=2e-6)


# ----------------------------------------------------------------------------------------------
# derivatives: autodiff (forward and reverse) against finite differences of the curve itself
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow  # compiles the reverse-mode curve too: ~30 s on a busy 2-core machine
@pytest.mark.parametrize("sweep", ["depth_scale", "ty"])
def test_gradients_match_finite_differences(views, sweep):
    if sweep == "depth_scale":
        xs, eps = np.linspace(-0.5, 0.6, 12), 1e-3

        def curve(x, derivative="forward"):
            return landscape.depth_landscape(*_args(views), x, derivative=derivative)
    else:
        xs, eps = np.linspace(-0.4, 0.5, 12), 1e-3

        def curve(x, derivative="forward"):
            return landscape.pose_landscape(*_args(views), x, sweep, derivative=derivative)

    _, forward = curve(xs)
    _, reverse = curve(xs, "reverse")
    plus, _ = curve(xs + eps)
    minus, _ = curve(xs - eps)
    central = (plus - minus) / (2 * eps)
    scale = np.abs(central).max(axis=0)
    # Forward (jvp) and reverse (grad) mode are the same derivative up to float rounding.
    np.testing.assert_allclose(forward, reverse, rtol=1e-3, atol=1e-4 * scale.max())
    # Central differences of the sampled loss (float32 values, eps 1e-3): bilinear sampling is
    # piecewise linear, so a few pixels crossing a texel boundary inside +-eps add small errors.
    np.testing.assert_allclose(forward, central, rtol=0.03, atol=0.02 * scale.max())


def test_vmap_matches_python_loop(views):
    xs = np.array([-0.4, -0.1, 0.0, 0.2, 0.5], np.float32)
    values, grads = landscape.depth_landscape(*_args(views), xs)
    target, source, depth, K, T, weights = (jnp.asarray(a) for a in _args(views))

    @jax.jit
    def point(x, w):
        return jax.value_and_grad(
            lambda s: landscape.warp_loss(target, source, depth * jnp.exp(s), K, T, w)
        )(x)

    for i, x in enumerate(xs):
        for j in range(weights.shape[0]):
            v, g = point(jnp.float32(x), weights[j])
            # float32: 1 - SSIM cancels where the warp matches well (near x = 0), so the vmapped and
            # the scalar programs differ by up to ~1e-4 relative; a batching bug would be O(1).
            np.testing.assert_allclose(values[i, j], float(v), rtol=1e-3)
            np.testing.assert_allclose(grads[i, j], float(g), rtol=2e-3, atol=1e-5)


def test_masked_mean_matches_numpy():
    rng = np.random.default_rng(0)
    error = rng.random((2, 4, 5)).astype(np.float32)
    weights = (rng.random((3, 2, 4, 5)) > 0.5).astype(np.float32)
    got = np.asarray(landscape.masked_mean(jnp.asarray(error), jnp.asarray(weights)))
    want = [error[w > 0].mean() for w in weights]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert float(landscape.masked_mean(jnp.asarray(error), jnp.zeros((2, 4, 5)))) == 0.0


def test_feature_landscape_is_aligned_at_half_resolution(views):
    """A feature map that is the image sampled at the H/2 pixel centres (2i, 2j) has its
    feature-metric minimum at the truth only if depth, K and weights are brought to H/2 consistently."""
    phi_t = views["target"][:, ::2, ::2]
    phi_s = views["source"][:, ::2, ::2]
    depth_h, K_h, weights_h = landscape.half_resolution_inputs(
        views["depth"], views["K"], views["weights"]
    )
    assert depth_h.shape == (1, H // 2, W // 2) and weights_h.shape == (2, 1, H // 2, W // 2)
    np.testing.assert_allclose(np.asarray(K_h)[0, :2], views["K"][0, :2] / 2)
    xs = landscape.offset_grid(-0.2, 0.2, 21)
    values, _ = landscape.pose_landscape(
        phi_t, phi_s, depth_h, K_h, views["T"], weights_h, xs, "ry", losses.feature_metric_error
    )
    assert abs(xs[np.argmin(values[:, 0])]) <= (xs[1] - xs[0]) + 1e-9


def test_compare_landscapes_structure(views):
    masks = {"textured": views["weights"][0] > 0, "textureless": views["weights"][1] > 0}
    phi = {"subsampled": lambda x: x[:, ::2, ::2]}
    xs = landscape.log_scale_grid(
        0.5, 2.0, 33
    )  # the grid of the first test: reuses its compilation
    res = landscape.compare_landscapes(
        views["target"],
        views["source"],
        views["depth"],
        views["K"],
        views["T"],
        masks,
        phi,
        log_scales=xs,
        rotation_offsets=xs / 4,
        params=("ry",),
    )
    assert set(res) == {"depth_scale", "ry"}
    assert set(res["ry"]["textureless"]) == {"photometric", "subsampled"}
    curve = res["depth_scale"]["textured"]["photometric"]
    direct, _ = landscape.depth_landscape(*_args(views, views["weights"][0]), xs)
    np.testing.assert_allclose(curve.loss, direct, rtol=1e-5)
    assert curve.basin == landscape.basin_width(xs, curve.grad)
    table = landscape.format_basin_table(res)
    assert "photometric" in table and "subsampled" in table and len(table.splitlines()) == 2 + 4


# ----------------------------------------------------------------------------------------------
# basin width of analytic losses
# ----------------------------------------------------------------------------------------------


def test_basin_width_cosine_well():
    """L = 1 - cos(x - x0): dL/dx = sin(x - x0) points to x0 exactly on (x0 - pi, x0 + pi)."""
    x0 = 0.3
    xs = np.linspace(-5.0, 5.0, 1001)
    b = landscape.basin_width(xs, np.sin(xs - x0), optimum=x0)
    assert not (b.censored_left or b.censored_right)
    np.testing.assert_allclose(
        [b.left, b.right, b.width], [x0 - np.pi, x0 + np.pi, 2 * np.pi], atol=1e-5
    )


def test_basin_width_three_gaussian_wells():
    """Wells of equal depth at -d1, 0, +d2: by symmetry the ridges sit halfway, at -d1/2 and +d2/2
    (the third well shifts them by ~exp(-d^2/8), far below the grid step here)."""
    d1, d2 = 6.0, 8.0
    xs = np.linspace(-10.0, 10.0, 2001)

    def grad(x):  # d/dx of -sum exp(-(x - c)^2 / 2)
        return sum((x - c) * np.exp(-0.5 * (x - c) ** 2) for c in (-d1, 0.0, d2))

    b = landscape.basin_width(xs, grad(xs))
    np.testing.assert_allclose(
        [b.left, b.right, b.width], [-d1 / 2, d2 / 2, (d1 + d2) / 2], atol=1e-3
    )


def test_basin_width_clipped_quadratic_plateaus():
    """L = min(x^2, a^2) left, min(x^2, b^2) right: a flat plateau (zero gradient) is no basin,
    so the edges are -a and +b, located within one grid step."""
    a, b_ = 1.5, 0.7
    xs = np.linspace(-3.0, 3.0, 301)
    g = np.where((xs > -a) & (xs < b_), 2 * xs, 0.0)
    b = landscape.basin_width(xs, g)
    step = xs[1] - xs[0]
    assert abs(b.left + a) <= step and abs(b.right - b_) <= step
    assert abs(b.width - (a + b_)) <= 2 * step


def test_basin_width_censored_and_one_contrary_sample():
    xs = np.linspace(-1.0, 2.0, 31)
    b = landscape.basin_width(xs, 2 * xs)  # L = x^2: the whole range converges
    assert b.censored_left and b.censored_right and b.width == pytest.approx(3.0)
    g = 2 * xs
    g[25] = -0.1  # one sample pointing away ends the basin there (between samples 24 and 25)
    b = landscape.basin_width(xs, g)
    assert not b.censored_right and xs[24] < b.right < xs[25] and b.censored_left
    # The nearest sample pointing away: the basin ends at the optimum on that side.
    g = 2 * xs
    g[11] = -1.0  # x = 0.1
    assert landscape.basin_width(xs, g).right == 0.0


def test_basin_width_rejects_bad_input():
    xs = np.linspace(-1, 1, 5)
    with pytest.raises(ValueError, match="increasing"):
        landscape.basin_width(xs[::-1], xs)
    with pytest.raises(ValueError, match="outside"):
        landscape.basin_width(xs, xs, optimum=3.0)
    with pytest.raises(ValueError, match="NaN"):
        landscape.basin_width(xs, np.full(5, np.nan))


def test_nearest_local_minimum():
    xs = np.linspace(-5.0, 5.0, 501)
    # L = 1 - cos(x - 0.3): minima at 0.3 + 2 pi k; the one nearest 0 is 0.3 (interpolated zero).
    assert landscape.nearest_local_minimum(xs, np.sin(xs - 0.3)) == pytest.approx(0.3, abs=1e-4)
    # Minima at -2 and 1 (L = (x + 2)^2 (x - 1)^2 has dL/dx = 2 (x+2)(x-1)(2x+1)): 1 is nearer to 0.4.
    g = 2 * (xs + 2) * (xs - 1) * (2 * xs + 1)
    assert landscape.nearest_local_minimum(xs, g, optimum=0.4) == pytest.approx(1.0, abs=1e-4)
    assert landscape.nearest_local_minimum(xs, g, optimum=-0.6) == pytest.approx(-2.0, abs=1e-4)
    # A flat bottom (exact zeros between a negative and a positive gradient): its centre.
    g = np.where(xs < -1, -1.0, np.where(xs > 2, 1.0, 0.0))
    assert landscape.nearest_local_minimum(xs, g) == pytest.approx(0.5, abs=0.03)
    # Monotone curve: no minimum inside the range.
    assert np.isnan(landscape.nearest_local_minimum(xs, np.ones_like(xs)))
    # Curve.measure: basin around the truth ends at 0 on the right, the minimum's basin is wide.
    c = landscape.Curve.measure(xs, 1 - np.cos(xs - 0.3), np.sin(xs - 0.3))
    assert c.basin.right == 0.0 and c.minimum == pytest.approx(0.3, abs=1e-4)
    assert c.minimum_basin.width == pytest.approx(2 * np.pi, abs=1e-3)
