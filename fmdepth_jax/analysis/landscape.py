"""Loss landscapes of view-synthesis losses around the ground truth, and their basin widths.

The feature-metric paper's central claim is about the *shape* of a loss as a function of depth and
egomotion: in textureless regions the photometric error is nearly flat (small, noisy gradients),
while a well-regularised feature-metric error keeps a wide basin whose gradient points towards the
true value. This module measures exactly that, with pure functions of arrays:

- ``depth_landscape``: the loss restricted to a pixel set as a function of ``x = log s``, where the
  true depth is multiplied by a scale ``s`` (log-spaced, e.g. ``s`` in [0.5, 2]);
- ``pose_landscape``: the loss as a function of an offset ``delta`` added to one of the six pose
  parameters (axis-angle ``rx, ry, rz`` in radians, translation ``tx, ty, tz`` in the units of the
  depth, metres for the synthetic data) of the true target -> source transform;
- both return the loss and its autodiff derivative along the perturbation (forward mode
  ``jax.jvp`` by default, reverse mode ``jax.grad`` on request: the same number), for all
  perturbations at once (``jax.vmap``) and for several pixel sets sharing each warp, so one
  jitted call gives whole curves; all sweeps of one error function and shape share one compilation;
- ``nearest_local_minimum``: where a sampled curve's minimum actually is (its bias);
- ``basin_width``: from a sampled curve's gradients, the width of the contiguous interval around
  the optimum on which the gradient points towards it (see its docstring for the exact rule);
- ``compare_landscapes``: curves and basin widths of the photometric error and of the
  feature-metric error of one or several feature extractors (e.g. FeatureNets), per pixel set.

The loss of a pixel set is ``sum(error * w) / sum(w)`` with ``w`` the pixel-set weights: the
photometric error map of docs/method.md §4.1 (``losses.photometric_error``) between the target and
the warped source at full resolution, or the feature-metric map (``losses.feature_metric_error``) between
``phi(target)`` and the warped ``phi(source)`` at half resolution (``half_resolution_inputs``).
Warps use border clamping exactly as training does (``geometry.warp``); ``pixel_weights`` keeps
only pixels that project into the source at the true depth and pose (optionally a margin away
from both images' borders), a set fixed for the whole curve, so that pixels do not enter or leave
the average as the perturbation moves.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fmdepth_jax import geometry, losses
from fmdepth_jax.runtime import compiler

__all__ = [
    "PARAM_NAMES",
    "Basin",
    "Curve",
    "offset_grid",
    "log_scale_grid",
    "pose_parameters",
    "perturb_pose",
    "masked_mean",
    "pixel_weights",
    "half_resolution_inputs",
    "warp_loss",
    "depth_landscape",
    "pose_landscape",
    "basin_width",
    "nearest_local_minimum",
    "feature_extractor",
    "compare_landscapes",
    "basin_table",
    "format_basin_table",
]

# The six pose parameters in the order of the pose net's 6-vector (docs/method.md §2.3).
PARAM_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")

ErrorFn = Callable[[jax.Array, jax.Array], jax.Array]


# --------------------------------------------------------------------------------------------
# grids and poses
# --------------------------------------------------------------------------------------------


def offset_grid(low: float, high: float, num: int) -> np.ndarray:
    """``num`` evenly spaced values from ``low`` to ``high`` (float64 [num]), 0 snapped to exactly 0.

    With ``low = -high`` and an odd ``num`` the middle sample is exactly the optimum, so the curve
    and its basin are evaluated at the true value itself (linspace leaves ~1e-17 there otherwise).
    """
    if num < 2 or not high > low:
        raise ValueError(
            f"offset_grid: need num >= 2 and high > low, got num={num}, low={low}, high={high}"
        )
    xs = np.linspace(low, high, int(num))
    xs[np.abs(xs) < 1e-9 * (high - low)] = 0.0
    return xs


def log_scale_grid(low: float = 0.5, high: float = 2.0, num: int = 41) -> np.ndarray:
    """Log depth scales ``x = log s`` [num] for ``s`` log-spaced in [low, high] (s = 1 is x = 0)."""
    if not 0.0 < low < 1.0 < high:
        raise ValueError(
            f"log_scale_grid: need 0 < low < 1 < high so that s = 1 is inside, got {low}, {high}"
        )
    return offset_grid(float(np.log(low)), float(np.log(high)), num)


def pose_parameters(T: jax.Array) -> jax.Array:
    """The 6-vector ``(axis-angle, translation)`` of rigid transforms ``T [B,4,4]`` -> ``[B,6]``.

    The inverse of ``geometry.pose_to_matrix(p[:, :3], p[:, 3:])`` (not inverted, ``X' = R X + t``).
    """
    T = jnp.asarray(T, jnp.float32)
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        raise ValueError(f"landscape.pose_parameters: `T` must be [B,4,4], got shape {T.shape}")
    return jnp.concatenate([geometry.matrix_to_axis_angle(T[:, :3, :3]), T[:, :3, 3]], axis=-1)


@compiler.jit
def perturb_pose(T: jax.Array, param, offset) -> jax.Array:
    """``T [B,4,4]`` with ``offset`` added to pose parameter ``param`` (index into PARAM_NAMES).

    The offset is applied in the pose net's parametrisation (docs/method.md §2.3):
    ``R = Rodrigues(v + d e_i)`` for ``param`` < 3, ``t + d e_(i-3)`` otherwise; ``param`` may be a traced integer, so one
    compiled function serves all six parameters.
    """
    p = pose_parameters(T) + offset * jax.nn.one_hot(param, 6, dtype=jnp.float32)
    return geometry.pose_to_matrix(p[:, :3], p[:, 3:])


# --------------------------------------------------------------------------------------------
# the loss of a pixel set
# --------------------------------------------------------------------------------------------


def masked_mean(error_map: jax.Array, weights: jax.Array) -> jax.Array:
    """``sum(error * w) / sum(w)`` over all pixels of the batch, for one or several pixel sets.

    Args:
      error_map: ``[B,H,W]``.
      weights: ``[B,H,W]`` or ``[M,B,H,W]`` (M pixel sets evaluated on the same error map).
    Returns:
      ``[]`` or ``[M]``. An empty pixel set gives 0 (the denominator is floored at 1e-12), not NaN.
    """
    weights = weights.astype(error_map.dtype)
    total = jnp.sum(error_map * weights, axis=(-3, -2, -1))
    return total / jnp.maximum(jnp.sum(weights, axis=(-3, -2, -1)), 1e-12)


def _check_views(target, source, depth, K, T, weights, who):
    shapes = dict(
        target=np.shape(target),
        source=np.shape(source),
        depth=np.shape(depth),
        K=np.shape(K),
        T=np.shape(T),
        weights=np.shape(weights),
    )
    b = shapes["depth"][0] if len(shapes["depth"]) == 3 else None
    ok = (
        len(shapes["target"]) == 4
        and shapes["target"] == shapes["source"]
        and shapes["target"][:3] == shapes["depth"]
        and shapes["weights"][-3:] == shapes["depth"]
        and len(shapes["weights"]) in (3, 4)
        and shapes["K"] == (b, 3, 3)
        and shapes["T"] == (b, 4, 4)
    )
    if not ok:
        raise ValueError(
            f"landscape.{who}: expected target/source [B,H,W,C], depth [B,H,W], weights [B,H,W] or "
            f"[M,B,H,W], K [B,3,3], T [B,4,4] at one resolution, got {shapes}; for feature maps use "
            f"half_resolution_inputs to bring depth, K and weights to the feature resolution."
        )


def pixel_weights(mask, depth, K, T, *, margin: float = 0.0) -> jax.Array:
    """Float weights ``[B,H,W]``: the pixels of ``mask`` that project well inside the source at the truth.

    ``mask & valid`` where ``valid`` means: the pixel is at least ``margin`` pixels from the
    target image's border, and its projection at the true ``depth [B,H,W]`` and ``T [B,4,4]``
    (intrinsics ``K [B,3,3]``) lies in front of the source camera and at least ``margin`` pixels
    inside the source image. Fixing the set at the truth keeps it constant along a curve (pixels
    do not enter or leave the average).

    Why a margin: features computed with zero padding (FeatureNet's conv1 is 7x7 with padding 3)
    differ near the image border from the same surface seen in the interior of the other view, so
    pixels whose receptive field, or whose match's, reaches the border compare padding with
    content; with forward motion those pixels sit at the border of the source and they pull the
    feature-metric minimum towards less motion. ``margin`` >= the receptive-field radius plus the
    bilinear support (3 + 2 full-resolution pixels for phi) keeps that artefact out.
    """
    depth = jnp.asarray(depth, jnp.float32)
    if np.shape(mask) != depth.shape:
        raise ValueError(
            f"landscape.pixel_weights: `mask` shape {np.shape(mask)} differs from depth {depth.shape}"
        )
    if margin < 0:
        raise ValueError(f"landscape.pixel_weights: margin must be >= 0 pixels, got {margin}")
    return _pixel_weights(
        jnp.asarray(mask, bool),
        depth,
        jnp.asarray(K, jnp.float32),
        jnp.asarray(T, jnp.float32),
        jnp.float32(margin),
    )


@compiler.jit  # one compilation instead of a few dozen eagerly dispatched primitives
def _pixel_weights(mask, depth, K, T, margin):
    _, height, width = depth.shape
    pix, z = geometry.project(geometry.backproject(depth, geometry.invert_intrinsics(K)), K, T)

    def inside(u, v):
        return (
            (u >= margin) & (u <= width - 1 - margin) & (v >= margin) & (v <= height - 1 - margin)
        )

    grid = geometry.pixel_grid(height, width)
    valid = inside(pix[..., 0], pix[..., 1]) & (z > 0) & inside(grid[..., 0], grid[..., 1])[None]
    return (mask & valid).astype(jnp.float32)


def half_resolution_inputs(depth, K, weights=None):
    """Depth, intrinsics and pixel weights at the feature resolution H/2 x W/2.

    ``K`` uses ``geometry.half_resolution_intrinsics`` (rows 0 and 1 halved, docs/method.md §2.1);
    under that rule feature pixel ``(i, j)`` sits at full-resolution pixel ``(2i, 2j)``, which is also the
    centre of the 7x7 stride-2 ``conv1`` tap window that produces phi. So depth and weights are
    resized by taking those pixels (``[..., ::2, ::2]``): the exact true depth at each feature
    pixel, with no blending of foreground and background depth across an edge (a 2x2 average would).

    Args:
      depth: ``[B,H,W]`` (H, W even); K: ``[B,3,3]`` at H, W; weights: ``[B,H,W]``, ``[M,B,H,W]`` or None.
    Returns:
      ``(depth [B,H/2,W/2], K [B,3,3], weights [..., B,H/2,W/2] or None)``.
    """
    if np.ndim(depth) != 3 or np.shape(depth)[1] % 2 or np.shape(depth)[2] % 2:
        raise ValueError(
            f"landscape.half_resolution_inputs: `depth` must be [B,H,W] with H, W even, got {np.shape(depth)}"
        )
    depth = jnp.asarray(depth, jnp.float32)
    K_half = geometry.half_resolution_intrinsics(jnp.asarray(K, jnp.float32))
    if weights is None:
        return depth[:, ::2, ::2], K_half, None
    if np.shape(weights)[-3:] != np.shape(depth):
        raise ValueError(
            f"landscape.half_resolution_inputs: `weights` shape {np.shape(weights)} does not end with depth's {np.shape(depth)}"
        )
    weights = jnp.asarray(weights, jnp.float32)
    return depth[:, ::2, ::2], K_half, weights[..., ::2, ::2]


def warp_loss(
    target, source, depth, K, T, weights, error_fn: ErrorFn = losses.photometric_error
) -> jax.Array:
    """Loss of pixel sets for one depth and pose: ``masked_mean(error_fn(target, warp(source)), w)``.

    Args:
      target, source: ``[B,H,W,C]`` images (or feature maps) of the target and source views.
      depth: ``[B,H,W]`` target depth at that resolution; K: ``[B,3,3]``; T: ``[B,4,4]`` target ->
        source; weights: ``[B,H,W]`` or ``[M,B,H,W]`` pixel-set weights (see ``pixel_weights``).
      error_fn: per-pixel map ``(target, warped) -> [B,H,W]``, e.g. ``losses.photometric_error``
        or ``losses.feature_metric_error`` (both symmetric in their arguments).
    Returns:
      ``[]`` (or ``[M]``, one loss per pixel set, all from one warp).
    """
    warped, _ = geometry.warp(source, depth, K, T)
    return masked_mean(error_fn(target, warped), weights)


def _curve(loss, xs, derivative):
    """``vmap`` over ``xs [N]`` of (value, derivative) of ``loss: [] -> [M]``: ``([N,M], [N,M])``.

    ``reverse`` is ``jax.grad`` of each pixel set's loss (one backward pass per set, through
    ``jax.jacrev``); ``forward`` is the same derivative by ``jax.jvp`` (one forward pass carrying
    the tangent for all sets). They agree to float rounding; forward mode is 2-3x faster here on
    CPU because the scalar input makes a tangent cheaper than a reverse sweep through SSIM and the
    bilinear gathers.
    """
    if derivative == "forward":

        def value_and_derivative(x):
            return jax.jvp(loss, (x,), (jnp.ones_like(x),))
    elif derivative == "reverse":

        def value_and_derivative(x):
            return loss(x), jax.jacrev(loss)(x)
    else:
        raise ValueError(
            f"landscape: derivative must be 'forward' or 'reverse', got {derivative!r}"
        )
    return jax.vmap(value_and_derivative)(xs)


@functools.partial(compiler.jit, static_argnames=("error_fn", "derivative"))
def _line_curve(
    target, source, depth, K, T, weights, ts, depth_rate, pose_rate, param, error_fn, derivative
):
    """The loss along a line in (log depth scale, pose parameter ``param``) space, sampled at ``ts``.

    ``L(t) = loss(depth * exp(depth_rate * t), p0 + pose_rate * t * e_param)`` with p0 the true pose
    parameters: ``(1, 0)`` is the depth sweep, ``(0, 1)`` a pose sweep. Both sweeps and all six
    parameters are traced values, so every curve of one error function and shape shares a single
    compilation (compiling dominates the cost of a curve on a CPU).
    """
    p0 = pose_parameters(T)
    direction = jax.nn.one_hot(param, 6, dtype=jnp.float32)

    def loss(t):
        p = p0 + (pose_rate * t) * direction
        T_t = geometry.pose_to_matrix(p[:, :3], p[:, 3:])
        return warp_loss(target, source, depth * jnp.exp(depth_rate * t), K, T_t, weights, error_fn)

    return _curve(loss, ts, derivative)


def depth_landscape(
    target,
    source,
    depth,
    K,
    T,
    weights,
    log_scales,
    error_fn: ErrorFn = losses.photometric_error,
    *,
    derivative: str = "forward",
) -> tuple[np.ndarray, np.ndarray]:
    """Loss and its derivative as the true depth is scaled: ``L(x) = loss(depth * exp(x))``.

    Args:
      target, source, depth, K, T, weights: as ``warp_loss`` (true depth and pose); ``weights``
        ``[B,H,W]`` for one pixel set or ``[M,B,H,W]`` for M sets sharing each warp.
      log_scales: ``[N]`` values of ``x = log s`` (see ``log_scale_grid``).
      error_fn: the per-pixel error map (a static argument: one compilation per function and shape).
      derivative: "forward" (``jax.jvp``) or "reverse" (``jax.grad``); the same number.
    Returns:
      ``(loss, dloss/dx)`` float64 numpy, ``[N]`` (or ``[N,M]``); the derivative is with respect
      to ``log s``.
    """
    _check_views(target, source, depth, K, T, weights, "depth_landscape")
    xs = jnp.asarray(np.asarray(log_scales, np.float32).reshape(-1))
    values, grads = _line_curve(
        *_as_f32(target, source, depth, K, T, weights), xs, 1.0, 0.0, 0, error_fn, derivative
    )
    return np.asarray(values, np.float64), np.asarray(grads, np.float64)


def pose_landscape(
    target,
    source,
    depth,
    K,
    T,
    weights,
    offsets,
    param: int | str,
    error_fn: ErrorFn = losses.photometric_error,
    *,
    derivative: str = "forward",
) -> tuple[np.ndarray, np.ndarray]:
    """Loss and its derivative as one pose parameter of the true ``T`` is offset by ``delta``.

    Args:
      target, source, depth, K, T, weights: as ``depth_landscape``.
      offsets: ``[N]`` offsets ``delta`` (radians for rx..rz, depth units for tx..tz).
      param: index 0..5 or name in PARAM_NAMES (see ``perturb_pose``); traced, so all six share
        one compilation.
      error_fn, derivative: as ``depth_landscape``.
    Returns:
      ``(loss, dloss/ddelta)`` float64 numpy, ``[N]`` (or ``[N,M]``).
    """
    _check_views(target, source, depth, K, T, weights, "pose_landscape")
    index = _param_index(param)
    xs = jnp.asarray(np.asarray(offsets, np.float32).reshape(-1))
    values, grads = _line_curve(
        *_as_f32(target, source, depth, K, T, weights), xs, 0.0, 1.0, index, error_fn, derivative
    )
    return np.asarray(values, np.float64), np.asarray(grads, np.float64)


def _as_f32(*arrays):
    return tuple(jnp.asarray(a, jnp.float32) for a in arrays)


def _param_index(param: int | str) -> int:
    if isinstance(param, str):
        if param not in PARAM_NAMES:
            raise ValueError(
                f"landscape: unknown pose parameter {param!r}; use one of {PARAM_NAMES} or 0..5"
            )
        return PARAM_NAMES.index(param)
    if not 0 <= int(param) < 6:
        raise ValueError(f"landscape: pose parameter index must be 0..5, got {param}")
    return int(param)


# --------------------------------------------------------------------------------------------
# basin width
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Basin:
    """The convergence basin of a sampled curve around the optimum ``x*``.

    Attributes:
      width: ``right - left`` in the units of the curve's x (log s for depth, radians / metres
        for pose parameters).
      left, right: the basin's edges (``left <= x* <= right``).
      censored_left, censored_right: the basin reaches that end of the sampled range, so the true
        basin is at least this wide on that side (the width is a lower bound).
    """

    width: float
    left: float
    right: float
    censored_left: bool
    censored_right: bool


def _side_edge(xs, margins, optimum):
    """Edge of the basin on one side; ``xs`` ordered away from ``optimum``, ``margins`` > 0 = good."""
    if xs.size == 0:
        return optimum, True
    bad = np.nonzero(margins <= 0)[0]
    if bad.size == 0:
        return float(xs[-1]), True
    k = int(bad[0])
    if k == 0:
        # The nearest sample already points away (or is flat): the basin ends at the optimum.
        return optimum, False
    m_good, m_bad = margins[k - 1], margins[k]
    frac = float(np.clip(m_good / (m_good - m_bad), 0.0, 1.0))
    return float(xs[k - 1] + frac * (xs[k] - xs[k - 1])), False


def basin_width(xs, grads, optimum: float = 0.0, *, rel_tol: float = 0.0) -> Basin:
    """Width of the contiguous interval around ``optimum`` on which the gradient points towards it.

    The rule, from the sampled gradients only:
    1. A sample ``x != optimum`` *points towards the optimum* when ``sign(g) == sign(x - optimum)``
       strictly, i.e. its margin ``m = sign(x - optimum) * g - rel_tol * max|g|`` is > 0 (max over
       the whole curve). A gradient that is exactly 0 (a plateau: saturated features, a loss that
       no longer depends on x) does not point anywhere and so is not part of the basin.
       ``rel_tol > 0`` also treats near-flat samples as not converging; note that it then trims
       the bottom of every smooth well too (the gradient vanishes at a minimum), which is why it
       defaults to 0, the pure sign test.
    2. Walking outwards from the optimum on each side, the basin extends over the consecutive
       samples that point towards it and stops at the first that does not: a single contrary
       sample is a local minimum (or maximum) of the curve, where gradient descent would stop,
       so no smoothing or majority vote is applied. The optimum itself is never tested (its
       gradient is 0 or a rounding residue).
    3. The edge between the last good sample ``a`` and the first bad one ``b`` is the linear
       interpolation of the margin to zero, i.e. where the gradient stops pointing inwards (exact
       for a gradient that is linear between samples; at a jump to a plateau it is ``b``); if the
       nearest sample is already bad, the edge is the optimum itself. If every sample to the end
       of the range is good, the edge is the last sample and the side is flagged as censored
       (the basin is at least that wide there).
    Narrow features between samples are invisible, so the width is resolution-limited: sample
    densely enough for the structure of interest.

    Args:
      xs: ``[N]`` strictly increasing sample positions.
      grads: ``[N]`` derivatives of the loss at ``xs``.
      optimum: the true value ``x*`` (0 for log s and for pose offsets), inside ``[xs[0], xs[-1]]``.
      rel_tol: flatness tolerance relative to the curve's largest |gradient| (default 0).
    Returns:
      a ``Basin``.
    """
    xs = np.asarray(xs, np.float64).reshape(-1)
    grads = np.asarray(grads, np.float64).reshape(-1)
    if xs.shape != grads.shape or xs.size < 2:
        raise ValueError(
            f"basin_width: xs {xs.shape} and grads {grads.shape} must be one [N] shape with N >= 2"
        )
    if np.any(np.diff(xs) <= 0):
        raise ValueError("basin_width: xs must be strictly increasing")
    if not xs[0] <= optimum <= xs[-1]:
        raise ValueError(
            f"basin_width: optimum {optimum} lies outside the sampled range [{xs[0]}, {xs[-1]}]"
        )
    if not np.all(np.isfinite(grads)):
        raise ValueError(
            "basin_width: grads contain NaN or inf; fix the loss before measuring its basin"
        )
    if rel_tol < 0:
        raise ValueError(f"basin_width: rel_tol must be >= 0, got {rel_tol}")
    tol = rel_tol * float(np.max(np.abs(grads)))
    margins = np.sign(xs - optimum) * grads - tol
    right = xs > optimum
    left = xs < optimum
    r_edge, r_cens = _side_edge(xs[right], margins[right], float(optimum))
    l_edge, l_cens = _side_edge(xs[left][::-1], margins[left][::-1], float(optimum))
    return Basin(
        width=r_edge - l_edge,
        left=l_edge,
        right=r_edge,
        censored_left=l_cens,
        censored_right=r_cens,
    )


def nearest_local_minimum(xs, grads, optimum: float = 0.0) -> float:
    """The sampled curve's local minimum nearest to ``optimum`` (NaN when the curve has none).

    A local minimum is where the gradient changes sign from negative to positive between two
    consecutive non-zero samples: located by linear interpolation of the gradient to zero when the
    samples are neighbours, or at the centre of the run of exactly-zero samples between them. This
    is where the sampled curve's minimum *is*, as opposed to where it should be (the truth): a
    loss can have a wide basin around a biased minimum (then ``basin_width`` around the truth
    stops at the truth on one side), and this function measures that bias.

    Args:
      xs: ``[N]`` strictly increasing; grads: ``[N]`` derivatives; optimum: the true value.
    Returns:
      the position (float; NaN if no sign change from - to + is sampled).
    """
    xs = np.asarray(xs, np.float64).reshape(-1)
    grads = np.asarray(grads, np.float64).reshape(-1)
    if xs.shape != grads.shape or np.any(np.diff(xs) <= 0):
        raise ValueError(
            f"nearest_local_minimum: xs {xs.shape} must be strictly increasing and match grads {grads.shape}"
        )
    nonzero = np.nonzero(grads)[0]
    minima = []
    for j, k in zip(nonzero[:-1], nonzero[1:]):
        if grads[j] < 0 < grads[k]:
            if k == j + 1:
                minima.append(xs[j] + (xs[k] - xs[j]) * (-grads[j]) / (grads[k] - grads[j]))
            else:
                minima.append(0.5 * (xs[j + 1] + xs[k - 1]))
    if not minima:
        return float("nan")
    minima = np.asarray(minima)
    return float(minima[np.argmin(np.abs(minima - optimum))])


# --------------------------------------------------------------------------------------------
# comparison of losses: photometric vs feature-metric of one or several feature extractors
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Curve:
    """One sampled landscape and its measures.

    Attributes:
      x, loss, grad: ``[N]`` positions, loss values and derivatives dL/dx.
      basin: ``basin_width`` around the truth (x = 0).
      minimum: ``nearest_local_minimum`` (the sampled minimum nearest the truth; NaN if none).
      minimum_basin: ``basin_width`` around ``minimum`` (None when there is no minimum).
    """

    x: np.ndarray
    loss: np.ndarray
    grad: np.ndarray
    basin: Basin
    minimum: float = float("nan")
    minimum_basin: Basin | None = None

    @classmethod
    def measure(cls, x, loss, grad, *, rel_tol: float = 0.0) -> Curve:
        """A Curve with its basin around 0, nearest local minimum and the basin around that."""
        x, loss, grad = (np.asarray(a, np.float64) for a in (x, loss, grad))
        minimum = nearest_local_minimum(x, grad, 0.0)
        minimum_basin = (
            None if np.isnan(minimum) else basin_width(x, grad, minimum, rel_tol=rel_tol)
        )
        return cls(
            x, loss, grad, basin_width(x, grad, 0.0, rel_tol=rel_tol), minimum, minimum_basin
        )

    @property
    def argmin(self) -> float:
        """The sampled position of the curve's minimum."""
        return float(self.x[int(np.argmin(self.loss))])


