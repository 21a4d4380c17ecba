"""3x3 stride-1 convolutions by Winograd's minimal filtering, F(m x m, 3 x 3), with its own gradients.

``conv3x3`` is the 'VALID' convolution of an input padded beforehand (the decoders pad by
reflection, the encoders with zeros: ``models.ops.conv`` pads and calls it).

A 3x3 convolution computes each m x m block of outputs from an (m+2) x (m+2) tile of the input.
Winograd's algorithm transforms the tile (``B^T d B``) and the kernel (``G g G^T``) so that the
block is ``A^T [(G g G^T) * (B^T d B)] A``: per tile and channel pair (m+2)^2 products instead of
9 m^2, as (m+2)^2 matrix products over channels [tiles, Cin] x [Cin, Cout] (Lavin and Gray, "Fast
Algorithms for Convolutional Neural Networks", 2016). F(2x2) needs 16/36 of the direct
convolution's products, F(4x4) 36/144. The transforms are additions over the maps, memory-bound
passes that the products must outweigh: ``models.ops.conv.winograd_block`` chooses where F(4x4) is
used, from the measurements in `docs/performance.md`.

Both gradients keep the products in that form: the input gradient of a 'VALID' 3x3 stride-1
convolution is the 'VALID' convolution of the output gradient, padded by 2, with the kernel flipped
and its channels swapped, and the kernel gradient is ``G^T [V^T (A dY A^T)] G`` with the input's
transformed tiles V recomputed from the input (storing them would hold (m+2)^2/m^2 copies of it).

The results equal the direct convolution's to float32 round-off: the transforms' coefficients
(0, ±1, ±2, ±4, ±5, their inverses) are exact in float32, and the sums run in another order. In
``tests/test_winograd.py`` the relative difference is about 1e-6 for F(2x2) and 1e-5 for F(4x4).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

# (B^T, G, A^T) of F(m, 3) for m = 2 (interpolation points 0, 1, -1) and m = 4 (0, ±1, ±2).
_TRANSFORMS = {
    2: (
        np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32),
        np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32),
        np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32),
    ),
    4: (
        np.array(
            [
                [4, 0, -5, 0, 1, 0],
                [0, -4, -4, 1, 1, 0],
                [0, 4, -4, -1, 1, 0],
                [0, -2, -1, 2, 1, 0],
                [0, 2, -1, -2, 1, 0],
                [0, 4, 0, -5, 0, 1],
            ],
            np.float32,
        ),
        np.array(
            [
                [1 / 4, 0, 0],
                [-1 / 6, -1 / 6, -1 / 6],
                [-1 / 6, 1 / 6, -1 / 6],
                [1 / 24, 1 / 12, 1 / 6],
                [1 / 24, -1 / 12, 1 / 6],
                [0, 0, 1],
            ],
            np.float32,
        ),
        np.array(
            [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]],
            np.float32,
        ),
    ),
}
TILE_SIZES = tuple(_TRANSFORMS)


def _combine(matrix: np.ndarray, parts: list) -> list:
    """[sum_i matrix[a, i] * parts[i] for each row a], skipping zero coefficients (the transforms
    are sparse: 2-4 terms per row)."""
    out = []
    for row in matrix:
        terms = [(float(c), p) for c, p in zip(row, parts) if c != 0]
        acc = None
        for c, p in terms:
            term = p if c == 1 else (-p if c == -1 else c * p)
            acc = term if acc is None else acc + term
        out.append(acc)
    return out


def _grid(h: int, w: int, m: int) -> tuple[int, int]:
    """Tiles per column and row covering an h x w output with m x m blocks."""
    return -(-h // m), -(-w // m)


def input_tiles(x: jax.Array, m: int) -> jax.Array:
    """The transformed input tiles B^T d B of a map whose 'VALID' 3x3 convolution is wanted.

    Args:
      x: [N,H+2,W+2,C], the padded input of an [N,H,W,*] output.
      m: output block size (2 or 4).
    Returns:
      [(m+2)^2, N*th*tw, C], th x tw tiles (``_grid(H, W, m)``), tile (i, j) covering input rows
      m*i .. m*i+m+1 and the same columns (zeros past the input's end).
    """
    bt = _TRANSFORMS[m][0]
    a = m + 2
    n, hp, wp, c = x.shape
    th, tw = _grid(hp - 2, wp - 2, m)
    xp = jnp.pad(x, ((0, 0), (0, m * th + 2 - hp), (0, m * tw + 2 - wp), (0, 0)))
    rows = _combine(bt, [xp[:, r : r + m * (th - 1) + 1 : m] for r in range(a)])
    # materialised between the two passes: fused, XLA recomputed the row sums for every output
    # (the [2,48,160,256] map's F(2x2) tiles: 72 ms fused, 41 ms in two passes)
    rows = lax.optimization_barrier(jnp.stack(rows))  # [a, N, th, m*tw+2, C]
    cols = _combine(bt, [rows[:, :, :, s : s + m * (tw - 1) + 1 : m] for s in range(a)])
    return jnp.stack(cols, axis=1).reshape(a * a, n * th * tw, c)


def _kernel_tiles(w: jax.Array, m: int) -> jax.Array:
    """G g G^T of a [3,3,Cin,Cout] kernel: [(m+2)^2, Cin, Cout]."""
    g = jnp.asarray(_TRANSFORMS[m][1], w.dtype)
    a = m + 2
    return jnp.einsum("ai,bj,ijck->abck", g, g, w).reshape(a * a, w.shape[2], w.shape[3])


def _output_blocks(products: jax.Array, n: int, h: int, w: int, m: int) -> jax.Array:
    """A^T M A of the per-tile products [(m+2)^2, N*th*tw, K], assembled into [N,H,W,K]."""
    at = _TRANSFORMS[m][2]
    a = m + 2
    th, tw = _grid(h, w, m)
    k = products.shape[-1]
    p = products.reshape(a, a, n, th, tw, k)
    rows = _combine(at, [p[i] for i in range(a)])  # m x [a, N, th, tw, K]
    blocks = [_combine(at, [r[j] for j in range(a)]) for r in rows]  # m x m x [N, th, tw, K]
    y = jnp.stack([jnp.stack(b, axis=3) for b in blocks], axis=2)  # [N, th, m, tw, m, K]
    return y.reshape(n, m * th, m * tw, k)[:, :h, :w]


def _output_gradient_tiles(dy: jax.Array, m: int) -> jax.Array:
    """The transpose of ``_output_blocks``: A dY A^T of the output gradient's blocks.

    Args:
      dy: [N,H,W,K].
    Returns:
      [(m+2)^2, N*th*tw, K].
    """
    at = _TRANSFORMS[m][2]
    n, h, w, k = dy.shape
    th, tw = _grid(h, w, m)
    blocks = jnp.pad(dy, ((0, 0), (0, m * th - h), (0, m * tw - w), (0, 0)))
    blocks = blocks.reshape(n, th, m, tw, m, k)
    per_i = [blocks[:, :, i] for i in range(m)]  # m x [N, th, tw, m, K]
    rows = _combine(at.T, per_i)  # a x [N, th, tw, m, K]
    tiles = [t for r in rows for t in _combine(at.T, [r[:, :, :, j] for j in range(m)])]
    return jnp.stack(tiles).reshape(len(tiles), n * th * tw, k)


def _batched_product(lhs: jax.Array, rhs: jax.Array, contract: tuple[int, int]) -> jax.Array:
    """Per-tile-position matrix products over the leading axis of both operands."""
    return lax.dot_general(lhs, rhs, (((contract[0],), (contract[1],)), ((0,), (0,))))


def _forward(x: jax.Array, w: jax.Array, m: int) -> jax.Array:
    n, hp, wp, _ = x.shape
    products = _batched_product(input_tiles(x, m), _kernel_tiles(w, m), (2, 1))
    return _output_blocks(products, n, hp - 2, wp - 2, m)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv3x3(x: jax.Array, w: jax.Array, m: int = 4) -> jax.Array:
    """'VALID' 3x3 stride-1 convolution by F(m x m, 3 x 3).

    Args:
      x: [N,H+2,W+2,Cin] (NHWC), padded beforehand.
      w: [3,3,Cin,Cout] (HWIO).
      m: output block size, 2 or 4.
    Returns:
      [N,H,W,Cout], ``lax.conv_general_dilated(x, w, (1, 1), 'VALID')`` to round-off.
    """
    if m not in _TRANSFORMS:
        raise ValueError(f"winograd.conv3x3: block size m must be one of {TILE_SIZES}, got {m}")
    if x.ndim != 4 or w.shape[:2] != (3, 3) or w.shape[2] != x.shape[3] or min(x.shape[1:3]) < 3:
        raise ValueError(
            f"winograd.conv3x3 takes x [N,H,W,C] with H, W >= 3 and w [3,3,C,K], got {x.shape} "
            f"and {w.shape}"
        )
    return _forward(x, w, m)


def _conv3x3_fwd(x, w, m):
    return conv3x3(x, w, m), (x, w)


def input_gradient(dy: jax.Array, w: jax.Array, m: int) -> jax.Array:
    """The input gradient of ``conv3x3``: dy [N,H,W,Cout], w [3,3,Cin,Cout] -> [N,H+2,W+2,Cin]."""
    padded = jnp.pad(dy, ((0, 0), (2, 2), (2, 2), (0, 0)))
    return _forward(padded, jnp.transpose(w[::-1, ::-1], (0, 1, 3, 2)), m)


def kernel_gradient(x: jax.Array, dy: jax.Array, m: int) -> jax.Array:
    """The kernel gradient of ``conv3x3``: x [N,H+2,W+2,Cin], dy [N,H,W,Cout] -> [3,3,Cin,Cout]."""
    a = m + 2
    g = jnp.asarray(_TRANSFORMS[m][1], x.dtype)
    per_tile = _batched_product(input_tiles(x, m), _output_gradient_tiles(dy, m), (1, 1))
    per_tile = per_tile.reshape(a, a, x.shape[-1], dy.shape[-1])
    return jnp.einsum("ai,bj,abck->ijck", g, g, per_tile)


def _conv3x3_bwd(m, residuals, dy):
    x, w = residuals
    return input_gradient(dy, w, m), kernel_gradient(x, dy, m)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)
