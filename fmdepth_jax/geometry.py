"""Camera geometry for view synthesis (docs/method.md §2): intrinsics, poses, projection, warp.

Everything here is a pure ``jnp`` function of arrays: batched, NHWC, float32 by default (the input
dtype is kept), jit-able and differentiable with respect to every floating-point input. Gradients
are finite everywhere, including at zero rotation and at depth/z values that make a division
degenerate.

Conventions (one convention end to end, docs/method.md §2):
- pixel coordinates are ``(u, v)`` = (column, row); pixel centres lie at integers, so the image
  covers ``[0, W-1] x [0, H-1]``;
- ``K`` maps camera points to homogeneous pixels, ``K_inv`` the reverse; intrinsics are upper
  triangular (``K[2] = [0, 0, 1]`` for a pinhole camera);
- a pose ``T [B,4,4]`` maps target-camera points into the source camera: ``X' = R X + t``.

The small matrix-vector products are written as broadcast multiply-and-sum rather than ``@``/einsum
on purpose: accelerators run matmuls at reduced precision by default (bf16/TF32 passes), which would
move pixel coordinates of a 1000-pixel-wide image by whole pixels. Elementwise arithmetic stays in
float32 everywhere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Defined in the config module (numpy only) because the KITTI and synthetic readers, which do not
# import jax, use them too; listed here beside the functions that take them.
from fmdepth_jax.config_base import KITTI_NORMALIZED_K, NOMINAL_STEREO_BASELINE

__all__ = [
    "KITTI_NORMALIZED_K",
    "scale_intrinsics",
    "half_resolution_intrinsics",
    "invert_intrinsics",
    "pixel_grid",
    "backproject",
    "project",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_to_matrix",
    "bilinear_sample",
    "warp",
    "stereo_transform",
    "disp_to_depth",
]

# Added to (the sign of) the homogeneous z before dividing, as the reference adds 1e-7.
_PROJECTION_EPS = 1e-7
# Added to the rotation angle when forming the unit axis, as the authors do (docs/method.md §2.3).
_AXIS_EPS = 1e-7


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _check_trailing(name: str, x, trailing: tuple[int, ...], what: str) -> None:
    """Raises a ValueError naming the argument when ``x.shape`` does not end with ``trailing``."""
    shape = tuple(np.shape(x))
    if shape[len(shape) - len(trailing) :] != trailing or len(shape) < len(trailing):
        raise ValueError(
            f"geometry: `{name}` must have shape {what}, got shape {shape}; "
            f"pass an array whose last axes are {trailing}."
        )


def _check_rank(name: str, x, rank: int, what: str) -> None:
    shape = tuple(np.shape(x))
    if len(shape) != rank:
        raise ValueError(
            f"geometry: `{name}` must have shape {what} (rank {rank}), got shape {shape}; "
            f"add or remove the batch axis."
        )


def _float_dtype(*xs):
    """The floating dtype the computation runs in: the inputs' common dtype, float32 for ints."""
    dtype = jnp.result_type(*xs)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.float32


def _matvec(m, x):
    """``m [...,3,3] @ x [...,3]`` by elementwise multiply-and-sum (full float32, see module doc)."""
    return jnp.sum(m * x[..., None, :], axis=-1)


def _plane_affine(m, planes, offset=None):
    """Rows of ``m [B,3,3] @ (x, y, z)`` (+ ``offset [B,3]``) for full-image planes ``[B,H,W]``.

    The per-pixel product is written as three scalar-times-plane sums per row: broadcasting
    ``[B,H,W,3,3] * [B,H,W,1,3]`` instead materialises nine full-size planes and is ~50x slower
    forward+backward on CPU (and a matmul would run at reduced precision on accelerators).
    """
    rows = []
    for i in range(3):
        row = sum(m[:, i, j, None, None] * planes[j] for j in range(3))
        if offset is not None:
            row = row + offset[:, i, None, None]
        rows.append(row)
    return rows


def _safe_norm(x, axis=-1):
    """Euclidean norm whose gradient is finite (zero) at x = 0.

    The double ``where`` keeps the sqrt away from 0 in the branch that is differentiated, so the
    gradient is 0 instead of NaN at the origin, and the value is exactly ``|x|`` everywhere.
    """
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


# --------------------------------------------------------------------------------------------
# intrinsics
# --------------------------------------------------------------------------------------------