def feature_extractor(
    model, variables, *, method_name: str = "features"
) -> Callable[[jax.Array], jax.Array]:
    """A jitted ``phi(images [B,H,W,3]) -> [B,H/2,W/2,C]`` from a Flax module (e.g. a FeatureNet).

    Calls ``model.apply(variables, images, method=<method_name>)`` with its default ``train=False``
    (BatchNorm running statistics: a frozen FeatureNet).
    """
    method = getattr(type(model), method_name, None)
    if method is None:
        raise ValueError(
            f"landscape.feature_extractor: {type(model).__name__} has no method {method_name!r}"
        )
    return compiler.jit(lambda images: model.apply(variables, images, method=method))


def compare_landscapes(
    target,
    source,
    depth,
    K,
    T,
    masks: Mapping[str, np.ndarray],
    feature_fns: Mapping[str, Callable[[jax.Array], jax.Array]] | None = None,
    *,
    log_scales=None,
    rotation_offsets=None,
    translation_offsets=None,
    params: Sequence[str] = PARAM_NAMES,
    margin: float = 0.0,
    rel_tol: float = 0.0,
    derivative: str = "forward",
) -> dict[str, dict]:
    """Curves and basin widths of the photometric error and of each feature-metric error.

    Args:
      target, source: ``[B,H,W,3]`` images in [0,1] (H, W even); depth: ``[B,H,W]`` true depth;
        K: ``[B,3,3]`` pixel intrinsics at H, W; T: ``[B,4,4]`` true target -> source transforms.
      masks: pixel-set name -> bool ``[B,H,W]`` (e.g. ``{"textureless": m, "textured": ~m}``); each
        is restricted to pixels that project into the source at the truth (``pixel_weights``),
        ``margin`` full-resolution pixels away from both images' borders.
      feature_fns: loss name -> ``phi(images [B,H,W,3]) -> [B,H/2,W/2,C]`` (``feature_extractor``).
      log_scales: ``[N]`` log depth scales (default ``log_scale_grid(0.5, 2.0, 41)``).
      rotation_offsets, translation_offsets: ``[N]`` offsets for rx..rz (radians) and tx..tz
        (depth units); defaults +-0.1 rad and +-1.0, 41 samples.
      params: which pose parameters to sweep (names from PARAM_NAMES).
      margin: border margin of the pixel sets in pixels (see ``pixel_weights``).
      rel_tol: see ``basin_width``; derivative: see ``depth_landscape``.
    Returns:
      ``{perturbation: {mask name: {loss name: Curve}}}`` with perturbations ``"depth_scale"``
      (x = log s) and the chosen ``params``; loss names ``"photometric"`` then the feature names.
    """
    log_scales = log_scale_grid() if log_scales is None else np.asarray(log_scales, np.float64)
    rotation_offsets = (
        offset_grid(-0.1, 0.1, 41)
        if rotation_offsets is None
        else np.asarray(rotation_offsets, np.float64)
    )
    translation_offsets = (
        offset_grid(-1.0, 1.0, 41)
        if translation_offsets is None
        else np.asarray(translation_offsets, np.float64)
    )
    feature_fns = dict(feature_fns or {})
    if "photometric" in feature_fns:
        raise ValueError(
            "landscape.compare_landscapes: 'photometric' is reserved for the image loss; rename that feature"
        )
    target, source, depth, K, T = _as_f32(target, source, depth, K, T)

    # Loss name -> (target, source, depth, K, error_fn, half resolution?)
    inputs = {"photometric": (target, source, depth, K, losses.photometric_error, False)}
    for name, phi_fn in feature_fns.items():
        phi_t, phi_s = phi_fn(target), phi_fn(source)
        expected = (target.shape[0], target.shape[1] // 2, target.shape[2] // 2)
        if phi_t.shape[:3] != expected:
            raise ValueError(
                f"landscape.compare_landscapes: feature {name!r} gives shape {phi_t.shape}, expected {expected} + (C,)"
            )
        d_h, K_h, _ = half_resolution_inputs(depth, K)
        inputs[name] = (phi_t, phi_s, d_h, K_h, losses.feature_metric_error, True)

    sweeps = {"depth_scale": log_scales}
    for p in params:
        sweeps[p] = rotation_offsets if _param_index(p) < 3 else translation_offsets

    # All pixel sets share each warp: weights [M,B,H,W], curves [N,M].
    mask_names = list(masks)
    if not mask_names:
        raise ValueError(
            "landscape.compare_landscapes: `masks` is empty; pass e.g. {'textureless': mask}"
        )
    weights = jnp.stack([pixel_weights(masks[m], depth, K, T, margin=margin) for m in mask_names])
    results: dict[str, dict] = {key: {m: {} for m in mask_names} for key in sweeps}
    for loss_name, (tgt, src, d, k, error_fn, half) in inputs.items():
        w = half_resolution_inputs(depth, K, weights)[2] if half else weights
        for key, xs in sweeps.items():
            if key == "depth_scale":
                values, grads = depth_landscape(
                    tgt, src, d, k, T, w, xs, error_fn, derivative=derivative
                )
            else:
                values, grads = pose_landscape(
                    tgt, src, d, k, T, w, xs, key, error_fn, derivative=derivative
                )
            for j, m in enumerate(mask_names):
                results[key][m][loss_name] = Curve.measure(
                    xs, values[:, j], grads[:, j], rel_tol=rel_tol
                )
    return results


def basin_table(results: Mapping[str, Mapping[str, Mapping[str, Curve]]]) -> list[dict]:
    """Flat rows: ``perturbation, pixels, loss, width, left, right, censored`` (basin around the
    truth), ``argmin`` (sampled minimum), ``minimum`` (nearest local minimum) and ``minimum_width``
    (basin width around it; NaN without a minimum)."""
    rows = []
    for key, by_mask in results.items():
        for mask_name, by_loss in by_mask.items():
            for loss_name, curve in by_loss.items():
                b, mb = curve.basin, curve.minimum_basin
                rows.append(
                    dict(
                        perturbation=key,
                        pixels=mask_name,
                        loss=loss_name,
                        width=b.width,
                        left=b.left,
                        right=b.right,
                        censored=b.censored_left or b.censored_right,
                        argmin=curve.argmin,
                        minimum=curve.minimum,
                        minimum_width=float("nan") if mb is None else mb.width,
                        minimum_censored=mb is not None and (mb.censored_left or mb.censored_right),
                    )
                )
    return rows


_TABLE_VALUES = {
    "width": "censored",
    "minimum_width": "minimum_censored",
    "minimum": None,
    "argmin": None,
}


def format_basin_table(
    results: Mapping[str, Mapping[str, Mapping[str, Curve]]], value: str = "width"
) -> str:
    """A plain-text table: one row per (perturbation, pixel set), one column per loss.

    ``value``: "width" (basin width around the truth), "minimum" (nearest local minimum, the bias
    of the loss), "minimum_width" (basin width around that minimum) or "argmin". Units of x:
    log s for the depth scale, radians / depth units for pose parameters. A ``+`` after a width
    marks a censored basin (it reaches the end of the sampled range: a lower bound).
    """
    if value not in _TABLE_VALUES:
        raise ValueError(
            f"format_basin_table: value must be one of {tuple(_TABLE_VALUES)}, got {value!r}"
        )
    rows = basin_table(results)
    loss_names = list(dict.fromkeys(r["loss"] for r in rows))
    keys = list(dict.fromkeys((r["perturbation"], r["pixels"]) for r in rows))
    cell = {(r["perturbation"], r["pixels"], r["loss"]): r for r in rows}
    flag = _TABLE_VALUES[value]
    head = f"{'perturbation':<13}{'pixels':<13}" + "".join(f"{n:>16}" for n in loss_names)
    lines = [head, "-" * len(head)]
    for key, mask_name in keys:
        cells = []
        for n in loss_names:
            r = cell.get((key, mask_name, n))
            if r is None:
                cells.append(f"{'':>16}")
            else:
                mark = "+" if flag is not None and r[flag] else " "
                cells.append(f"{r[value]:>15.4f}{mark}")
        lines.append(f"{key:<13}{mask_name:<13}" + "".join(cells))
    return "\n".join(lines)
