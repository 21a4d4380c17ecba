"""Tests of fmdepth_jax.geometry against hand-worked geometry, numpy/PyTorch references and real KITTI.

Shapes are tiny (1x8x12, 2x16x24) except the real-data stereo test, which warps one full KITTI
frame once. Jitted functions are compiled once per module through the `fns` fixture.
"""

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fmdepth_jax import geometry as g
from fmdepth_jax.data import kitti


@pytest.fixture(scope="module")
def fns():
    """Jitted entry points shared by the tests of this module (compiled once per shape)."""
    return {
        "warp": jax.jit(g.warp),
        "sample": jax.jit(g.bilinear_sample),
        "pose": jax.jit(g.pose_to_matrix, static_argnames="invert"),
        "project": jax.jit(g.project),
        "to_matrix": jax.jit(g.axis_angle_to_matrix),
        "to_axis_angle": jax.jit(g.matrix_to_axis_angle),
    }


def _intrinsics(batch, height, width):
    K = g.scale_intrinsics(g.KITTI_NORMALIZED_K, height, width)
    return np.broadcast_to(K, (batch, 3, 3)).astype(np.float32)


def _eye4(batch):
    return np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4)).copy()


def _skew_np(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=np.float64)


def _expm_np(a):
    """Rotation matrix exp([a]_x) by its power series in float64 (independent of Rodrigues)."""
    S = _skew_np(a)
    out, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
        term = term @ S / k
        out = out + term
    return out


# ------------------------------------------------------------------------------------------
# intrinsics
# ------------------------------------------------------------------------------------------


def test_scale_and_half_intrinsics_by_hand():
    K = g.scale_intrinsics(g.KITTI_NORMALIZED_K, 192, 640)
    assert isinstance(K, np.ndarray) and K.dtype == np.float32  # numpy in, numpy out
    np.testing.assert_allclose(K, [[0.58 * 640, 0, 320], [0, 1.92 * 192, 96], [0, 0, 1]], rtol=1e-6)
    half = g.half_resolution_intrinsics(K)
    np.testing.assert_allclose(
        half, [[0.29 * 640, 0, 160], [0, 0.96 * 192, 48], [0, 0, 1]], rtol=1e-6
    )
    # Traced inputs stay traceable.
    K_jit = jax.jit(g.scale_intrinsics, static_argnums=(1, 2))(
        jnp.asarray(g.KITTI_NORMALIZED_K), 192, 640
    )
    np.testing.assert_allclose(K_jit, K, rtol=1e-6)


def test_invert_intrinsics_matches_numpy_inverse():
    rng = np.random.default_rng(0)
    K = np.zeros((4, 3, 3), np.float32)
    K[:, 0, 0] = rng.uniform(100, 900, 4)
    K[:, 0, 1] = rng.uniform(-2, 2, 4)  # skew, to exercise the full closed form
    K[:, 0, 2] = rng.uniform(100, 600, 4)
    K[:, 1, 1] = rng.uniform(100, 900, 4)
    K[:, 1, 2] = rng.uniform(50, 200, 4)
    K[:, 2, 2] = 1.0
    np.testing.assert_allclose(
        g.invert_intrinsics(K), np.linalg.inv(K.astype(np.float64)), rtol=1e-5, atol=1e-8
    )


def test_bad_shapes_raise_with_the_shape_in_the_message():
    with pytest.raises(ValueError, match=r"depth.*\(1, 8, 11\)"):
        g.warp(np.zeros((1, 8, 12, 3)), np.ones((1, 8, 11)), _intrinsics(1, 8, 12), _eye4(1))
    with pytest.raises(ValueError, match=r"K.*\(1, 3, 4\)"):
        g.invert_intrinsics(np.zeros((1, 3, 4)))


# ------------------------------------------------------------------------------------------
# projection
# ------------------------------------------------------------------------------------------


