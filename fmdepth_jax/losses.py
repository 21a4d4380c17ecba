"""Loss maps and regularisers of the method (docs/method.md §4, §5), as pure ``jnp`` functions.

Every function here is a plain map of arrays: no modules, no globals, jit-able and differentiable.
Layout is NHWC float32. Per-pixel maps are returned as ``[B,H,W]`` (channel-averaged); scalar
regularisers return ``[]``. The objectives that combine these with network outputs live in
``fmdepth_jax.objective``.

Conventions shared by the smoothness terms (all taken from the reference implementation):
- differences are forward differences, ``dx = x[:, :, 1:] - x[:, :, :-1]`` (along width) and
  ``dy = x[:, 1:] - x[:, :-1]`` (along height); second order terms are differences of differences
  (``dxx = dx(dx)``, ``dxy = dy(dx)``, ``dyx = dx(dy)``, ``dyy = dy(dy)``);
- each term is averaged over its own (valid, shrunken) extent and the terms are summed;
- the edge weight of a term is ``exp(-coef * mean_c |d I|)`` with the same operator ``d`` applied to
  the guiding image, broadcast over the channels of the regularised map.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
ROBUST_L1_EPS2 = 1e-6  # (1e-3)^2, the reference's eps squared
AUTOMASK_NOISE = 1e-5  # standard deviation of the tie-breaking noise on identity errors


# ----------------------------------------------------------------------------------------------
# Resizing helpers (static target shapes, so they trace once per shape)
# ----------------------------------------------------------------------------------------------
def bilinear_resize(x: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear resize with half-pixel centres and no anti-aliasing.

    Matches ``F.interpolate(mode="bilinear", align_corners=False)`` of the reference (edge pixels
    clamp), both for upsampling disparities and for downsampling reconstruction targets.

    Args:
      x: [B,h,w,C].
      height, width: output size (Python ints).
    Returns:
      [B,height,width,C].
    """
    if x.ndim != 4:
        raise ValueError(f"bilinear_resize expects an NHWC array [B,h,w,C], got shape {x.shape}")
    if x.shape[1:3] == (height, width):
        return x
    return jax.image.resize(
        x, (x.shape[0], height, width, x.shape[3]), method="linear", antialias=False
    )