def _scale_rows(K, row0, row1):
    """``K`` with row 0 times ``row0`` and row 1 times ``row1``; numpy in (with numbers) -> numpy out.

    The data pipeline calls this on numpy arrays in worker processes, where pulling in jax arrays
    would be wasteful; traced/jax inputs give jax outputs.
    """
    _check_trailing("K", K, (3, 3), "[...,3,3]")
    use_numpy = isinstance(K, np.ndarray) and all(
        isinstance(r, (int, float, np.number)) for r in (row0, row1)
    )
    xp = np if use_numpy else jnp
    K = xp.asarray(K)
    dtype = K.dtype if xp.issubdtype(K.dtype, xp.floating) else xp.float32
    K = K.astype(dtype)
    one = xp.ones((), dtype)
    scale = xp.stack([xp.asarray(row0, dtype), xp.asarray(row1, dtype), one])[:, None]
    return K * scale


def scale_intrinsics(K_norm, height, width):
    """Pixel intrinsics of an ``height x width`` image from normalised ones (docs/method.md §2.1).

    Args:
      K_norm: ``[...,3,3]`` normalised intrinsics (row 0 divided by W, row 1 by H).
      height, width: image size in pixels.
    Returns:
      ``[...,3,3]`` with row 0 multiplied by ``width`` and row 1 by ``height`` (numpy when given
      numpy and Python numbers, else a jax array).
    """
    return _scale_rows(K_norm, width, height)


def half_resolution_intrinsics(K):
    """Intrinsics for the half-resolution feature maps: rows 0 and 1 of ``K [...,3,3]`` halved.

    This is the authors' rule (docs/method.md §2.1, §9.4), not the exact pixel-centre rescaling
    ``c' = (c + 0.5) / 2 - 0.5``; the difference is a quarter of a feature pixel.
    """
    return _scale_rows(K, 0.5, 0.5)


def invert_intrinsics(K):
    """Closed-form inverse of upper-triangular intrinsics ``K [...,3,3]`` (skew allowed).

    For ``K = [[a, b, c], [0, d, e], [0, 0, f]]`` the inverse is
    ``[[1/a, -b/(a d), (b e - c d)/(a d f)], [0, 1/d, -e/(d f)], [0, 0, 1/f]]``. A closed form
    avoids a batched LU solve (slow and low precision on accelerators) and is exact for pinholes.
    """
    _check_trailing("K", K, (3, 3), "[...,3,3]")
    K = jnp.asarray(K)
    K = K.astype(_float_dtype(K))
    a, b, c = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    d, e, f = K[..., 1, 1], K[..., 1, 2], K[..., 2, 2]
    zero = jnp.zeros_like(a)
    row0 = jnp.stack([1.0 / a, -b / (a * d), (b * e - c * d) / (a * d * f)], axis=-1)
    row1 = jnp.stack([zero, 1.0 / d, -e / (d * f)], axis=-1)
    row2 = jnp.stack([zero, zero, 1.0 / f], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2)


# --------------------------------------------------------------------------------------------
# back-projection and projection
# --------------------------------------------------------------------------------------------


def pixel_grid(height: int, width: int, dtype=jnp.float32):
    """Homogeneous pixel coordinates ``[H,W,3]`` = (u = column, v = row, 1), centres at integers."""
    v, u = jnp.meshgrid(
        jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij"
    )
    return jnp.stack([u, v, jnp.ones_like(u)], axis=-1)


def backproject(depth, K_inv):
    """Camera points ``D(p) K^-1 [u, v, 1]^T`` of every pixel (docs/method.md §2.2).

    Args:
      depth: ``[B,H,W]`` depth (camera z) per pixel.
      K_inv: ``[B,3,3]`` inverse pixel intrinsics of that resolution.
    Returns:
      ``[B,H,W,3]`` points in the camera frame.
    """
    _check_rank("depth", depth, 3, "[B,H,W]")
    _check_trailing("K_inv", K_inv, (3, 3), "[B,3,3]")
    _check_rank("K_inv", K_inv, 3, "[B,3,3]")
    dtype = _float_dtype(depth, K_inv)
    depth = jnp.asarray(depth, dtype)
    K_inv = jnp.asarray(K_inv, dtype)
    _, height, width = depth.shape
    grid = pixel_grid(height, width, dtype)  # [H,W,3]
    planes = [grid[None, ..., i] for i in range(3)]
    rays = _plane_affine(K_inv, planes)  # 3 x [B,H,W] (broadcast over the batch)
    return jnp.stack([depth * r for r in rays], axis=-1)