def test_backproject_then_project_is_identity_and_z_is_depth(fns):
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 50.0, (2, 8, 12)).astype(np.float32)
    K = _intrinsics(2, 8, 12)
    points = g.backproject(depth, g.invert_intrinsics(K))
    np.testing.assert_allclose(points[..., 2], depth, rtol=1e-6)
    # Hand-worked point: pixel (u=3, v=5) of image 0.
    fx, fy, cx, cy = K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2]
    d = depth[0, 5, 3]
    np.testing.assert_allclose(
        points[0, 5, 3], [d * (3 - cx) / fx, d * (5 - cy) / fy, d], rtol=1e-5
    )
    pix, z = fns["project"](points, K, _eye4(2))
    v, u = np.meshgrid(np.arange(8), np.arange(12), indexing="ij")
    np.testing.assert_allclose(pix[..., 0], np.broadcast_to(u, (2, 8, 12)), atol=1e-4)
    np.testing.assert_allclose(pix[..., 1], np.broadcast_to(v, (2, 8, 12)), atol=1e-4)
    np.testing.assert_allclose(z, depth, rtol=1e-6)


def test_project_keeps_sign_of_z_and_never_divides_by_zero(fns):
    K = _intrinsics(1, 8, 12)
    points = np.zeros((1, 1, 3, 3), np.float32)
    points[0, 0, 0] = [1.0, 1.0, 2.0]  # in front
    points[0, 0, 1] = [1.0, 1.0, -2.0]  # behind
    points[0, 0, 2] = [1.0, 1.0, 0.0]  # on the camera plane
    pix, z = fns["project"](points, K, _eye4(1))
    assert np.all(np.isfinite(np.asarray(pix)))
    np.testing.assert_array_equal(np.sign(z[0, 0]), [1.0, -1.0, 0.0])
    fx, cx = K[0, 0, 0], K[0, 0, 2]
    np.testing.assert_allclose(pix[0, 0, 0, 0], fx * 0.5 + cx, rtol=1e-6)
    np.testing.assert_allclose(
        pix[0, 0, 1, 0], -fx * 0.5 + cx, rtol=1e-6
    )  # mirrored, detectable via z


# ------------------------------------------------------------------------------------------
# rotations and poses
# ------------------------------------------------------------------------------------------


def test_rotation_matches_matrix_exponential_and_is_orthonormal(fns):
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([1e-3, 0.1, 0.7, 1.5, 2.5, 3.1])
    v = (axes * angles[:, None]).astype(np.float32)
    R = np.asarray(fns["to_matrix"](v), np.float64)
    for i in range(6):
        np.testing.assert_allclose(R[i], _expm_np(v[i].astype(np.float64)), atol=2e-6)
        np.testing.assert_allclose(R[i] @ R[i].T, np.eye(3), atol=2e-6)
        np.testing.assert_allclose(np.linalg.det(R[i]), 1.0, atol=2e-6)
    np.testing.assert_array_equal(
        g.axis_angle_to_matrix(np.zeros((1, 3), np.float32)), np.eye(3)[None]
    )


def test_axis_angle_round_trip(fns):
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(9, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([0.0, 1e-5, 1e-2, 0.5, 1.9, 2.2, 2.9, 3.14, math.pi - 1e-3])
    v = (axes * angles[:, None]).astype(np.float32)
    to_matrix, to_axis_angle = fns["to_matrix"], fns["to_axis_angle"]
    v_back = np.asarray(to_axis_angle(to_matrix(v)))
    np.testing.assert_allclose(v_back, v, atol=2e-5)
    # At exactly pi, v and -v are the same rotation: compare the matrices.
    v_pi = (axes[:1] * math.pi).astype(np.float32)
    R_pi = to_matrix(v_pi)
    np.testing.assert_allclose(to_matrix(to_axis_angle(R_pi)), R_pi, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(to_axis_angle(R_pi)), math.pi, atol=1e-5)


def test_inverted_pose_is_the_exact_inverse(fns):
    rng = np.random.default_rng(4)
    aa = rng.normal(scale=0.5, size=(5, 3)).astype(np.float32)
    aa[0] = 0.0  # zero rotation too
    t = rng.normal(size=(5, 3)).astype(np.float32)
    T = np.asarray(fns["pose"](aa, t), np.float64)
    T_inv = np.asarray(fns["pose"](aa, t, invert=True), np.float64)
    np.testing.assert_allclose(T_inv, np.linalg.inv(T), atol=1e-5)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (5, 4)))
    np.testing.assert_allclose(T[:, :3, 3], t, rtol=1e-6)  # not inverted: X' = R X + t


