"""The networks' nearest-neighbour 2x upsampling, with a gradient of four strided slices.

``nearest2x`` is ``F.interpolate(x, scale_factor=2, mode='nearest')`` on NHWC maps. Its gradient sums
each 2x2 block of the output gradient. Autodiff of the broadcast-and-reshape (or of ``jnp.repeat``)
gives that sum as a reduction over two size-2 axes, which XLA:CPU fuses with its neighbours into a
slow loop; as the sum of the four strided views of the gradient it is one elementwise pass. The
leaky ReLU and upsampling of the FeatDepth decoder's finest stage, forward and gradient, at
[2,48,160,256] -> [2,96,320,256]: 15.5 ms with ``jnp.repeat``, 8.5 ms with this gradient (one
process, a loaded 2-core host). The four views are added in a fixed order, so the gradient equals
the reduction's to float32 round-off.

Autodiff: reverse mode of first order (``custom_vjp``). Forward mode and second derivatives: trace
inside ``with conv.xla_convolutions():``, under which ``nearest2x`` traces ``jnp.repeat``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fmdepth_jax.models.ops import conv


def _broadcast2x(x: jax.Array) -> jax.Array:
    b, h, w, c = x.shape
    return jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c)).reshape(
        b, 2 * h, 2 * w, c
    )


@jax.custom_vjp
def _nearest2x(x: jax.Array) -> jax.Array:
    return _broadcast2x(x)


def _nearest2x_fwd(x):
    return _broadcast2x(x), None


def _nearest2x_bwd(_, g):
    return (g[:, 0::2, 0::2] + g[:, 1::2, 0::2] + g[:, 0::2, 1::2] + g[:, 1::2, 1::2],)


_nearest2x.defvjp(_nearest2x_fwd, _nearest2x_bwd)


def nearest2x(x: jax.Array) -> jax.Array:
    """Nearest-neighbour 2x upsampling: [B,h,w,C] -> [B,2h,2w,C], out[2i+a, 2j+b] = x[i, j]."""
    if x.ndim != 4:
        raise ValueError(f"nearest2x expects an NHWC map [B,h,w,C], got shape {tuple(x.shape)}")
    if not conv.fast_convolutions_enabled():
        return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return _nearest2x(x)


# ------------------------------------------------------------------------------------------------
# A 3x3 convolution of the upsampled map, computed at the map's own resolution.
# ------------------------------------------------------------------------------------------------

_LAYOUT = ("NHWC", "HWIO", "NHWC")
#: Up to this many output channels the four parities are one convolution (see below).
_FEW_OUTPUTS = 4


def _phase_taps(kernel: jax.Array, axis: int, phase: int) -> jax.Array:
    """The 2 taps along ``axis`` that a 3-tap kernel has on the nearest-2x map's source pixels for
    the output rows (or columns) of one parity: even outputs read sources (i-1, i) with taps
    (k0, k1 + k2), odd outputs (i, i+1) with (k0 + k1, k2)."""
    k = [jax.lax.index_in_dim(kernel, i, axis, keepdims=True) for i in range(3)]
    pair = (k[0], k[1] + k[2]) if phase == 0 else (k[0] + k[1], k[2])
    return jnp.concatenate(pair, axis=axis)


def _interleave(phases: list[list[jax.Array]]) -> jax.Array:
    """[[p00, p01], [p10, p11]], each [B,h,w,C] -> [B,2h,2w,C] with out[2i+a, 2j+b] = p_ab[i, j]."""
    b, h, w, c = phases[0][0].shape
    rows = [jnp.stack(pair, axis=3) for pair in phases]  # [B,h,w,2,C] per row parity
    return jnp.stack(rows, axis=2).reshape(b, 2 * h, 2 * w, c)


def conv3x3_of_nearest2x(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """The 3x3 convolution (no bias) of the reflection-padded (pad 1) ``nearest2x(x)``, computed
    from ``x`` without forming the upsampled map.

    Each output parity (row a, column b) of the convolution reads a 2x2 window of source pixels
    with a 2x2 kernel of summed taps (``_phase_taps``), and the reflection padding of the upsampled
    map is the edge padding of ``x``. The four 2x2 convolutions at the source resolution hold 16/36
    of the 3x3 convolution's products; for the FeatDepth decoder they skip forming, padding and
    differentiating its largest maps. Equal to ``conv(reflect_pad(nearest2x(x)), kernel)`` to
    float32 round-off (the taps are summed before the products).

    Args:
      x: [B,h,w,Cin], h, w >= 1.
      kernel: [3,3,Cin,Cout] (HWIO).
    Returns:
      [B,2h,2w,Cout].
    """
    if x.ndim != 4 or kernel.shape[:2] != (3, 3) or kernel.shape[2] != x.shape[-1]:
        raise ValueError(
            f"conv3x3_of_nearest2x expects x [B,h,w,Cin] and a kernel [3,3,Cin,Cout], got "
            f"{tuple(x.shape)} and {tuple(kernel.shape)}"
        )
    b, h, w, _ = x.shape
    cout = kernel.shape[-1]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    if cout <= _FEW_OUTPUTS:
        # a few outputs (a disparity head): one 3x3 convolution whose 4*Cout outputs are the
        # parities' 2x2 kernels placed in a 3x3 window, rather than four thin convolutions
        stacked = []
        for a in range(2):
            rows = _phase_taps(kernel, 0, a)
            for b_ in range(2):
                taps = _phase_taps(rows, 1, b_)
                stacked.append(jnp.pad(taps, ((a, 1 - a), (b_, 1 - b_), (0, 0), (0, 0))))
        y = conv.conv_general_dilated(
            padded, jnp.concatenate(stacked, axis=-1), (1, 1), "VALID", dimension_numbers=_LAYOUT
        )
        y = y.reshape(b, h, w, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5)
        return y.reshape(b, 2 * h, 2 * w, cout)
    phases = []
    for a in range(2):
        rows = _phase_taps(kernel, 0, a)
        row = []
        for b in range(2):
            window = padded[:, a : a + h + 1, b : b + w + 1]
            row.append(
                conv.conv_general_dilated(
                    window, _phase_taps(rows, 1, b), (1, 1), "VALID", dimension_numbers=_LAYOUT
                )
            )
        phases.append(row)
    return _interleave(phases)