def project(points, K, T):
    """Pixel coordinates of camera points after the rigid motion ``T`` (docs/method.md §2.2).

    ``p' = pi(K (R X + t))``. The homogeneous z is pushed away from 0 by ``1e-7`` *with its own
    sign*, so there is never a division by zero and points behind the camera stay recognisable
    through the returned ``z`` (which is the raw camera z, not the padded one).

    Args:
      points: ``[B,H,W,3]`` points in the first camera.
      K: ``[B,3,3]`` pixel intrinsics of the second camera.
      T: ``[B,4,4]`` rigid transform first -> second camera (last row ``[0,0,0,1]``).
    Returns:
      ``(pix [B,H,W,2] as (u = column, v = row), z [B,H,W])``; ``z <= 0`` means behind the camera.
    """
    _check_rank("points", points, 4, "[B,H,W,3]")
    _check_trailing("points", points, (3,), "[B,H,W,3]")
    _check_rank("K", K, 3, "[B,3,3]")
    _check_trailing("K", K, (3, 3), "[B,3,3]")
    _check_rank("T", T, 3, "[B,4,4]")
    _check_trailing("T", T, (4, 4), "[B,4,4]")
    dtype = _float_dtype(points, K, T)
    points, K, T = (jnp.asarray(x, dtype) for x in (points, K, T))
    planes = [points[..., i] for i in range(3)]
    cam = _plane_affine(T[:, :3, :3], planes, T[:, :3, 3])  # 3 x [B,H,W]
    hom = _plane_affine(K, cam)
    hz = hom[2]
    denom = jnp.where(hz >= 0, hz + _PROJECTION_EPS, hz - _PROJECTION_EPS)
    pix = jnp.stack([hom[0] / denom, hom[1] / denom], axis=-1)
    return pix, cam[2]


# --------------------------------------------------------------------------------------------
# rotations and poses
# --------------------------------------------------------------------------------------------


def _skew(a):
    """``[...,3] -> [...,3,3]`` cross-product matrix, ``skew(a) x = a x x``."""
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def axis_angle_to_matrix(v):
    """Rodrigues' formula (docs/method.md §2.3): ``theta = |v|``, ``axis = v / (theta + 1e-7)``.

    ``R = cos(theta) I + sin(theta) [axis]_x + (1 - cos(theta)) axis axis^T``, the same expression
    as the reference, so R agrees with it to float precision. Gradients are finite at ``v = 0``
    (the norm is a safe norm; the formula is flat to first order inside |v| << 1e-7).

    Args:
      v: ``[...,3]`` axis-angle vectors (radians).
    Returns:
      ``[...,3,3]`` rotation matrices.
    """
    _check_trailing("v", v, (3,), "[...,3]")
    v = jnp.asarray(v)
    v = v.astype(_float_dtype(v))
    theta = _safe_norm(v)
    axis = v / (theta + _AXIS_EPS)[..., None]
    cos = jnp.cos(theta)[..., None, None]
    sin = jnp.sin(theta)[..., None, None]
    eye = jnp.eye(3, dtype=v.dtype)
    outer = axis[..., :, None] * axis[..., None, :]
    return cos * eye + sin * _skew(axis) + (1.0 - cos) * outer