def test_pose_gradient_at_zero_rotation_is_finite(fns):
    zero = jnp.zeros((2, 3), jnp.float32)
    t = jnp.asarray([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]], jnp.float32)
    for invert in (False, True):
        jac = jax.jit(jax.jacrev(g.pose_to_matrix, argnums=(0, 1)), static_argnums=2)
        jac_aa, jac_t = jac(zero, t, invert)
        assert np.all(np.isfinite(np.asarray(jac_aa))) and np.all(np.isfinite(np.asarray(jac_t)))
    # Through a whole warp with a loss, including points that end up behind the camera.
    rng = np.random.default_rng(5)
    image = rng.uniform(size=(2, 8, 12, 3)).astype(np.float32)
    depth = jnp.asarray(rng.uniform(0.5, 5.0, (2, 8, 12)), jnp.float32)
    K = _intrinsics(2, 8, 12)
    t_behind = jnp.asarray([[0.0, 0.0, -3.0], [0.0, 0.0, 0.0]], jnp.float32)

    def loss(aa, t, d):
        warped, valid = g.warp(image, d, K, g.pose_to_matrix(aa, t))
        return jnp.sum(jnp.abs(warped - image) * valid[..., None])

    z = g.project(
        g.backproject(depth, g.invert_intrinsics(K)), K, g.pose_to_matrix(zero, t_behind)
    )[1]
    assert np.any(np.asarray(z) < 0) and np.any(np.asarray(z) > 0)  # the case really crosses z = 0
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(zero, t_behind, depth)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)
    assert np.any(np.asarray(grads[1]) != 0)


def test_rotation_gradient_near_zero_matches_finite_differences():
    v = jnp.asarray([[1e-3, -2e-3, 5e-4]], jnp.float32)
    check_grads(
        jax.jit(g.axis_angle_to_matrix),
        (v,),
        order=1,
        modes=("rev",),
        eps=1e-4,
        atol=1e-3,
        rtol=1e-3,
    )


def test_stereo_transform_and_disp_to_depth():
    T = np.asarray(g.stereo_transform(np.array([-1.0, 1.0, -1.0]), np.array([1.0, 1.0, -1.0])))
    expected = np.broadcast_to(np.eye(4), (3, 4, 4)).copy()
    expected[:, 0, 3] = [-0.015, 0.015, 0.015]
    np.testing.assert_allclose(T, expected, rtol=1e-6)
    disp, depth = g.disp_to_depth(np.array([0.0, 1.0, 0.5], np.float32))
    np.testing.assert_allclose(depth[:2], [100.0, 0.1], rtol=1e-5)
    np.testing.assert_allclose(disp[2], 0.01 + (10.0 - 0.01) * 0.5, rtol=1e-6)
    np.testing.assert_allclose(depth, 1.0 / disp, rtol=1e-6)


# ------------------------------------------------------------------------------------------
# bilinear sampling
# ------------------------------------------------------------------------------------------


