"""Procedural textures of a synthetic world: lattice noise, box-filtered line and cell patterns,
and the albedo of the ground and of the boxes' faces (numpy, per hit point).

Textures are functions of the hit point, box-filtered over the pixel footprint (analytic
pulse-train integrals; noise octaves fade out before they alias), so views agree and frames do
not flicker as the camera moves.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fmdepth_jax.data.synthetic.street import (
    BRICK,
    CAR_GLASS,
    CAR_PAINT,
    FLAT_WALL,
    ROAD,
    ROAD_HALF_WIDTH_M,
    SIDEWALK,
    SIDING,
    WINDOWS,
    Layout,
)

# One fixed table of uniform numbers replaces a per-pixel integer hash: a lattice lookup is a
# single gather (a hash costs a dozen uint64 passes). Lattices repeat every 256 cells, i.e.
# every 90 m or more for the coarsest patterns, far beyond what one frame shows at once. The
# table is stored with its first row and column repeated at the end (257 x 257), so the four
# corners of a lattice cell are at fixed offsets 0, 1, 257, 258 from the first.
_TABLE_SIZE = 256
_TABLE_STRIDE = _TABLE_SIZE + 1
_TABLE = np.random.default_rng(0x5A17AB1E).random((_TABLE_SIZE, _TABLE_SIZE)).astype(np.float32)
_TABLE = np.pad(_TABLE, ((0, 1), (0, 1)), mode="wrap").ravel()


def _cell_index(ix, iy, salt):
    """Flat table index of lattice point ``(ix, iy)`` (int arrays) shifted by ``salt`` (int or
    int64 array; bits 0-7 shift columns, bits 8-15 rows)."""
    salt = np.asarray(salt, np.int64)
    col = (ix + (salt & 255)) & 255
    row = (iy + ((salt >> 8) & 255)) & 255
    return row * _TABLE_STRIDE + col


def _lattice01(ix, iy, salt):
    """Uniform numbers in [0, 1) at integer lattice points, decorrelated by ``salt``."""
    return _TABLE[_cell_index(ix, iy, salt)]


def _value_noise(x, y, salt):
    """Smooth lattice noise in [0, 1] at points ``(x, y)`` (unit lattice, smoothstep blend)."""
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    i = _cell_index(x0.astype(np.int64), y0.astype(np.int64), salt)
    v00, v10 = _TABLE[i], _TABLE[i + 1]
    v01, v11 = _TABLE[i + _TABLE_STRIDE], _TABLE[i + _TABLE_STRIDE + 1]
    top = v00 + (v10 - v00) * sx
    bottom = v01 + (v11 - v01) * sx
    return top + (bottom - top) * sy


def _fade(cycles_per_pixel):
    """Weight of a texture component given its frequency in cycles per pixel footprint.

    Full weight up to 0.25 cycles/pixel (4 pixels per cycle), zero at the Nyquist limit 0.5, so
    detail disappears smoothly with distance instead of aliasing.
    """
    return np.clip(2.0 - 4.0 * cycles_per_pixel, 0.0, 1.0)


def _fbm(x, y, fw, base_freq: float, octaves: int, salt):
    """Footprint-filtered fractal noise, zero mean, amplitude about +-0.5 at full detail.

    Args: x, y: surface coordinates [n] (metres); fw: [n] footprint (metres per pixel); octaves
    whose frequency no pixel resolves are skipped.
    """
    total = np.zeros_like(x)
    freq, amp, norm = base_freq, 1.0, 0.0
    for o in range(octaves):
        w = _fade(fw * freq)
        norm += amp
        if w.size and w.max() > 0.0:
            total += (amp * w) * (_value_noise(x * freq, y * freq, salt + 0x3A7 * (o + 1)) - 0.5)
        freq *= 2.7
        amp *= 0.65
    return total * (1.6 / norm)


def _pulse_integral(x, period: float | np.ndarray, width: float | np.ndarray):
    """Length of ``[0, x]`` covered by lines ``[k P, k P + w)`` (antiderivative of the train)."""
    n = np.floor(x / period)
    return n * width + np.minimum(x - n * period, width)


def _filtered_lines(x, fw, period, width):
    """Coverage in [0, 1] of a periodic line pattern box-filtered over ``[x - fw/2, x + fw/2]``.

    Lines occupy ``[k period, k period + width)``. Exact box filter of the pattern, faded to the
    mean coverage as the period approaches two footprints (anti-aliased).
    """
    fw = np.maximum(fw, 1e-6)
    lo, hi = x - 0.5 * fw, x + 0.5 * fw
    cover = (_pulse_integral(hi, period, width) - _pulse_integral(lo, period, width)) / fw
    # A box filter still leaves energy near the sampling limit when a period spans only a few
    # footprints (it aliases and resamples badly): fade towards the mean coverage there.
    mean = width / period
    return mean + (cover - mean) * _fade(fw / period)


def _filtered_band(x, fw, a: float, b: float):
    """Coverage in [0, 1] of the single band ``[a, b]`` box-filtered over the footprint."""
    fw = np.maximum(fw, 1e-6)
    lo, hi = x - 0.5 * fw, x + 0.5 * fw
    return (np.clip(hi, a, b) - np.clip(lo, a, b)) / fw


def _cell_neighbour(x, fw, period):
    """Box filter of a piecewise-constant cell pattern along one axis (cells of ``period``).

    Returns ``(i, j, w)``: the cell ``i`` containing ``x``, the neighbour ``j`` across the nearer
    boundary and its share ``w`` in [0, 0.5] of the footprint ``[x - fw/2, x + fw/2]`` (exact
    while the footprint is smaller than a cell).
    """
    q = x / period
    i = np.floor(q)
    r = (q - i) * period  # position inside the cell
    left = r < 0.5 * period
    j = np.where(left, i - 1, i + 1)
    dist = np.where(left, r, period - r)
    w = np.clip((0.5 * fw - dist) / np.maximum(fw, 1e-6), 0.0, 0.5)
    return i.astype(np.int64), j.astype(np.int64), w


def _filtered_cells(ix, jx, wx, iy, jy, wy, salt):
    """Random cell values [0,1) (table lookups) box-filtered with the weights of
    ``_cell_neighbour`` along x and y (four cells)."""
    return (1 - wx) * ((1 - wy) * _lattice01(ix, iy, salt) + wy * _lattice01(ix, jy, salt)) + wx * (
        (1 - wy) * _lattice01(jx, iy, salt) + wy * _lattice01(jx, jy, salt)
    )


def _ground_albedo(x, z, fw_x, fw_z, salt: int):
    """Asphalt with lane markings on the road, paving slabs on the sidewalks.

    Args: x, z: [n] ground coordinates; fw_x, fw_z: [n] footprints (metres per pixel).
    Returns (grey [n] float32, material [n] uint8).
    """
    grey = np.empty(x.size, np.float32)
    road = np.abs(x) < ROAD_HALF_WIDTH_M
    r, w = np.flatnonzero(road), np.flatnonzero(~road)
    if r.size:
        xr, zr, fxr, fzr = x[r], z[r], fw_x[r], fw_z[r]
        # Asphalt: grey with strong multi-scale grain and darker patches.
        g = 0.34 + 0.22 * _fbm(xr, zr, np.maximum(fxr, fzr), 0.35, 5, salt + 11)
        for xc, dashed in (
            (-1.75, True),
            (1.75, True),
            (-(ROAD_HALF_WIDTH_M - 0.25), False),
            (ROAD_HALF_WIDTH_M - 0.25, False),
        ):
            # Lane lines 16 cm wide: dashed (3 m every 9 m) between lanes, solid at the edges.
            near = np.flatnonzero(np.abs(xr - xc) < 0.08 + fxr)
            if near.size:
                paint = _filtered_band(xr[near], fxr[near], xc - 0.08, xc + 0.08)
                if dashed:
                    paint *= _filtered_lines(zr[near], fzr[near], 9.0, 3.0)
                g[near] += (0.88 - g[near]) * paint
        grey[r] = g
    if w.size:
        xw, zw, fxw, fzw = x[w], z[w], fw_x[w], fw_z[w]
        # Sidewalk: 1.2 m slabs with joints and per-slab tone.
        slab_area = (1 - _filtered_lines(xw, fxw, 1.2, 0.05)) * (
            1 - _filtered_lines(zw, fzw, 1.2, 0.05)
        )
        joints = 1 - slab_area
        fw = np.maximum(fxw, fzw)
        slab = _filtered_cells(
            *_cell_neighbour(xw, fxw, 1.2), *_cell_neighbour(zw, fzw, 1.2), salt + 23
        )
        tone = 0.60 + 0.14 * (slab - 0.5) * _fade(fw * (1 / 1.2))
        tone += 0.10 * _fbm(xw, zw, fw, 1.0, 3, salt + 29)
        grey[w] = tone * (1 - joints) + 0.40 * joints
    return grey, np.where(road, ROAD, SIDEWALK).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class _Textures:
    """Planar float32 copies of the layout's appearance parameters, for per-pixel gathers."""

    material: np.ndarray  # [M] uint8
    color: np.ndarray  # [3,M]
    color2: np.ndarray  # [3,M]
    period: np.ndarray  # [2,M]
    size: np.ndarray  # [2,M]
    phase: np.ndarray  # [2,M]
    salt: np.ndarray  # [M] int64
    roof: np.ndarray  # [3,M] colour of horizontal faces
    roof_material: np.ndarray  # [M] uint8

    @classmethod
    def of(cls, lay: Layout) -> _Textures:
        f32 = lambda a: np.ascontiguousarray(a.T, np.float32)  # noqa: E731
        cabin = lay.material == CAR_GLASS
        roof = np.where(cabin[:, None], lay.color2, lay.color)
        roof_material = np.where(cabin, CAR_PAINT, lay.material).astype(np.uint8)
        return cls(
            lay.material.astype(np.uint8),
            f32(lay.color),
            f32(lay.color2),
            f32(lay.period),
            f32(lay.size),
            f32(lay.phase),
            lay.salt,
            f32(roof),
            roof_material,
        )