def _area_matrix(in_size: int, out_size: int) -> np.ndarray:
    """Adaptive-average-pooling weights [out_size, in_size] (torch 'area' windows).

    Output cell i averages input cells floor(i*in/out) .. ceil((i+1)*in/out) - 1.
    """
    m = np.zeros((out_size, in_size), np.float32)
    for i in range(out_size):
        start = (i * in_size) // out_size
        end = -((-(i + 1) * in_size) // out_size)  # ceil division
        m[i, start:end] = 1.0 / (end - start)
    return m


def area_resize(x: jax.Array, height: int, width: int) -> jax.Array:
    """Area (adaptive average pooling) resize, as ``F.interpolate(mode="area")``.

    Integer factors use a reshape-mean (exact block averages); other sizes use the pooling
    matrices of torch's adaptive average pooling.

    Args:
      x: [B,h,w,C].
      height, width: output size (Python ints).
    Returns:
      [B,height,width,C].
    """
    if x.ndim != 4:
        raise ValueError(f"area_resize expects an NHWC array [B,h,w,C], got shape {x.shape}")
    b, h, w, c = x.shape
    if (h, w) == (height, width):
        return x
    if h % height == 0 and w % width == 0:
        return x.reshape(b, height, h // height, width, w // width, c).mean(axis=(2, 4))
    mh = jnp.asarray(_area_matrix(h, height))
    mw = jnp.asarray(_area_matrix(w, width))
    return jnp.einsum("ih,bhwc,jw->bijc", mh, x, mw, precision=jax.lax.Precision.HIGHEST)


# ----------------------------------------------------------------------------------------------
# Photometric maps
# ----------------------------------------------------------------------------------------------
def robust_l1(x: jax.Array, y: jax.Array) -> jax.Array:
    """Robust L1 rho = sqrt((x - y)^2 + 1e-6), averaged over channels.

    Args:
      x, y: [B,H,W,C].
    Returns:
      [B,H,W].
    """
    return jnp.sqrt(jnp.square(x - y) + ROBUST_L1_EPS2).mean(axis=-1)


def l1(x: jax.Array, y: jax.Array) -> jax.Array:
    """Plain L1 |x - y| averaged over channels (Monodepth2's photometric term).

    Args:
      x, y: [B,H,W,C].
    Returns:
      [B,H,W].
    """
    return jnp.abs(x - y).mean(axis=-1)


def _box3(x: jax.Array) -> jax.Array:
    """3x3 mean of a [B,H,W,C] map over its reflection padding (pad 1, edge not repeated).

    Separable window sums (rows, then columns) on the map viewed as [B,H,W*C], so that the minor
    axis is long: the column sum steps over C values (window dilation C) instead of windowing a
    minor axis of 3 channels. The objective's value and gradient took 6 % less wall time and 10 %
    less CPU time than with [B,H,W,C] windows (``bench/objective.py`` shapes, one process); sums of
    shifted slices were ~2x slower than either, their transposes being full-size pads.
    """
    b, h, w, c = x.shape
    y = x.reshape(b, h, w * c)
    y = jnp.concatenate([y[:, 1:2], y, y[:, h - 2 : h - 1]], axis=1)  # reflect rows 1 and h-2
    y = jax.lax.reduce_window(y, 0.0, jax.lax.add, (1, 3, 1), (1, 1, 1), "VALID")
    y = jnp.concatenate(
        [y[:, :, c : 2 * c], y, y[:, :, (w - 2) * c : (w - 1) * c]], axis=2
    )  # columns
    y = jax.lax.reduce_window(
        y, 0.0, jax.lax.add, (1, 1, 3), (1, 1, 1), "VALID", window_dilation=(1, 1, c)
    )
    return y.reshape(b, h, w, c) / 9.0


def _ssim_from_moments(mu_x, mu_y, ex2, ey2, exy):
    """clip((1 - SSIM)/2, 0, 1) from local means and second moments (any broadcastable shapes)."""
    sigma_x = ex2 - mu_x**2
    sigma_y = ey2 - mu_y**2
    sigma_xy = exy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return jnp.clip((1 - num / den) / 2, 0.0, 1.0)


def ssim_loss(x: jax.Array, y: jax.Array) -> jax.Array:
    """SSIM dissimilarity map clip((1 - SSIM) / 2, 0, 1), averaged over channels.

    Local statistics use a 3x3 mean filter over reflection-padded inputs (pad 1, edge pixel not
    repeated), variances as E[x^2] - mu^2, C1 = 0.01^2, C2 = 0.03^2.

    Args:
      x, y: [B,H,W,C] with H, W >= 2 (reflection padding needs two pixels).
    Returns:
      [B,H,W].
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(
            f"ssim_loss expects two NHWC arrays of one shape, got {x.shape} and {y.shape}"
        )
    return _ssim_from_moments(_box3(x), _box3(y), _box3(x * x), _box3(y * y), _box3(x * y)).mean(
        axis=-1
    )


def photometric_error(
    x: jax.Array, y: jax.Array, ssim_weight: float = 0.85, use_robust_l1: bool = True
) -> jax.Array:
    """Photometric error pe = w * SSIMloss + (1 - w) * rho, w = 0.85 (docs/method.md §4.1).

    Args:
      x, y: [B,H,W,C] (warped source and target, or reconstruction and image).
      ssim_weight: w.
      use_robust_l1: rho is the robust L1 (FeatDepth); False gives plain L1 (Monodepth2).
    Returns:
      [B,H,W].
    """
    rho = robust_l1(x, y) if use_robust_l1 else l1(x, y)
    return ssim_weight * ssim_loss(x, y) + (1.0 - ssim_weight) * rho


def photometric_error_many(
    candidates: jax.Array, target: jax.Array, ssim_weight: float = 0.85, use_robust_l1: bool = True
) -> jax.Array:
    """``photometric_error`` of N candidate images against one target each, sharing its statistics.

    Equal to ``photometric_error(candidates[:, k], target)`` for every k, but the target's local
    mean and second moment are filtered once instead of N times and the target is never copied
    (the objective compares 12 warped images with each target per step).

    Args:
      candidates: [B,N,H,W,C].
      target: [B,H,W,C].
      ssim_weight, use_robust_l1: see ``photometric_error``.
    Returns:
      [B,N,H,W].
    """
    if (
        candidates.ndim != 5
        or target.ndim != 4
        or (candidates.shape[:1] + candidates.shape[2:] != target.shape)
    ):
        raise ValueError(
            f"photometric_error_many expects candidates [B,N,H,W,C] and target [B,H,W,C], got "
            f"{candidates.shape} and {target.shape}"
        )
    b, n = candidates.shape[:2]
    flat = lambda a: a.reshape((b * n,) + a.shape[2:])  # noqa: E731
    unflat = lambda a: a.reshape((b, n) + a.shape[1:])  # noqa: E731
    y = target[:, None]
    ssim = _ssim_from_moments(
        unflat(_box3(flat(candidates))),
        _box3(target)[:, None],
        unflat(_box3(flat(candidates * candidates))),
        _box3(target * target)[:, None],
        unflat(_box3(flat(candidates * y))),
    ).mean(axis=-1)
    diff = candidates - y
    if use_robust_l1:
        rho = jnp.sqrt(jnp.square(diff) + ROBUST_L1_EPS2).mean(axis=-1)
    else:
        rho = jnp.abs(diff).mean(axis=-1)
    return ssim_weight * ssim + (1.0 - ssim_weight) * rho


def feature_metric_error(phi_target: jax.Array, phi_warped: jax.Array) -> jax.Array:
    """Feature-metric map: channel mean of rho(phi(I_target), warped phi(I_source)).

    Args:
      phi_target, phi_warped: [B,h,w,C].
    Returns:
      [B,h,w].
    """
    return robust_l1(phi_target, phi_warped)


def min_reprojection(
    reprojection_errors: jax.Array,
    identity_errors: jax.Array | None = None,
    rng: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Per-pixel minimum over sources, with optional auto-masking (docs/method.md §4.2).

    With identity errors (auto-masking), they get 1e-5 Gaussian noise from ``rng`` (to break ties
    with warps of static scenes) and are stacked *before* the warp errors; the minimum runs over
    all of them, so a pixel whose un-warped source already matches better is effectively masked.
    Without ``rng`` no noise is added and a tie resolves to the identity (first index).

    Args:
      reprojection_errors: [B,S,H,W] errors of the warped sources.
      identity_errors: [B,S',H,W] errors of the un-warped sources, or None (no auto-masking).
      rng: PRNG key for the noise, or None.
    Returns:
      (min_error [B,H,W], automask [B,H,W] bool: True where a warp, not an identity, was chosen;
      all True without identity errors). The gradient flows to the chosen entry only.
    """
    if reprojection_errors.ndim != 4:
        raise ValueError(
            f"reprojection_errors must be [B,S,H,W], got shape {reprojection_errors.shape}"
        )
    if identity_errors is None:
        return reprojection_errors.min(axis=1), jnp.ones(
            reprojection_errors.shape[:1] + reprojection_errors.shape[2:], bool
        )
    if (
        identity_errors.ndim != 4
        or identity_errors.shape[0] != reprojection_errors.shape[0]
        or (identity_errors.shape[2:] != reprojection_errors.shape[2:])
    ):
        raise ValueError(
            f"identity_errors {identity_errors.shape} must be [B,S',H,W] matching reprojection_errors "
            f"{reprojection_errors.shape} in B, H and W"
        )
    if rng is not None:
        identity_errors = identity_errors + AUTOMASK_NOISE * jax.random.normal(
            rng, identity_errors.shape, identity_errors.dtype
        )
    combined = jnp.concatenate([identity_errors, reprojection_errors], axis=1)
    idx = jnp.argmin(combined, axis=1)
    chosen = jnp.take_along_axis(combined, idx[:, None], axis=1)[:, 0]
    return chosen, idx >= identity_errors.shape[1]


# ----------------------------------------------------------------------------------------------
# Smoothness (depth) and FeatureNet regularisers
# ----------------------------------------------------------------------------------------------
def first_order_differences(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Forward differences (dx along width, dy along height).

    Args:
      x: [B,H,W,C].
    Returns:
      (dx [B,H,W-1,C], dy [B,H-1,W,C]).
    """
    return x[:, :, 1:] - x[:, :, :-1], x[:, 1:] - x[:, :-1]


def second_order_differences(x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Differences of differences, in the reference's order and naming.

    Args:
      x: [B,H,W,C].
    Returns:
      (dxx [B,H,W-2,C], dxy [B,H-1,W-1,C] (= dy of dx), dyx [B,H-1,W-1,C] (= dx of dy),
      dyy [B,H-2,W,C]).
    """
    dx, dy = first_order_differences(x)
    dxx, dxy = first_order_differences(dx)
    dyx, dyy = first_order_differences(dy)
    return dxx, dxy, dyx, dyy


def _weighted_terms(
    d_map: Sequence[jax.Array], d_img: Sequence[jax.Array], edge_coef: float
) -> jax.Array:
    """sum_k mean(|d_k map| * exp(-coef * mean_c |d_k img|)), each mean over its own extent.

    A term with an empty extent (a map one or two pixels high or wide, e.g. the H/32 encoder
    feature of a tiny test image) contributes 0 instead of the NaN of an empty mean.
    """
    total = jnp.zeros((), d_map[0].dtype)
    for dm, di in zip(d_map, d_img):
        if dm.size == 0:
            continue
        weight = jnp.exp(-edge_coef * jnp.abs(di).mean(axis=-1, keepdims=True))
        total = total + jnp.mean(abs_zero_subgradient(dm) * weight)
    return total


def abs_zero_subgradient(x: jax.Array) -> jax.Array:
    """|x| whose gradient is sign(x): 0 at x = 0, as torch's ``abs`` (JAX's ``abs`` gives 1 there).

    The choice matters for L_dis / L_cvt: a quarter to two fifths of the differences of ReLU
    features are exactly 0, and with JAX's subgradient each of them would push L_dis's
    (negative-weighted) term in one direction.

    Args:
      x: any shape.
    Returns:
      |x|, same shape.
    """
    return x * jax.lax.stop_gradient(jnp.sign(x))


def mean_normalize(disp: jax.Array) -> jax.Array:
    """Divide each map by its spatial mean (per image and channel), disp / (mean + 1e-7).

    Args:
      disp: [B,h,w,C].
    Returns:
      [B,h,w,C].
    """
    return disp / (disp.mean(axis=(1, 2), keepdims=True) + 1e-7)


def edge_aware_smoothness(
    x: jax.Array,
    image: jax.Array,
    *,
    orders: Sequence[int] = (1, 2),
    edge_coef: float = 0.5,
) -> jax.Array:
    """Edge-aware first and/or second order smoothness of ``x`` guided by ``image``.

    The image is area-downsampled to the resolution of ``x`` first (as the reference does with
    ``F.interpolate(mode="area")``). Order 1 contributes the dx and dy terms, order 2 the dxx, dxy,
    dyx and dyy terms (see the module docstring); the result is the sum of the chosen terms.

    Args:
      x: [B,h,w,C] map to regularise (disparity with C=1 or an encoder feature).
      image: [B,H,W,3] guiding image (any resolution >= that of x).
      orders: a non-empty subset of (1, 2).
      edge_coef: the coefficient in exp(-coef * mean_c |d I|).
    Returns:
      [] scalar >= 0.
    """
    if x.ndim != 4 or image.ndim != 4 or x.shape[0] != image.shape[0]:
        raise ValueError(
            f"edge_aware_smoothness expects NHWC x and image of one batch, got {x.shape} and {image.shape}"
        )
    if not orders or any(o not in (1, 2) for o in orders):
        raise ValueError(f"orders must be a non-empty subset of (1, 2), got {orders!r}")
    img = area_resize(image, x.shape[1], x.shape[2])
    total = jnp.zeros((), x.dtype)
    if 1 in orders:
        total = total + _weighted_terms(
            first_order_differences(x), first_order_differences(img), edge_coef
        )
    if 2 in orders:
        total = total + _weighted_terms(
            second_order_differences(x), second_order_differences(img), edge_coef
        )
    return total


def featdepth_smoothness(
    disp: jax.Array,
    image: jax.Array,
    *,
    normalize: bool = True,
    orders: Sequence[int] = (1, 2),
    edge_coef: float = 0.5,
) -> jax.Array:
    """FeatDepth's disparity smoothness: 1st + 2nd order, exp(-0.5 mean_c|dI|) edge weights.

    Args:
      disp: [B,h,w,1] native-resolution disparity (the sigmoid output of one scale).
      image: [B,H,W,3] target image (area-downsampled to h, w inside).
      normalize: mean-normalise the disparity first (FeatDepth does so only in mono mode).
      orders, edge_coef: see ``edge_aware_smoothness``.
    Returns:
      [] scalar.
    """
    if normalize:
        disp = mean_normalize(disp)
    return edge_aware_smoothness(disp, image, orders=orders, edge_coef=edge_coef)


def monodepth2_smoothness(disp: jax.Array, image: jax.Array) -> jax.Array:
    """Monodepth2's disparity smoothness: mean-normalised, first order, exp(-mean_c|grad I|).

    Args:
      disp: [B,h,w,1]; image: [B,H,W,3] (area-downsampled to h, w inside).
    Returns:
      [] scalar.
    """
    return edge_aware_smoothness(mean_normalize(disp), image, orders=(1,), edge_coef=1.0)


def discriminative_loss(feature: jax.Array, image: jax.Array) -> jax.Array:
    """L_dis of one feature: -D1 = -(first-order edge-aware term, coefficient 1).

    Negative by construction: minimising it *enlarges* feature gradients where the image is flat
    (the paper's L_dis = -sum e^{-|grad I|} |grad phi|).

    Args:
      feature: [B,h,w,C] encoder feature; image: [B,H,W,3].
    Returns:
      [] scalar <= 0.
    """
    return -edge_aware_smoothness(feature, image, orders=(1,), edge_coef=1.0)


def convergent_loss(feature: jax.Array, image: jax.Array) -> jax.Array:
    """L_cvt of one feature: D2 = second-order edge-aware term (coefficient 1), >= 0.

    Args:
      feature: [B,h,w,C] encoder feature; image: [B,H,W,3].
    Returns:
      [] scalar >= 0.
    """
    return edge_aware_smoothness(feature, image, orders=(2,), edge_coef=1.0)


def feature_regularization(
    features: Sequence[jax.Array], image: jax.Array, *, alpha: float = 1e-3, beta: float = 1e-3
) -> tuple[jax.Array, jax.Array]:
    """FeatureNet regularisers summed over the encoder features (docs/method.md §5.1).

    For feature f_i (i = 0 .. n-1): (-alpha * D1(f_i) + beta * D2(f_i)) / (2^i * n).

    Args:
      features: n (5) maps [B,h_i,w_i,C_i], finest first.
      image: [B,H,W,3] the un-augmented input image (area-downsampled per feature).
      alpha, beta: weights of L_dis and L_cvt.
    Returns:
      (dis [] <= 0: sum of the -alpha*D1 parts, cvt [] >= 0: sum of the beta*D2 parts).
    """
    n = len(features)
    if n == 0:
        raise ValueError("feature_regularization needs at least one feature map")
    dis = jnp.zeros((), image.dtype)
    cvt = jnp.zeros((), image.dtype)
    for i, f in enumerate(features):
        scale = 1.0 / (2**i * n)
        dis = dis + alpha * discriminative_loss(f, image) * scale
        cvt = cvt + beta * convergent_loss(f, image) * scale
    return dis, cvt


def reconstruction_loss(
    reconstructions: Sequence[jax.Array],
    image: jax.Array,
    *,
    ssim_weight: float = 0.85,
    use_robust_l1: bool = True,
    cascade: bool = True,
) -> jax.Array:
    """L_rec = sum_s mean(pe(I_rec_s, I_s)) / n, targets bilinearly downsampled (half-pixel).

    ``cascade`` resizes each scale's target from the previous (finer) one, as the authors'
    FeatureNet pre-training does (``mono_autoencoder/net.py`` reassigns its target inside the scale
    loop): with exact halvings that is a 2x2, 4x4, 8x8 box mean. ``cascade=False`` resizes every
    target straight from ``image`` (their joint model, ``mono_fm_joint``), which at H/4 and H/8
    averages only the middle 2x2 pixels of each cell.

    Args:
      reconstructions: n (4) maps [B,h_s,w_s,3], finest first.
      image: [B,H,W,3] the un-augmented input image.
      ssim_weight, use_robust_l1: see ``photometric_error``.
      cascade: targets resized scale by scale (True) or each from ``image`` (False).
    Returns:
      [] scalar.
    """
    n = len(reconstructions)
    if n == 0:
        raise ValueError("reconstruction_loss needs at least one reconstruction")
    total = jnp.zeros((), image.dtype)
    target = image
    for rec in reconstructions:
        if rec.ndim != 4 or rec.shape[0] != image.shape[0] or rec.shape[-1] != image.shape[-1]:
            raise ValueError(
                f"reconstruction of shape {rec.shape} does not match image {image.shape} in batch/channels"
            )
        target = bilinear_resize(target if cascade else image, rec.shape[1], rec.shape[2])
        total = total + photometric_error(rec, target, ssim_weight, use_robust_l1).mean() / n
    return total