def _bilinear_numpy(image, pix):
    """Loop reference: clamp the coordinate into the image, then interpolate the 4 neighbours."""
    B, H, W, C = image.shape
    _, Ho, Wo, _ = pix.shape
    out = np.zeros((B, Ho, Wo, C))
    inside = np.zeros((B, Ho, Wo), bool)
    for b in range(B):
        for i in range(Ho):
            for j in range(Wo):
                u, v = float(pix[b, i, j, 0]), float(pix[b, i, j, 1])
                inside[b, i, j] = 0 <= u <= W - 1 and 0 <= v <= H - 1
                u = min(max(u, 0.0), W - 1.0)
                v = min(max(v, 0.0), H - 1.0)
                x0, y0 = int(math.floor(u)), int(math.floor(v))
                x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
                a, c = u - x0, v - y0
                out[b, i, j] = (
                    (1 - a) * (1 - c) * image[b, y0, x0]
                    + a * (1 - c) * image[b, y0, x1]
                    + (1 - a) * c * image[b, y1, x0]
                    + a * c * image[b, y1, x1]
                )
    return out, inside


def _sample_points(rng, batch, height, width, out_h, out_w):
    """Coordinates mostly inside, some outside, and a few exactly on integers and on the border."""
    pix = np.stack(
        [
            rng.uniform(-2.0, width + 1.0, (batch, out_h, out_w)),
            rng.uniform(-2.0, height + 1.0, (batch, out_h, out_w)),
        ],
        axis=-1,
    ).astype(np.float32)
    pix[0, 0, 0] = [width - 1, height - 1]
    pix[0, 0, 1] = [0, 0]
    pix[0, 0, 2] = [3, 2]
    pix[0, 0, 3] = [width - 1, 1.5]
    return pix


def test_bilinear_sample_matches_numpy_loops(fns):
    rng = np.random.default_rng(6)
    image = rng.uniform(size=(2, 8, 12, 3)).astype(np.float32)
    pix = _sample_points(rng, 2, 8, 12, 5, 7)
    sampled, inside = fns["sample"](image, pix)
    ref, ref_inside = _bilinear_numpy(image, pix)
    np.testing.assert_allclose(sampled, ref, atol=1e-5)
    np.testing.assert_array_equal(inside, ref_inside)
    assert ref_inside.any() and not ref_inside.all()


@pytest.mark.parametrize("height,width", [(1, 12), (8, 1), (1, 1), (2, 2)])
def test_bilinear_sample_on_one_and_two_pixel_axes_matches_numpy_loops(height, width):
    # The cell's right/bottom neighbour is clamped onto a 1-pixel axis; 2-pixel axes have one cell.
    rng = np.random.default_rng(8)
    image = rng.uniform(size=(2, height, width, 3)).astype(np.float32)
    pix = _sample_points(rng, 2, height, width, 3, 5)
    sampled, inside = g.bilinear_sample(image, pix)
    ref, ref_inside = _bilinear_numpy(image, pix)
    np.testing.assert_allclose(sampled, ref, atol=1e-5)
    np.testing.assert_array_equal(inside, ref_inside)


def test_bilinear_sample_under_vmap_and_forward_mode_matches_reverse_mode():
    rng = np.random.default_rng(9)
    image = jnp.asarray(rng.uniform(size=(3, 2, 6, 7, 4)), jnp.float32)  # [vmap, B, H, W, C]
    pix = jnp.asarray(rng.uniform(0.2, 5.8, (3, 2, 4, 5, 2)), jnp.float32)
    batched = jax.vmap(lambda im, p: g.bilinear_sample(im, p)[0])(image, pix)
    for i in range(3):
        np.testing.assert_allclose(
            batched[i], _bilinear_numpy(np.asarray(image[i]), np.asarray(pix[i]))[0], atol=1e-5
        )
    direction = jnp.asarray(rng.normal(size=pix.shape[1:]), jnp.float32)
    cot = jnp.asarray(rng.normal(size=(2, 4, 5, 4)), jnp.float32)
    f = lambda p: jnp.sum(g.bilinear_sample(image[0], p)[0] * cot)  # noqa: E731
    forward = jax.jvp(f, (pix[0],), (direction,))[1]
    reverse = jnp.sum(jax.grad(f)(pix[0]) * direction)
    np.testing.assert_allclose(forward, reverse, rtol=1e-5)