def _box_albedo(tex: _Textures, k, s, h, fw_s, fw_h):
    """Albedo [3,n] of vertical box faces: boxes ``k`` [n] at face coords ``(s, h)`` [n]
    (along the face, height above ground) with footprints ``fw_s``, ``fw_h`` [n]."""
    mat = tex.material[k]
    out = tex.color[:, k]  # fancy indexing: a fresh [3,n] array

    sel = np.flatnonzero(mat == BRICK)
    if sel.size:
        b = k[sel]
        ps, ph = tex.period[0, b], tex.period[1, b]
        hh, fs, fh = h[sel], fw_s[sel], fw_h[sel]
        row = np.floor(hh / ph)
        ss = s[sel] - tex.phase[0, b] + 0.5 * ps * (row % 2)  # staggered courses
        head_joints = _filtered_lines(ss, fs, ps, tex.size[0, b])
        bed_joints = _filtered_lines(hh, fh, ph, tex.size[1, b])
        mortar = 1 - (1 - head_joints) * (1 - bed_joints)
        # Per-brick tone, box-filtered across brick edges (the neighbour course is offset by
        # half a brick, so its column is looked up at the same s in its own stagger).
        ci, cj, cw = _cell_neighbour(ss, fs, ps)
        ri, rj, rw = _cell_neighbour(hh, fh, ph)
        col_nb_row = np.floor((s[sel] - tex.phase[0, b] + 0.5 * ps * (rj % 2)) / ps)
        col_nb_row = col_nb_row.astype(np.int64)
        own = (1 - cw) * _lattice01(ci, ri, tex.salt[b]) + cw * _lattice01(cj, ri, tex.salt[b])
        cells = (1 - rw) * own + rw * _lattice01(col_nb_row, rj, tex.salt[b])
        fade = _fade(np.maximum(fs / ps, fh / ph))
        tone = 1 + 0.45 * (cells - 0.5) * fade
        tone += 0.25 * _fbm(s[sel], hh, np.maximum(fs, fh), 0.8, 2, tex.salt[b] + 1)
        out[:, sel] = out[:, sel] * (tone * (1 - mortar)) + tex.color2[:, b] * mortar

    sel = np.flatnonzero(mat == WINDOWS)
    if sel.size:
        b = k[sel]
        ps, ph = tex.period[0, b], tex.period[1, b]
        fs, fh = fw_s[sel], fw_h[sel]
        ss, hh = s[sel] - tex.phase[0, b], h[sel] - tex.phase[1, b]
        glass = _filtered_lines(ss, fs, ps, tex.size[0, b])
        glass *= _filtered_lines(hh, fh, ph, tex.size[1, b]) * (hh > 0)
        cell = (
            _filtered_cells(*_cell_neighbour(ss, fs, ps), *_cell_neighbour(hh, fh, ph), tex.salt[b])
            - 0.5
        )
        glass_col = tex.color2[:, b] * (1 + 0.8 * cell * _fade(np.maximum(fs / ps, fh / ph)))
        grain = _fbm(s[sel], hh, np.maximum(fs, fh), 0.6, 2, tex.salt[b] + 1)
        wall = out[:, sel] * (1 + 0.12 * grain)
        out[:, sel] = wall + (glass_col - wall) * glass

    sel = np.flatnonzero(mat == SIDING)
    if sel.size:
        b = k[sel]
        ph = tex.period[1, b]
        hh, fs, fh = h[sel], fw_s[sel], fw_h[sel]
        groove = _filtered_lines(hh, fh, ph, tex.size[1, b])
        bi, bj, bw = _cell_neighbour(hh, fh, ph)
        board = (1 - bw) * _lattice01(bi, 0, tex.salt[b]) + bw * _lattice01(bj, 0, tex.salt[b])
        board -= 0.5
        tone = 1 + 0.3 * board * _fade(fh / ph)
        tone += 0.2 * _fbm(s[sel], hh * 4, np.maximum(fs, 4 * fh), 0.7, 2, tex.salt[b] + 1)
        out[:, sel] = out[:, sel] * (tone * (1 - groove)) + tex.color2[:, b] * groove

    sel = np.flatnonzero(mat == FLAT_WALL)
    if sel.size:
        # Only a very slow vertical gradient: large, genuinely textureless areas.
        out[:, sel] *= 0.94 + 0.08 * np.clip(h[sel] / tex.period[1, k[sel]], 0.0, 1.0)
    return np.clip(out, 0.0, 1.0, out=out)
