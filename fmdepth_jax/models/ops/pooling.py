"""The networks' max pooling: separable, with a gradient that reuses the forward's argmax.

``max_pool`` computes ``torch.nn.MaxPool2d(window, stride, padding)`` on NHWC maps (padded cells
are -inf and never win), as two 1-D max filters, along W and then along H. A k x k window max is
the max over rows of the row maxima, so this is exact, and the first maximum in row-major order
wins ties, as in XLA's (and PyTorch's) own gradient; ties are common here, since the pools follow
ReLUs.

Why not ``flax.linen.max_pool`` (``lax.reduce_window`` max): on XLA:CPU the 2-D window and, far
more, its transpose (a variadic reduce-window that tracks the argmax's coordinates) are slow. The
FeatDepth decoder's chained residual pooling runs sixteen 5x5/1 pools per step, and in the paper
configuration's train step they took ~3 s of ~11 s (profile of ``bench/train_step.py``). Per
[2,48,160,256] map (scratch microbenchmark, 2-core CPU): forward 93 -> 6 ms, forward + gradient
424 -> 73 ms. Each 1-D filter is a chain of ``window`` strided slices compared in order; it keeps
the winning offset (int8) as the residual, and its ``custom_vjp`` routes every output gradient
back to that offset: at stride 1 through ``window`` shifted slices of the once-padded gradient, at
larger strides with ``window`` interior-padded pads, all elementwise.

Autodiff: reverse mode of first order (``custom_vjp``; vmap and scan work through it). Forward mode
and second derivatives: trace inside ``with conv.xla_convolutions():``, under which ``max_pool``
traces ``flax.linen.max_pool`` (the switch that also gives plain XLA convolutions).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from fmdepth_jax.models.ops import conv


def _output_size(size: int, window: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - window) // stride + 1


def _padded(x: jax.Array, axis: int, padding: int) -> jax.Array:
    pads = [(0, 0)] * x.ndim
    pads[axis] = (padding, padding)
    return jnp.pad(x, pads, constant_values=-jnp.inf)


def _candidates(x: jax.Array, axis: int, window: int, stride: int, padding: int) -> list[jax.Array]:
    """The ``window`` strided views of the padded map whose elementwise max is the 1-D pool."""
    xp = _padded(x, axis, padding)
    n_out = _output_size(x.shape[axis], window, stride, padding)
    return [
        lax.slice_in_dim(xp, i, i + (n_out - 1) * stride + 1, stride=stride, axis=axis)
        for i in range(window)
    ]


def _max_and_argmax(x, axis, window, stride, padding):
    views = _candidates(x, axis, window, stride, padding)
    best, offset = views[0], jnp.zeros(views[0].shape, jnp.int8)
    for i in range(1, window):
        better = views[i] > best  # strict: the first maximum keeps ties
        best = jnp.where(better, views[i], best)
        offset = jnp.where(better, jnp.int8(i), offset)
    return best, offset


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3, 4))
def max_filter_1d(x: jax.Array, axis: int, window: int, stride: int, padding: int) -> jax.Array:
    """1-D max pool along ``axis``: out[o] = max_i xpad[o*stride + i], i < window, -inf padding.

    [..., n, ...] -> [..., (n + 2*padding - window) // stride + 1, ...].
    """
    return _max_and_argmax(x, axis, window, stride, padding)[0]


def _max_filter_fwd(x, axis, window, stride, padding):
    best, offset = _max_and_argmax(x, axis, window, stride, padding)
    return best, (offset, x.shape[axis])


def _max_filter_bwd(axis, window, stride, padding, residuals, g):
    offset, n = residuals
    if stride == 1:
        return (_scatter_to_offsets_stride1(g, offset, axis, window, padding, n),)
    n_out = g.shape[axis]
    zero = jnp.zeros((), g.dtype)
    dx = None
    for i in range(window):
        # output o drew from padded position o*stride + i: place its gradient there, drop the pads
        lo = i
        hi = n + 2 * padding - (i + (n_out - 1) * stride + 1)
        config = [(0, 0, 0)] * g.ndim
        config[axis] = (lo, hi, stride - 1)
        placed = lax.pad(jnp.where(offset == i, g, zero), zero, config)
        placed = lax.slice_in_dim(placed, padding, padding + n, axis=axis)
        dx = placed if dx is None else dx + placed
    return (dx,)


def _scatter_to_offsets_stride1(g, offset, axis, window, padding, n):
    """The stride-1 gradient: input p gets g[o] from every output o = p + padding - i whose winning
    offset is i. The gradient and the offsets are padded once and read through ``window`` shifted
    slices, so the sum is one elementwise pass; a pad per offset (the strided form) put ``window``
    full-size pads in front of it: 89-94 ms against 49-52 ms for a [2,48,160,256] 5x5 pool's
    forward and gradient (one process, a loaded 2-core host), the same sums in the same order."""
    reach = window - 1
    pads = [(0, 0)] * g.ndim
    pads[axis] = (reach, reach)
    g_padded = jnp.pad(g, pads)
    offset_padded = jnp.pad(offset, pads, constant_values=-1)
    zero = jnp.zeros((), g.dtype)
    dx = None
    for i in range(window):
        start = reach + padding - i
        term = jnp.where(
            lax.slice_in_dim(offset_padded, start, start + n, axis=axis) == i,
            lax.slice_in_dim(g_padded, start, start + n, axis=axis),
            zero,
        )
        dx = term if dx is None else dx + term
    return dx


max_filter_1d.defvjp(_max_filter_fwd, _max_filter_bwd)


def max_pool(x: jax.Array, window: int, stride: int, padding: int) -> jax.Array:
    """``torch.nn.MaxPool2d(window, stride, padding)`` of an NHWC map (see the module docstring).

    Args:
      x: [B,H,W,C] floating point.
      window, stride, padding: square window, stride and -inf padding; padding <= window // 2 (as
        PyTorch requires), so that every window holds a real cell.
    Returns:
      [B,Ho,Wo,C] with Ho = (H + 2*padding - window) // stride + 1 (Wo alike).
    """
    if x.ndim != 4:
        raise ValueError(f"max_pool expects an NHWC map [B,H,W,C], got shape {tuple(x.shape)}")
    if not (window >= 1 and stride >= 1 and 0 <= padding <= window // 2):
        raise ValueError(
            f"max_pool: window={window}, stride={stride}, padding={padding}; need window >= 1, "
            f"stride >= 1 and 0 <= padding <= window // 2"
        )
    if window > 127:
        raise ValueError(f"max_pool: window={window} exceeds the int8 argmax offsets (at most 127)")
    if min(x.shape[1:3]) + 2 * padding < window:
        raise ValueError(
            f"max_pool: a {window}x{window} window does not fit the map {tuple(x.shape)} "
            f"padded by {padding}"
        )
    if not conv.fast_paths_enabled():
        pads = ((padding, padding), (padding, padding))
        return nn.max_pool(x, (window, window), strides=(stride, stride), padding=pads)
    rows = max_filter_1d(x, 2, window, stride, padding)
    return max_filter_1d(rows, 1, window, stride, padding)