def test_bilinear_sample_matches_torch_grid_sample(fns):
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    rng = np.random.default_rng(7)
    B, H, W, C = 2, 8, 12, 3
    image = rng.uniform(size=(B, H, W, C)).astype(np.float32)
    pix = _sample_points(rng, B, H, W, 6, 9)
    # Keep the gradient comparison away from the kinks at integer coordinates and the border.
    pix[:, 1:] = np.stack(
        [
            rng.integers(0, W - 1, (B, 5, 9)) + rng.uniform(0.1, 0.9, (B, 5, 9)),
            rng.integers(0, H - 1, (B, 5, 9)) + rng.uniform(0.1, 0.9, (B, 5, 9)),
        ],
        axis=-1,
    )
    # align_corners=True: -1 and +1 are the centres of the first and last pixels.
    scale = np.array([2.0 / (W - 1), 2.0 / (H - 1)], np.float32)
    grid = torch.tensor(pix * scale - 1.0, requires_grad=True)
    img_t = torch.tensor(image.transpose(0, 3, 1, 2), requires_grad=True)
    out_t = F.grid_sample(img_t, grid, mode="bilinear", padding_mode="border", align_corners=True)
    cot = rng.normal(size=(B, 6, 9, C)).astype(np.float32)
    (out_t * torch.tensor(cot.transpose(0, 3, 1, 2))).sum().backward()

    sampled, _ = fns["sample"](image, pix)
    np.testing.assert_allclose(sampled, out_t.detach().numpy().transpose(0, 2, 3, 1), atol=1e-5)

    def projected(img, p):
        return jnp.sum(g.bilinear_sample(img, p)[0] * cot)

    g_img, g_pix = jax.jit(jax.grad(projected, argnums=(0, 1)))(
        jnp.asarray(image), jnp.asarray(pix)
    )
    np.testing.assert_allclose(g_img, img_t.grad.numpy().transpose(0, 2, 3, 1), atol=1e-5)
    # d/du = d/dgrid * 2/(W-1); compare on the kink-free points only.
    np.testing.assert_allclose(
        np.asarray(g_pix)[:, 1:], (grid.grad.numpy() * scale)[:, 1:], atol=1e-4
    )


# ------------------------------------------------------------------------------------------
# warp: exact geometry
# ------------------------------------------------------------------------------------------