def matrix_to_axis_angle(R):
    """Axis-angle vector ``[...,3]`` of rotation matrices ``R [...,3,3]``, angle in ``[0, pi]``.

    Uses the antisymmetric part ``w = sin(theta) axis`` with ``theta = atan2(|w|, (tr R - 1)/2)``
    away from ``pi``; near ``pi`` (where ``w`` vanishes) the axis is read from the symmetric part
    ``(R + R^T)/2 - cos(theta) I = (1 - cos(theta)) axis axis^T`` with the sign taken from ``w``.
    """
    _check_trailing("R", R, (3, 3), "[...,3,3]")
    R = jnp.asarray(R)
    R = R.astype(_float_dtype(R))
    w = 0.5 * jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = _safe_norm(w)
    cos = jnp.clip(0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = jnp.arctan2(sin, cos)

    # Regular branch: v = w * theta / sin(theta); theta/sin -> 1 + theta^2/6 at small angles.
    small = sin < 1e-6
    ratio = jnp.where(small, 1.0 + theta**2 / 6.0, theta / jnp.where(small, 1.0, sin))
    v_regular = w * ratio[..., None]

    # Near-pi branch: the column of the symmetric part with the largest diagonal is the most
    # reliable multiple of the axis.
    eye = jnp.eye(3, dtype=R.dtype)
    sym = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - cos[..., None, None] * eye
    k = jnp.argmax(jnp.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
    col = jnp.take_along_axis(sym, k[..., None, None], axis=-1)[..., 0]  # [...,3]
    col_norm = _safe_norm(col)
    axis = col / jnp.where(col_norm > 0, col_norm, 1.0)[..., None]
    sign = jnp.where(jnp.sum(axis * w, axis=-1) < 0, -1.0, 1.0)
    v_pi = axis * (sign * theta)[..., None]

    near_pi = cos < -0.5
    return jnp.where(near_pi[..., None], v_pi, v_regular)


def pose_to_matrix(axis_angle, translation, invert=False):
    """4x4 rigid transform from the pose net's 6-vector (docs/method.md §2.3).

    Not inverted: ``X' = R X + t``. Inverted (the source frame precedes the target): the exact
    inverse ``X' = R^T (X - t)``, i.e. ``[[R^T, -R^T t], [0, 1]]``.

    Args:
      axis_angle: ``[...,3]`` axis-angle (radians), already scaled by 0.01 at the net output.
      translation: ``[...,3]`` translation, same leading shape.
      invert: static bool.
    Returns:
      ``[...,4,4]`` transforms.
    """
    _check_trailing("axis_angle", axis_angle, (3,), "[...,3]")
    _check_trailing("translation", translation, (3,), "[...,3]")
    if np.shape(axis_angle) != np.shape(translation):
        raise ValueError(
            f"geometry.pose_to_matrix: `axis_angle` shape {np.shape(axis_angle)} and `translation` "
            f"shape {np.shape(translation)} differ; both must be [...,3] with the same batch shape."
        )
    dtype = _float_dtype(axis_angle, translation)
    t = jnp.asarray(translation, dtype)
    R = axis_angle_to_matrix(jnp.asarray(axis_angle, dtype))
    if invert:
        R = jnp.swapaxes(R, -1, -2)
        t = -_matvec(R, t)
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)  # [...,3,4]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def stereo_transform(side_sign, flip_sign, baseline=NOMINAL_STEREO_BASELINE):
    """Target -> stereo-partner transform, a pure x-translation (docs/method.md §2.5).

    ``T[0,3] = side_sign * flip_sign * baseline``; ``side_sign`` is -1 when the target is the left
    camera (a point X of the left camera is at ``X - b`` in the right one), ``flip_sign`` is -1
    when the sample was mirrored horizontally.

    Args:
      side_sign: ``[B]`` in {-1, +1}.
      flip_sign: ``[B]`` in {-1, +1}.
      baseline: the nominal baseline (0.015 in the reference, so metric depth = 36 x prediction).
    Returns:
      ``[B,4,4]`` float32 transforms.
    """
    side_sign = jnp.asarray(side_sign)
    flip_sign = jnp.asarray(flip_sign)
    _check_rank("side_sign", side_sign, 1, "[B]")
    if np.shape(flip_sign) != np.shape(side_sign):
        raise ValueError(
            f"geometry.stereo_transform: `flip_sign` shape {np.shape(flip_sign)} differs from "
            f"`side_sign` shape {np.shape(side_sign)}; both must be [B]."
        )
    dtype = _float_dtype(side_sign, flip_sign)
    tx = side_sign.astype(dtype) * flip_sign.astype(dtype) * jnp.asarray(baseline, dtype)
    e03 = jnp.zeros((4, 4), dtype).at[0, 3].set(1.0)
    return jnp.eye(4, dtype=dtype) + tx[:, None, None] * e03


# --------------------------------------------------------------------------------------------
# sampling and warping
# --------------------------------------------------------------------------------------------


def bilinear_sample(image, pix):
    """Bilinear sample of ``image`` at pixel coordinates, border clamp (docs/method.md §2.2).

    Pixel centres are at integers; a coordinate outside ``[0, W-1] x [0, H-1]`` is clamped to the
    border (the value of PyTorch ``grid_sample(align_corners=True, padding_mode="border")``). The
    gradient flows to the image and to in-range coordinates; clamped coordinates get zero gradient.

    Args:
      image: ``[B,Hs,Ws,C]`` image to sample.
      pix: ``[B,H,W,2]`` coordinates ``(u = column, v = row)`` in ``image``'s pixels.
    Returns:
      ``(sampled [B,H,W,C], inside [B,H,W] bool)``; ``inside`` is true where the coordinate lies
      within ``[0, Ws-1] x [0, Hs-1]`` (before clamping).
    """
    _check_rank("image", image, 4, "[B,H,W,C]")
    _check_rank("pix", pix, 4, "[B,H,W,2]")
    _check_trailing("pix", pix, (2,), "[B,H,W,2]")
    if np.shape(image)[0] != np.shape(pix)[0]:
        raise ValueError(
            f"geometry.bilinear_sample: batch of `image` {np.shape(image)} and `pix` {np.shape(pix)} "
            f"differ; give one coordinate map per image."
        )
    dtype = _float_dtype(image, pix)
    image = jnp.asarray(image, dtype)
    pix = jnp.asarray(pix, dtype)
    batch, src_h, src_w, channels = image.shape
    _, out_h, out_w, _ = pix.shape

    u, v = pix[..., 0], pix[..., 1]
    inside = (u >= 0) & (u <= src_w - 1) & (v >= 0) & (v <= src_h - 1)

    # Clamp first (border padding), then pick the cell so that the right/bottom neighbour exists;
    # at u = W-1 the cell is [W-2, W-1] with weight 1 on the right. 1-pixel axes degenerate safely.
    uc = jnp.clip(u, 0.0, src_w - 1.0)
    vc = jnp.clip(v, 0.0, src_h - 1.0)
    u0 = jnp.clip(jnp.floor(uc), 0.0, max(src_w - 2, 0))
    v0 = jnp.clip(jnp.floor(vc), 0.0, max(src_h - 2, 0))
    wu = (uc - u0)[..., None]  # weight of the right neighbour; gradient flows through uc
    wv = (vc - v0)[..., None]
    u0i = jax.lax.stop_gradient(u0).astype(jnp.int32)
    v0i = jax.lax.stop_gradient(v0).astype(jnp.int32)
    u1i = jnp.minimum(u0i + 1, src_w - 1)
    v1i = jnp.minimum(v0i + 1, src_h - 1)

    flat = image.reshape(batch, src_h * src_w, channels)

    def gather(vi, ui):
        # The clamps above keep every index in range: promising it drops the bounds checks and the
        # NaN fill that the default mode adds as a separate full-size pass (~10 % of the objective).
        idx = (vi * src_w + ui).reshape(batch, out_h * out_w, 1)
        return jnp.take_along_axis(
            flat, idx, axis=1, mode="promise_in_bounds", wrap_negative_indices=False
        ).reshape(batch, out_h, out_w, channels)

    top = gather(v0i, u0i) * (1.0 - wu) + gather(v0i, u1i) * wu
    bottom = gather(v1i, u0i) * (1.0 - wu) + gather(v1i, u1i) * wu
    return top * (1.0 - wv) + bottom * wv, inside


def warp(source, depth, K, T):
    """The target view synthesised from ``source``: sampled at ``pi(T pi^-1(p, D(p)))``.

    The warp of docs/method.md §2.2.

    Args:
      source: ``[B,H,W,C]`` source image (or feature map).
      depth: ``[B,H,W]`` depth of the target view at the same resolution.
      K: ``[B,3,3]`` pixel intrinsics of that resolution (shared by both views).
      T: ``[B,4,4]`` target -> source camera transform.
    Returns:
      ``(warped [B,H,W,C], valid [B,H,W] bool)``; ``valid`` = projected inside the source image
      and in front of the source camera (z > 0).
    """
    _check_rank("source", source, 4, "[B,H,W,C]")
    _check_rank("depth", depth, 3, "[B,H,W]")
    if np.shape(source)[:3] != np.shape(depth):
        raise ValueError(
            f"geometry.warp: `source` shape {np.shape(source)} and `depth` shape {np.shape(depth)} "
            f"disagree; depth must be [B,H,W] at the source's resolution (resize one of them and "
            f"scale K to match)."
        )
    points = backproject(depth, invert_intrinsics(K))
    pix, z = project(points, K, T)
    warped, inside = bilinear_sample(source, pix)
    return warped, inside & (z > 0)


def disp_to_depth(sigmoid, min_depth=0.1, max_depth=100.0):
    """Disparity and depth from the decoder's sigmoid output (docs/method.md §2.4).

    ``disp = 1/max_depth + (1/min_depth - 1/max_depth) * s``, ``depth = 1/disp``.

    Args:
      sigmoid: ``[...]`` values in [0, 1].
    Returns:
      ``(disp [...], depth [...])``.
    """
    sigmoid = jnp.asarray(sigmoid)
    sigmoid = sigmoid.astype(_float_dtype(sigmoid))
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    disp = min_disp + (max_disp - min_disp) * sigmoid
    return disp, 1.0 / disp