def test_identity_warp_reproduces_source(fns):
    rng = np.random.default_rng(8)
    image = rng.uniform(size=(2, 16, 24, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 80.0, (2, 16, 24)).astype(np.float32)
    warped, valid = fns["warp"](image, depth, _intrinsics(2, 16, 24), _eye4(2))
    np.testing.assert_allclose(warped, image, atol=1e-4)
    np.testing.assert_allclose(warped[:, 1:-1, 1:-1], image[:, 1:-1, 1:-1], atol=1e-5)
    assert np.all(np.asarray(valid)[:, 1:-1, 1:-1])


def _plane_shift_case(shift_px, axis):
    """Fronto-parallel plane at Z = 4 with fx = fy = 16: a translation t shifts by 16 t / 4 pixels."""
    H, W, Z, f = 8, 12, 4.0, 16.0
    K = np.array([[[f, 0, 6.0], [0, f, 4.0], [0, 0, 1]]], np.float32)
    T = _eye4(1)
    T[0, axis, 3] = shift_px * Z / f
    depth = np.full((1, H, W), Z, np.float32)
    return K, T, depth


@pytest.mark.parametrize("axis", [0, 1])
def test_integer_translation_shifts_by_f_t_over_z(fns, axis):
    rng = np.random.default_rng(9)
    image = rng.uniform(size=(1, 8, 12, 3)).astype(np.float32)
    K, T, depth = _plane_shift_case(2.0, axis)
    warped, valid = fns["warp"](image, depth, K, T)
    # numpy shift by 2 with border replication: warped(p) = source(p + 2 e_axis).
    n = image.shape[1 + (1 - axis)]  # W for x, H for y
    idx = np.minimum(np.arange(n) + 2, n - 1)
    expected = image[:, :, idx] if axis == 0 else image[:, idx]
    np.testing.assert_allclose(warped, expected, atol=1e-5)
    valid = np.asarray(valid) if axis == 0 else np.swapaxes(np.asarray(valid), 1, 2)
    assert valid[..., : n - 3].all() and not valid[..., n - 2 :].any()


def test_subpixel_translation_by_hand(fns):
    rng = np.random.default_rng(10)
    image = rng.uniform(size=(1, 8, 12, 3)).astype(np.float32)
    K, T, depth = _plane_shift_case(0.3, 0)  # fx t / Z = 16 * 0.075 / 4 = 0.3 px
    warped, valid = fns["warp"](image, depth, K, T)
    expected = image.copy()
    expected[:, :, :-1] = 0.7 * image[:, :, :-1] + 0.3 * image[:, :, 1:]
    np.testing.assert_allclose(warped, expected, atol=1e-5)  # last column clamps to the border
    np.testing.assert_array_equal(np.asarray(valid)[0, :, :-1], True)
    np.testing.assert_array_equal(np.asarray(valid)[0, :, -1], False)


# ------------------------------------------------------------------------------------------
# warp: gradients against finite differences
# ------------------------------------------------------------------------------------------


@jax.jit
def _warp_coordinates(depth, K, T):
    return g.project(g.backproject(depth, g.invert_intrinsics(K)), K, T)[0]


def _kink_free_mask(depth, K, T, margin=0.2):
    pix = np.asarray(_warp_coordinates(depth, K, T))
    H, W = depth.shape[1:]
    frac = np.abs(pix - np.round(pix))
    u, v = pix[..., 0], pix[..., 1]
    mask = (frac.min(-1) > margin) & (u > 0.5) & (u < W - 1.5) & (v > 0.5) & (v < H - 1.5)
    assert mask.sum() > 50, "the gradient case lost its kink-free pixels"
    return mask


@pytest.fixture(scope="module")
def grad_case(fns):
    """A smooth scene and a small motion, plus the pixels whose sample point is far from kinks.

    Bilinear interpolation is only piecewise linear (kinks at integer coordinates and at the
    border), so finite differences are compared on the output pixels whose projected coordinate
    is at least 0.2 px from any integer and inside the image.
    """
    B, H, W = 2, 16, 24
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    image = np.stack([np.sin(0.4 * u + 0.3 * v + b) * 0.5 + 0.5 for b in range(B)], axis=0)[
        ..., None
    ] * np.array([1.0, 0.6, 0.3])
    image = image.astype(np.float32)
    depth = (
        3.0
        + 0.5 * np.sin(0.2 * u)[None]
        + 0.3 * np.cos(0.3 * v)[None]
        + np.arange(B)[:, None, None]
    ).astype(np.float32)
    K = _intrinsics(B, H, W)
    aa = np.array([[0.01, -0.02, 0.005], [-0.015, 0.01, 0.02]], np.float32)
    t = np.array([[0.05, 0.02, -0.03], [-0.04, 0.03, 0.05]], np.float32)
    T = np.asarray(fns["pose"](aa, t))
    T_inv = np.asarray(fns["pose"](aa, t, invert=True))
    mask, mask_inv = _kink_free_mask(depth, K, T), _kink_free_mask(depth, K, T_inv)
    return dict(image=image, depth=depth, K=K, aa=aa, t=t, T=T, mask=mask, mask_inv=mask_inv)


def test_warp_gradient_wrt_depth(grad_case):
    c = grad_case
    f = jax.jit(lambda d: g.warp(c["image"], d, c["K"], c["T"])[0][c["mask"]])
    check_grads(
        f, (jnp.asarray(c["depth"]),), order=1, modes=("rev",), eps=1e-3, atol=2e-3, rtol=2e-3
    )
    assert np.abs(np.asarray(jax.grad(lambda d: f(d).sum())(jnp.asarray(c["depth"])))).max() > 1e-3


def test_warp_gradient_wrt_pose(grad_case):
    c = grad_case

    def f(aa, t):
        return g.warp(c["image"], c["depth"], c["K"], g.pose_to_matrix(aa, t))[0][c["mask"]]

    # eps 1e-4 rad moves sample points by < 0.01 px: they stay in their bilinear cell.
    args = (jnp.asarray(c["aa"]), jnp.asarray(c["t"]))
    check_grads(jax.jit(f), args, order=1, modes=("rev",), eps=1e-4, atol=5e-3, rtol=5e-3)

    def f_inv(aa, t):
        return g.warp(c["image"], c["depth"], c["K"], g.pose_to_matrix(aa, t, invert=True))[0][
            c["mask_inv"]
        ]

    check_grads(jax.jit(f_inv), args, order=1, modes=("rev",), eps=1e-4, atol=5e-3, rtol=5e-3)


def test_warp_gradient_wrt_image(grad_case):
    c = grad_case
    f = jax.jit(lambda img: g.warp(img, c["depth"], c["K"], c["T"])[0])
    check_grads(
        f, (jnp.asarray(c["image"]),), order=1, modes=("rev",), eps=1e-2, atol=2e-3, rtol=2e-3
    )


# ------------------------------------------------------------------------------------------
# real data: KITTI stereo
# ------------------------------------------------------------------------------------------


def test_stereo_warp_on_real_kitti(shared_data, fns):
    cv2 = pytest.importorskip("cv2")
    root = shared_data / "kitti_raw_tiny" / "2011_09_26"
    drive = root / "2011_09_26_drive_0023_sync"
    frame = "0000000001"

    def read_rgb(cam):
        bgr = cv2.imread(str(drive / f"image_0{cam}" / "data" / f"{frame}.png"), cv2.IMREAD_COLOR)
        assert bgr is not None, f"could not read image_0{cam}/{frame}.png"
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0

    left, right = read_rgb(2), read_rgb(3)
    lidar = np.load(drive / "proj_depth" / "velodyne" / "image_02" / f"{frame}.npz")[
        "velodyne_depth"
    ]
    calib = kitti.read_calib_file(root / "calib_cam_to_cam.txt")
    P2, P3 = calib["P_rect_02"].reshape(3, 4), calib["P_rect_03"].reshape(3, 4)
    fx = P2[0, 0]
    baseline = (P2[0, 3] - P3[0, 3]) / fx
    assert abs(baseline - 0.5327) < 1e-3
    K = P2[:3, :3].astype(np.float32)[None]
    assert left.shape == right.shape and left.shape[:2] == lidar.shape

    lidar_valid = lidar > 0
    depth = np.where(lidar_valid, lidar, 1.0).astype(np.float32)[
        None
    ]  # only lidar pixels are scored

    def mean_l1(warp_tx):
        T = _eye4(1)
        T[0, 0, 3] = warp_tx
        warped, valid = fns["warp"](right[None], depth, K, T)
        m = lidar_valid & np.asarray(valid)[0]
        return float(np.abs(np.asarray(warped)[0] - left)[m].mean()), int(m.sum())

    start = time.perf_counter()
    # Camera 3 sits b to the right of camera 2: a point X of camera 2 is at X - b in camera 3.
    err_warped, n_scored = mean_l1(-baseline)
    seconds = time.perf_counter() - start
    err_wrong_sign, _ = mean_l1(+baseline)
    err_unwarped = float(np.abs(right - left)[lidar_valid].mean())
    print(
        f"\nKITTI 2011_09_26_drive_0023 frame {frame}: baseline {baseline:.4f} m, fx {fx:.1f}; "
        f"mean L1 at {n_scored} lidar pixels: warped {err_warped:.4f}, unwarped {err_unwarped:.4f}, "
        f"wrong-sign baseline {err_wrong_sign:.4f} (first warp incl. compile {seconds:.2f} s)"
    )
    assert n_scored > 0.7 * lidar_valid.sum()  # most lidar points land inside the right image
    assert err_warped < 0.5 * err_unwarped
    assert err_wrong_sign > err_warped
