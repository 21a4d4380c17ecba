"""A procedural street, rendered by analytic ray casting: the built-in default dataset.

Why it exists: self-supervised depth needs a driving video with a stereo partner, and the
feature-metric loss of FeatDepth targets one weakness of the photometric loss, large textureless
regions. This module makes such data on any machine, deterministically, with exact ground truth
(depth, egomotion, stereo transform, and a per-pixel textureless mask), so that every part of the
training and evaluation code can be tested without downloading KITTI.

The world (all coordinates in metres, camera convention: x right, y down, z forward):
- a flat ground plane at ``y = CAMERA_HEIGHT_M`` (the camera rides at ``y = 0``): an asphalt road
  with lane markings for ``|x| < ROAD_HALF_WIDTH_M`` and paved sidewalks beyond;
- building facades on both sides, one axis-aligned box per segment along z, each with its own
  lateral offset, height, depth, colour and material (bricks, windows, siding or a flat wall);
- parked cars (body, cabin and a dark wheel band, three boxes) and poles, also axis-aligned boxes;
- a sky (a smooth gradient that depends only on the ray direction) and a distance haze that
  reaches the sky colour at ``far_depth``; every ray whose first hit lies beyond ``far_depth``
  (or that hits nothing) gets depth ``far_depth``, so depth is finite everywhere.

Appearance is Lambertian and fixed to the world (textures are functions of the hit point), so two
views of the same point agree up to the slowly varying haze. Textures are box-filtered over the
pixel footprint (analytic pulse-train integrals; noise octaves fade out before they alias), so the
frames do not flicker as the camera moves.

``textureless`` mask (how it is defined): a pixel is textureless when its surface has a
textureless material (sky/far haze, flat wall, car paint, car glass, wheel band, pole) AND its
whole 3x3 neighbourhood sees the same face of the same primitive. The second condition removes
silhouettes and material boundaries, so inside the mask the image only changes through smooth
shading and haze (its local gradient is small; tests check that).

Depth ground truth is the camera-z of the first hit: rays are ``d = K^-1 [u, v, 1]`` (camera-z
component 1), so the ray parameter is the depth itself. Pixel centres are at integers.

Cameras: the left camera (KITTI's ``image_02``) follows a smooth trajectory moving forward about
1 m per frame with a gentle lateral sway (which gives a smooth yaw) and a small pitch oscillation;
the right camera (``image_03``) sits ``STEREO_BASELINE_M`` = 0.54 m to its right, so the nominal
training baseline 0.015 makes metric depth = 36 x predicted depth, as on KITTI.

API: ``SyntheticWorld(seed).render(frame, side, height, width)`` (one view with ground truth),
``SyntheticWorld.relative_pose``; ``SyntheticSource(split, num_samples, height, width, frame_ids,
seed, ...)``, the random-access source of the data contract (``__getitem__`` -> cheap record,
``load(record)`` -> sample dict); ``export_kitti_layout(out_dir, ...)`` writes drives as a KITTI
raw folder (images, calibration, OXTS, projected depth, split files). Rendering is numpy only,
about 13 ms of CPU time per 96x320 frame on a busy shared 2-core machine.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import os
import pathlib
import threading
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K

__all__ = [
    "CAMERA_HEIGHT_M",
    "STEREO_BASELINE_M",
    "FAR_DEPTH_M",
    "MATERIAL_NAMES",
    "TEXTURELESS_MATERIALS",
    "SyntheticWorld",
    "SyntheticSource",
    "world_seed",
    "export_kitti_layout",
]

CAMERA_HEIGHT_M = 1.65
STEREO_BASELINE_M = 0.54
FAR_DEPTH_M = 80.0
ROAD_HALF_WIDTH_M = 6.0
# Nothing in the layout comes closer to a camera than this (cars start 3.2 m to the side).
_NEAR_M = 0.05
# Textures are box-filtered over this many pixel footprints: slightly softer than one pixel, so
# that resampling a textured surface from another viewpoint (bilinear warping) stays accurate.
_FILTER_SCALE = 1.6
# Boxes whose screen rectangle has at least this many pixels are ray-cast one at a time.
_LOOP_MIN_AREA = 1500

# Material ids (``render(...)["material"]``).
SKY, ROAD, SIDEWALK, BRICK, WINDOWS, SIDING, FLAT_WALL, CAR_PAINT, CAR_GLASS, TYRE, POLE = range(11)
MATERIAL_NAMES = (
    "sky",
    "road",
    "sidewalk",
    "brick",
    "windows",
    "siding",
    "flat_wall",
    "car_paint",
    "car_glass",
    "tyre",
    "pole",
)
TEXTURELESS_MATERIALS = (SKY, FLAT_WALL, CAR_PAINT, CAR_GLASS, TYRE, POLE)
_TEXTURELESS_LUT = np.isin(np.arange(len(MATERIAL_NAMES)), TEXTURELESS_MATERIALS)

# World seeds: the split picks a disjoint range (train and test never share a world).
_SPLIT_OFFSETS = {"train": 0, "test": 500_000}
_WORLDS_PER_SPLIT = 500_000

# Lighting (y down, so a negative y component points up towards the sun).
_SUN = np.array([0.45, -0.8, -0.4]) / np.linalg.norm([0.45, -0.8, -0.4])
_AMBIENT, _DIFFUSE = 0.55, 0.5
_SKY_HORIZON = np.array([0.80, 0.84, 0.88])
_SKY_ZENITH = np.array([0.42, 0.60, 0.86])
_GROUND_TINT = (1.0, 0.99, 0.97)


# --------------------------------------------------------------------------------------------
# small numeric helpers (procedural textures)
# --------------------------------------------------------------------------------------------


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


def _hash_salt(*parts: int) -> int:
    """One non-negative integer salt (< 2^48) from several (world seed, stream, rank ...)."""
    h = 1469598103934665603
    for p in parts:
        h = ((h ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h >> 16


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


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# Corners of a unit box by bit (bit 0: x, bit 1: y, bit 2: z) and the 12 edges between them.
_CORNER_BITS = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], bool)  # [8,3]
_EDGES = np.array([(i, i | (1 << a)) for a in range(3) for i in range(8) if not (i >> a) & 1])


# --------------------------------------------------------------------------------------------
# the world: layout + trajectory + renderer
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Layout:
    """Axis-aligned boxes of one world (M boxes), world coordinates in metres.

    ``lo``/``hi`` [M,3] corners; ``material`` [M] ids; ``color``/``color2`` [M,3] primary and
    secondary albedo (mortar, glass, grooves, a cabin's painted roof); ``period``/``size``/
    ``phase`` [M,2] pattern parameters along the facade (s) and up (h); ``salt`` [M] texture
    salts.
    """

    lo: np.ndarray
    hi: np.ndarray
    material: np.ndarray
    color: np.ndarray
    color2: np.ndarray
    period: np.ndarray
    size: np.ndarray
    phase: np.ndarray
    salt: np.ndarray


_WALL_COLORS = np.array(
    [
        [0.86, 0.82, 0.74],
        [0.78, 0.76, 0.72],
        [0.92, 0.90, 0.86],
        [0.70, 0.72, 0.76],
        [0.84, 0.72, 0.60],
        [0.66, 0.70, 0.62],
        [0.88, 0.80, 0.66],
        [0.60, 0.58, 0.56],
    ]
)
_BRICK_COLORS = np.array(
    [[0.62, 0.30, 0.22], [0.55, 0.34, 0.26], [0.70, 0.42, 0.30], [0.48, 0.28, 0.22]]
)
_SIDING_COLORS = np.array(
    [[0.55, 0.62, 0.70], [0.62, 0.70, 0.58], [0.85, 0.80, 0.66], [0.75, 0.55, 0.50]]
)
_CAR_COLORS = np.array(
    [
        [0.90, 0.90, 0.90],
        [0.65, 0.67, 0.70],
        [0.12, 0.12, 0.14],
        [0.70, 0.10, 0.10],
        [0.12, 0.25, 0.60],
        [0.20, 0.40, 0.30],
        [0.85, 0.75, 0.25],
        [0.45, 0.30, 0.20],
    ]
)


def _build_layout(seed: int, z_start: float, z_end: float) -> Layout:
    """The boxes of one world between ``z_start`` and ``z_end`` (deterministic in ``seed``)."""
    rows: list[dict[str, Any]] = []
    stream_key: list[int] = []  # [side, kind, rank] of the stream currently adding boxes

    def add(lo, hi, material, color, color2=(0, 0, 0), period=(1, 1), size=(0, 0), phase=(0, 0)):
        # The texture salt depends on the stream and the box's rank in it, not on the global
        # index (which shifts when an earlier stream gets longer).
        rank = stream_key[2]
        stream_key[2] += 1
        rows.append(
            dict(
                lo=lo,
                hi=hi,
                material=material,
                color=color,
                color2=color2,
                period=period,
                size=size,
                phase=phase,
                salt=_hash_salt(seed, stream_key[0], stream_key[1], rank),
            )
        )

    g = CAMERA_HEIGHT_M
    for side_code, side in enumerate((-1.0, 1.0)):
        # One random stream per side and object kind, so a longer drive only appends boxes and
        # the same seed gives the same street whatever the number of frames.
        def stream(kind):
            stream_key[:] = [side_code, kind, 0]  # side, kind, boxes added so far
            return np.random.default_rng(np.random.SeedSequence([seed, 0x5EED, side_code, kind]))

        rng = stream(0)
        # Facades: consecutive segments with occasional gaps (side streets, parking lots).
        z = z_start
        while z < z_end:
            if rng.random() < 0.12:
                z += rng.uniform(4.0, 10.0)
                continue
            length = rng.uniform(8.0, 24.0)
            offset = rng.uniform(7.2, 13.0)
            depth = rng.uniform(8.0, 14.0)
            height = rng.uniform(5.0, 18.0)
            x_in, x_out = side * offset, side * (offset + depth)
            lo = (min(x_in, x_out), g - height, z)
            hi = (max(x_in, x_out), g, z + length)
            material = rng.choice([BRICK, WINDOWS, SIDING, FLAT_WALL], p=[0.2, 0.22, 0.13, 0.45])
            if material == BRICK:
                color = _BRICK_COLORS[rng.integers(len(_BRICK_COLORS))] * rng.uniform(0.9, 1.1)
                add(
                    lo,
                    hi,
                    material,
                    color,
                    color2=(0.78, 0.76, 0.72),
                    period=(rng.uniform(0.5, 0.7), rng.uniform(0.25, 0.32)),
                    size=(0.05, 0.05),
                    phase=(rng.uniform(0, 1), 0.0),
                )
            elif material == WINDOWS:
                color = _WALL_COLORS[rng.integers(len(_WALL_COLORS))] * rng.uniform(0.9, 1.05)
                glass = np.array([0.16, 0.20, 0.26]) * rng.uniform(0.8, 1.3)
                period = (rng.uniform(2.4, 3.6), rng.uniform(3.0, 3.6))
                add(
                    lo,
                    hi,
                    material,
                    color,
                    color2=glass,
                    period=period,
                    size=(period[0] * rng.uniform(0.35, 0.6), period[1] * rng.uniform(0.4, 0.6)),
                    phase=(rng.uniform(0, period[0]), rng.uniform(0.6, 1.2)),
                )
            elif material == SIDING:
                color = _SIDING_COLORS[rng.integers(len(_SIDING_COLORS))] * rng.uniform(0.9, 1.1)
                add(
                    lo,
                    hi,
                    material,
                    color,
                    color2=color * 0.6,
                    period=(1.0, rng.uniform(0.22, 0.35)),
                    size=(0.0, 0.05),
                )
            else:
                color = _WALL_COLORS[rng.integers(len(_WALL_COLORS))] * rng.uniform(0.85, 1.05)
                add(lo, hi, material, color, period=(1.0, height))
            z += length

        # Parked cars along the road edge, three boxes each.
        rng = stream(1)
        z = z_start + rng.uniform(0.0, 8.0)
        while z < z_end:
            if rng.random() < 0.55:
                length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
                xc = side * rng.uniform(4.2, 4.7)
                top = rng.uniform(0.95, 1.1)
                paint = _CAR_COLORS[rng.integers(len(_CAR_COLORS))]
                glass = np.array([0.10, 0.12, 0.15]) * rng.uniform(0.8, 1.4)
                x0, x1 = xc - width / 2, xc + width / 2
                add((x0, g - top, z), (x1, g - 0.3, z + length), CAR_PAINT, paint)
                add(
                    (x0 + 0.1, g - 0.3, z + 0.4),
                    (x1 - 0.1, g, z + length - 0.4),
                    TYRE,
                    (0.05, 0.05, 0.06),
                )
                c0 = z + length * rng.uniform(0.25, 0.35)
                cabin_top = g - top - rng.uniform(0.4, 0.5)
                add(
                    (x0 + 0.12, cabin_top, c0),
                    (x1 - 0.12, g - top, c0 + length * 0.45),
                    CAR_GLASS,
                    glass,
                    color2=paint,
                )  # color2: the painted roof
                z += length + rng.uniform(1.0, 3.0)
            else:
                z += rng.uniform(4.0, 12.0)

        # Poles (street lights, signs) on the sidewalk.
        rng = stream(2)
        z = z_start + rng.uniform(0.0, 10.0)
        while z < z_end:
            xc = side * rng.uniform(6.4, 6.8)
            h = rng.uniform(3.5, 7.0)
            grey = rng.uniform(0.35, 0.6)
            add((xc - 0.09, g - h, z), (xc + 0.09, g, z + 0.18), POLE, (grey, grey, grey * 1.05))
            z += rng.uniform(12.0, 30.0)

    def stack(key, dtype=np.float64):
        return np.asarray([r[key] for r in rows], dtype)

    salts = np.array([r["salt"] for r in rows], np.int64)
    return Layout(
        lo=stack("lo"),
        hi=stack("hi"),
        material=stack("material", np.int64),
        color=np.clip(stack("color"), 0.0, 1.0),
        color2=np.clip(stack("color2"), 0.0, 1.0),
        period=stack("period"),
        size=stack("size"),
        phase=stack("phase"),
        salt=salts,
    )


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Smooth camera path: ``z = speed n``, lateral sway ``x = A sin(2 pi z / L + phi)``, heading
    (yaw) tangent to the sway, and a small pitch oscillation (suspension / road undulation)."""

    speed: float
    sway_amp: float
    sway_len: float
    sway_phase: float
    pitch_amp: float
    pitch_period: float
    pitch_phase: float

    def camera_to_world(self, frame: float) -> np.ndarray:
        """Left-camera pose ``[4,4]`` float64 at ``frame`` (camera points -> world points)."""
        z = self.speed * frame
        k = 2 * math.pi / self.sway_len
        x = self.sway_amp * math.sin(k * z + self.sway_phase)
        yaw = math.atan(self.sway_amp * k * math.cos(k * z + self.sway_phase))
        pitch = self.pitch_amp * math.sin(
            2 * math.pi * frame / self.pitch_period + self.pitch_phase
        )
        T = np.eye(4)
        T[:3, :3] = _rot_y(yaw) @ _rot_x(pitch)
        T[:3, 3] = (x, 0.0, z)
        return T


def _sample_trajectory(seed: int) -> Trajectory:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7A1]))
    return Trajectory(
        speed=float(rng.uniform(0.9, 1.1)),
        sway_amp=float(rng.uniform(0.1, 0.4)),
        sway_len=float(rng.uniform(45.0, 90.0)),
        sway_phase=float(rng.uniform(0, 2 * math.pi)),
        pitch_amp=float(np.deg2rad(rng.uniform(0.3, 1.0))),
        pitch_period=float(rng.uniform(8.0, 20.0)),
        pitch_phase=float(rng.uniform(0, 2 * math.pi)),
    )


@functools.lru_cache(maxsize=8)
def _pixel_rays(height: int, width: int, k_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Camera rays ``K^-1 [u, v, 1]`` as planar float32 ``(x [H,W], y [H,W])`` (camera-z = 1).

    Pixel centres at integers; ``K`` is upper triangular (a pinhole, skew allowed).
    """
    K_inv = np.linalg.inv(np.frombuffer(k_bytes, np.float64).reshape(3, 3))
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (K_inv[0, 0] * u + K_inv[0, 1] * v + K_inv[0, 2]).astype(np.float32)
    y = (K_inv[1, 1] * v + K_inv[1, 2]).astype(np.float32)
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


# For a face whose normal is along axis a: the in-plane axes (s = along the facade or x, h = up
# or z) used for texture coordinates.
_S_AXIS = np.array([2, 0, 0])
_H_AXIS = np.array([1, 2, 1])


class SyntheticWorld:
    """One procedural street (layout and trajectory from ``seed``) and its renderer.

    Args:
      seed: integer; the same seed always gives the same world, trajectory and pixels, whatever
        ``num_frames`` (a longer drive only extends the street).
      num_frames: length of the drive; frames ``0 .. num_frames-1`` can be rendered.
      far_depth: depth of the sky / far plane in metres (also the haze distance).
      k_norm: normalised intrinsics [3,3] (default KITTI's); scaled to each render resolution.
    """

    def __init__(
        self,
        seed: int,
        num_frames: int = 200,
        far_depth: float = FAR_DEPTH_M,
        k_norm: np.ndarray | None = None,
    ):
        if num_frames < 1:
            raise ValueError(f"SyntheticWorld: num_frames must be >= 1, got {num_frames}.")
        if not far_depth > 1.0:
            raise ValueError(f"SyntheticWorld: far_depth must exceed 1 m, got {far_depth}.")
        self.seed = int(seed)
        self.num_frames = int(num_frames)
        self.far_depth = float(far_depth)
        self.k_norm = np.asarray(KITTI_NORMALIZED_K if k_norm is None else k_norm, np.float64)
        if self.k_norm.shape != (3, 3):
            raise ValueError(
                f"SyntheticWorld: k_norm must be [3,3], got shape {self.k_norm.shape}."
            )
        self.trajectory = _sample_trajectory(self.seed)
        z_end = self.trajectory.speed * (self.num_frames + 5) + self.far_depth + 40.0
        self.layout = _build_layout(self.seed, -40.0, z_end)
        self._texture_salt = _hash_salt(self.seed, 0xA5F)
        self._tex = _Textures.of(self.layout)

    # ---------------------------------------------------------------- cameras
    def intrinsics(self, height: int, width: int) -> np.ndarray:
        """Pixel intrinsics [3,3] float64 at ``height x width`` (row 0 * W, row 1 * H)."""
        return self.k_norm * np.array([[width], [height], [1.0]])

    def camera_to_world(self, frame: int, side: str = "l") -> np.ndarray:
        """Pose [4,4] float64 of camera ``side`` ('l' = image_02, 'r' = image_03) at ``frame``."""
        self._check_frame(frame)
        T = self.trajectory.camera_to_world(frame)
        if side == "r":
            T = T @ _translation(STEREO_BASELINE_M, 0.0, 0.0)
        elif side != "l":
            raise ValueError(f"SyntheticWorld: side must be 'l' or 'r', got {side!r}.")
        return T

    def relative_pose(self, target: tuple[int, str], source: tuple[int, str]) -> np.ndarray:
        """Target -> source transform [4,4] float64 (target-camera points into the source camera).

        ``target``/``source`` are ``(frame, side)``; e.g. ``((n, 'l'), (n, 'r'))`` is the stereo
        transform, a pure x-translation with ``T[0,3] = -0.54``.
        """
        return np.linalg.inv(self.camera_to_world(*source)) @ self.camera_to_world(*target)

    def _check_frame(self, frame: int) -> None:
        if int(frame) != frame or not 0 <= frame < self.num_frames:
            raise ValueError(
                f"SyntheticWorld(seed={self.seed}): frame {frame} outside the drive "
                f"0..{self.num_frames - 1}; build the world with a larger num_frames."
            )

    # ---------------------------------------------------------------- rendering
    def render(
        self, frame: int, side: str = "l", height: int = 96, width: int = 320
    ) -> dict[str, np.ndarray]:
        """Ray-cast one view of camera ``side`` at ``frame``.

        Returns a dict: ``image`` float32 [H,W,3] in [0,1], ``depth`` float32 [H,W] camera-z in
        ``(0, far_depth]``, ``textureless`` bool [H,W], ``material`` uint8 [H,W] (ids of
        ``MATERIAL_NAMES``), ``surface`` int32 [H,W] (0 sky/far, 1 ground, 2 + k box k of
        ``layout``).
        """
        if height < 2 or width < 2:
            raise ValueError(
                f"SyntheticWorld.render: image must be at least 2x2, got {height}x{width}."
            )
        pose = self.camera_to_world(frame, side)
        R, origin = pose[:3, :3], pose[:3, 3]
        K = self.intrinsics(height, width)
        cx, cy = _pixel_rays(int(height), int(width), K.tobytes())
        # World ray directions, planar [H,W] each; camera-z of every ray is 1, so the ray
        # parameter of a hit is its depth.
        d = tuple(float(R[j, 0]) * cx + float(R[j, 1]) * cy + float(R[j, 2]) for j in range(3))

        t, surface, axis = self._cast(d, origin, R, K, height, width)
        far = t >= self.far_depth
        surface[far] = 0
        axis[far] = 1  # one key for all of the sky (the textureless test compares face keys)
        depth = np.minimum(t, self.far_depth)
        image, material = self._shade(d, origin, R, K, depth, surface, axis)
        return dict(
            image=image,
            depth=depth.astype(np.float32),
            textureless=_textureless_mask(surface, axis, material),
            material=material,
            surface=surface,
        )

    def _cast(self, d, origin, R, K, height, width):
        """First hits: depth ``t`` [H,W] float32 (inf for none), surface id int32 and hit-face
        axis int8 [H,W] (0: x-facing, 1: horizontal, 2: z-facing)."""
        dy = d[1]
        # Ground plane y = camera height (world y is down; the camera rides at y = 0).
        down = dy > 1e-9
        t = np.full((height, width), np.inf, np.float32)
        np.divide(np.float32(CAMERA_HEIGHT_M - origin[1]), dy, out=t, where=down)
        surface = down.astype(np.int32)
        axis = np.ones((height, width), np.int8)

        # Boxes: only those whose projection can reach the image, each slab-tested inside its
        # screen rectangle, so the cost stays near a few passes over the image, not pixels x
        # boxes. Large rectangles are tested one by one on 2-D slices; the many small ones
        # (far facades, cars, poles) all at once as (pixel, box) pairs, which saves the Python
        # overhead of a loop step per box.
        inv = [1.0 / np.where(np.abs(c) < 1e-12, np.float32(1e-12), c) for c in d]
        lay = self.layout
        zc = origin[2]
        reach = (lay.hi[:, 2] > zc - 30.0) & (lay.lo[:, 2] < zc + self.far_depth + 30.0)
        cand = np.flatnonzero(reach)
        v0, v1, u0, u1 = _screen_rects(lay.lo[cand], lay.hi[cand], R, origin, K, height, width)
        rows, cols = np.maximum(v1 - v0, 0), np.maximum(u1 - u0, 0)
        area = rows * cols
        lo = (lay.lo[cand] - origin).astype(np.float32)  # box corners relative to the camera
        hi = (lay.hi[cand] - origin).astype(np.float32)
        for j in np.flatnonzero(area >= _LOOP_MIN_AREA).tolist():
            sl = (slice(v0[j], v1[j]), slice(u0[j], u1[j]))
            near3, t_near, t_far = [], None, None
            for a in range(3):
                ia = inv[a][sl]
                ta, tb = lo[j, a] * ia, hi[j, a] * ia
                n_a = np.minimum(ta, tb)
                f_a = np.maximum(ta, tb, out=tb)
                near3.append(n_a)
                t_near = n_a if t_near is None else np.maximum(t_near, n_a)
                t_far = f_a if t_far is None else np.minimum(t_far, f_a, out=t_far)
            cur = t[sl]
            hit = (t_near <= t_far) & (t_near > _NEAR_M) & (t_near < cur)
            if not hit.any():
                continue
            cur[hit] = t_near[hit]
            surface[sl][hit] = cand[j] + 2
            face = np.where(t_near == near3[0], 0, np.where(t_near == near3[1], 1, 2))
            face = face.astype(np.int8)
            axis[sl][hit] = face[hit]

        small = np.flatnonzero((area > 0) & (area < _LOOP_MIN_AREA))
        if small.size:
            # All pixels of all small rectangles: pair p belongs to box j = box[p].
            counts = area[small]
            box = np.repeat(small, counts)
            local = np.arange(box.size) - np.repeat(np.cumsum(counts) - counts, counts)
            width_of = cols[box]
            pix = (v0[box] + local // width_of) * width + u0[box] + local % width_of
            t_near = np.full(box.size, -np.inf, np.float32)
            t_far = np.full(box.size, np.inf, np.float32)
            face = np.zeros(box.size, np.int8)
            for a in range(3):
                ia = inv[a].ravel()[pix]
                ta, tb = lo[box, a] * ia, hi[box, a] * ia
                n_a = np.minimum(ta, tb)
                face[n_a > t_near] = a
                np.maximum(t_near, n_a, out=t_near)
                np.minimum(t_far, np.maximum(ta, tb), out=t_far)
            t_flat = t.ravel()
            ok = np.flatnonzero((t_near <= t_far) & (t_near > _NEAR_M) & (t_near < t_flat[pix]))
            if ok.size:
                pix, t_near, box, face = pix[ok], t_near[ok], box[ok], face[ok]
                np.minimum.at(t_flat, pix, t_near)  # nearest pair per pixel
                win = t_near == t_flat[pix]
                surface.ravel()[pix[win]] = cand[box[win]] + 2
                axis.ravel()[pix[win]] = face[win]
        return t, surface, axis

    def _shade(self, d, origin, R, K, depth, surface, axis):
        """Colours float32 [H,W,3] and material ids uint8 [H,W] of the hits found by ``_cast``.

        Works per face orientation (x-facing, horizontal, z-facing), so that the texture axes
        and the footprint formula are fixed inside a group; colours are planar [3, H*W].
        """
        H, W = depth.shape
        dx, dy, dz = (c.ravel() for c in d)
        t_all, surf, ax_all = depth.ravel(), surface.ravel(), axis.ravel()
        # Sky: a gradient of the ray elevation only (a point at infinity looks the same from
        # every camera position); it is also the haze colour of each pixel.
        w_sky = np.clip(-2.5 * dy / np.sqrt(dx * dx + dy * dy + dz * dz), 0.0, 1.0)
        w_sky *= 2.0 - w_sky  # brightens quickly above the horizon, then saturates
        albedo = np.zeros((3, H * W), np.float32)
        shade = np.zeros(H * W, np.float32)
        material = np.full(H * W, SKY, np.uint8)
        fx, fy = float(K[0, 0]), float(K[1, 1])
        for a in range(3):
            idx = np.flatnonzero((surf > 0) & (ax_all == a))
            if idx.size == 0:
                continue
            t = t_all[idx]
            dj = [c[idx] for c in (dx, dy, dz)]
            P = [float(origin[j]) + t * dj[j] for j in range(3)]
            d_a = dj[a]
            d_a = np.where(np.abs(d_a) < 1e-4, np.copysign(np.float32(1e-4), d_a), d_a)
            q_u, q_v = float(R[a, 0]) / fx, float(R[a, 1]) / fy
            inv_da = 1.0 / d_a

            # Pixel footprint on the face (how far the hit point moves per pixel step):
            # dP/du = t (r_u - d (n.r_u)/(n.d)), r_u = R[:,0]/fx; for a face normal to axis a
            # the normal's sign cancels, (n.r_u)/(n.d) = r_u[a]/d_a. Box-filter width along j:
            def footprint(j):
                ratio = dj[j] * inv_da
                along_u = np.abs(float(R[j, 0]) / fx - ratio * q_u)
                along_v = np.abs(float(R[j, 1]) / fy - ratio * q_v)
                return (_FILTER_SCALE * t) * (along_u + along_v)

            s_ax, h_ax = int(_S_AXIS[a]), int(_H_AXIS[a])
            fw_s, fw_h = footprint(s_ax), footprint(h_ax)
            s = P[s_ax]
            h = P[2] if a == 1 else CAMERA_HEIGHT_M - P[1]

            # Lambertian sun + ambient; the visible face's normal is -sign(d_a) along axis a.
            sh = _AMBIENT + _DIFFUSE * np.maximum(-np.sign(d_a) * _SUN[a], 0.0).astype(np.float32)
            if a != 1:  # soft darkening of walls near the ground (smooth ambient occlusion)
                sh = sh * (1.0 - 0.18 * np.exp(np.maximum(h, 0.0) * (-1.0 / 1.5)))
            shade[idx] = sh

            sid = surf[idx]
            boxes = np.flatnonzero(sid > 1)
            if a == 1:
                ground = np.flatnonzero(sid == 1)
                if ground.size:
                    grey, mat = _ground_albedo(
                        s[ground], h[ground], fw_s[ground], fw_h[ground], self._texture_salt
                    )
                    g = idx[ground]
                    for c in range(3):
                        albedo[c, g] = grey * _GROUND_TINT[c]
                    material[g] = mat
                if boxes.size:  # roofs and car tops: plain colour (a cabin's roof is painted)
                    k = sid[boxes] - 2
                    for c in range(3):
                        albedo[c, idx[boxes]] = self._tex.roof[c, k]
                    material[idx[boxes]] = self._tex.roof_material[k]
            elif boxes.size:
                k = sid[boxes] - 2
                rgb = _box_albedo(self._tex, k, s[boxes], h[boxes], fw_s[boxes], fw_h[boxes])
                for c in range(3):
                    albedo[c, idx[boxes]] = rgb[c]
                material[idx[boxes]] = self._tex.material[k]

        haze = np.minimum(t_all * np.float32(1.0 / self.far_depth), 1.0)
        haze *= haze
        lit = shade * (1.0 - haze)
        image = np.empty((H * W, 3), np.float32)
        for c in range(3):
            sky = np.float32(_SKY_HORIZON[c]) + np.float32(_SKY_ZENITH[c] - _SKY_HORIZON[c]) * w_sky
            image[:, c] = albedo[c] * lit + sky * haze
        return np.clip(image, 0.0, 1.0, out=image).reshape(H, W, 3), material.reshape(H, W)


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _screen_rects(lo, hi, R, origin, K, height, width):
    """Pixel rectangles ``(v0, v1, u0, u1)`` ([M] ints, half-open) bounding each box's image.

    The box is clipped to ``z_cam >= near`` first (corners in front plus edge crossings), so boxes
    that pass beside or behind the camera still get an exact bound. Empty rectangles mean
    "not visible".
    """
    near = _NEAR_M
    corners = np.where(_CORNER_BITS[None], hi[:, None], lo[:, None])  # [M,8,3]
    cam = (corners - origin) @ R  # world -> camera: R^T (X - c), as row vectors
    z = cam[..., 2]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # [M,12,3]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - near) * (zb - near) < 0
    frac = np.where(crosses, (near - za) / np.where(crosses, zb - za, 1.0), 0.0)
    cross_pts = a + frac[..., None] * (b - a)
    pts = np.concatenate([cam, cross_pts], 1)  # [M,20,3]
    ok = np.concatenate([z >= near, crosses], 1)
    pz = np.where(ok, pts[..., 2], 1.0)
    u = K[0, 0] * pts[..., 0] / pz + K[0, 1] * pts[..., 1] / pz + K[0, 2]
    v = K[1, 1] * pts[..., 1] / pz + K[1, 2]
    big = 1e6
    u_min = np.clip(np.where(ok, u, big).min(1), -big, big)
    u_max = np.clip(np.where(ok, u, -big).max(1), -big, big)
    v_min = np.clip(np.where(ok, v, big).min(1), -big, big)
    v_max = np.clip(np.where(ok, v, -big).max(1), -big, big)
    # Pixel centres at integers: covered columns are ceil(u_min)..floor(u_max); one pixel margin.
    u0 = np.clip(np.ceil(u_min) - 1, 0, width).astype(int)
    u1 = np.clip(np.floor(u_max) + 2, 0, width).astype(int)
    v0 = np.clip(np.ceil(v_min) - 1, 0, height).astype(int)
    v1 = np.clip(np.floor(v_max) + 2, 0, height).astype(int)
    u1[~ok.any(1)] = 0
    return v0, v1, u0, u1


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


def _textureless_mask(surface, axis, material):
    """Material is textureless AND the 3x3 neighbourhood sees the same face of the same primitive.

    Args: surface int [H,W], axis int [H,W], material uint8 [H,W]. Returns bool [H,W].
    """
    key = surface * 4 + axis  # int32: one key per face of each primitive
    H, W = key.shape
    padded = np.pad(key, 1, mode="edge")
    same = _TEXTURELESS_LUT[material]
    for dv in range(3):
        for du in range(3):
            if dv != 1 or du != 1:
                same &= padded[dv : dv + H, du : du + W] == key
    return same


# --------------------------------------------------------------------------------------------
# random-access source (the data contract)
# --------------------------------------------------------------------------------------------


def world_seed(split: str, world_index: int, seed: int = 0) -> int:
    """Seed of world ``world_index`` of ``split``: train and test use disjoint seed ranges."""
    if split not in _SPLIT_OFFSETS:
        raise ValueError(
            f"synthetic: split must be one of {sorted(_SPLIT_OFFSETS)}, got {split!r}."
        )
    if not 0 <= world_index < _WORLDS_PER_SPLIT:
        raise ValueError(
            f"synthetic: world_index {world_index} outside 0..{_WORLDS_PER_SPLIT - 1}."
        )
    return int(seed) * 1_000_000 + _SPLIT_OFFSETS[split] + int(world_index)


# 64: the main job's 40 training streets all stay built (5 ms each to build; a few KB each).
@functools.lru_cache(maxsize=64)
def _cached_world(seed: int, num_frames: int, far_depth: float, k_bytes: bytes) -> SyntheticWorld:
    k_norm = np.frombuffer(k_bytes, np.float64).reshape(3, 3)
    return SyntheticWorld(seed, num_frames, far_depth, k_norm)


#: Bytes of rendered views a ``SyntheticSource`` keeps by default (one view at 64x192: 98 KB; the
#: main job's 40 training streets x 202 views: 0.8 GB).
VIEW_CACHE_BYTES = 1 << 30


class _ViewCache:
    """Rendered views (uint8 image, depth, textureless mask) by (world seed, frame, side), least
    recently used dropped beyond ``max_bytes``; safe for the input pipeline's reader threads.

    Why: a sample renders its target, its temporal neighbours and the stereo view, so over an epoch
    of shuffled samples every left view is rendered three times (as target, previous and next
    frame). Kept once, it is rendered once: half the renders of the main job's training epoch.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._views: collections.OrderedDict = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            view = self._views.get(key)
            if view is not None:
                self._views.move_to_end(key)
            return view

    def put(self, key, view: tuple[np.ndarray, ...]) -> None:
        size = sum(a.nbytes for a in view)
        if size > self.max_bytes:
            return
        with self._lock:
            if key in self._views:
                return
            self._views[key] = view
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._views.popitem(last=False)
                self._bytes -= sum(a.nbytes for a in dropped)


class SyntheticSource:
    """Random-access source of synthetic samples (the source contract: docs/design.md §4.1).

    Sample ``i`` is frame ``margin + i % frames_per_world`` of world ``i // frames_per_world`` of
    the split, where ``margin`` = the largest temporal offset in ``frame_ids``.

    Args:
      split: "train" or "test" (disjoint world seeds).
      num_samples: length of the source.
      height, width: render resolution (intrinsics scale with it).
      frame_ids: target first (0), then temporal offsets (ints) and/or 's' (stereo partner).
      seed: dataset seed (shifts the worlds of both splits).
      frames_per_world: targets drawn from one world before moving to the next.
      right_fraction: share of samples (chosen deterministically from ``seed`` and the index)
        whose target is the right camera (``side_sign`` +1; then 's' is the left camera).
      far_depth: sky / far-plane depth in metres.
      view_cache_bytes: rendered views kept for the samples that need them again (a view is the
        target of one sample and a neighbour or stereo partner of others); 0 renders every time.
        Samples are the same either way.
    """

    def __init__(
        self,
        split: str = "train",
        num_samples: int = 1000,
        height: int = 96,
        width: int = 320,
        frame_ids: Sequence[int | str] = (0, -1, 1, "s"),
        seed: int = 0,
        frames_per_world: int = 100,
        right_fraction: float = 0.0,
        far_depth: float = FAR_DEPTH_M,
        view_cache_bytes: int = VIEW_CACHE_BYTES,
    ):
        world_seed(split, 0, seed)  # validates split
        frame_ids = tuple(frame_ids)
        if not frame_ids or frame_ids[0] != 0:
            raise ValueError(
                f"SyntheticSource: frame_ids must start with the target 0, got {frame_ids}."
            )
        for f in frame_ids[1:]:
            is_offset = isinstance(f, (int, np.integer)) and not isinstance(f, bool) and f != 0
            if not (f == "s" or is_offset):
                raise ValueError(
                    f"SyntheticSource: frame_ids entries after the first must be non-zero ints or "
                    f"'s', got {f!r} in {frame_ids}."
                )
        if num_samples < 1 or frames_per_world < 1:
            raise ValueError(
                f"SyntheticSource: num_samples ({num_samples}) and frames_per_world "
                f"({frames_per_world}) must be >= 1."
            )
        if not 0.0 <= right_fraction <= 1.0:
            raise ValueError(
                f"SyntheticSource: right_fraction must lie in [0, 1], got {right_fraction}."
            )
        self.split = split
        self.num_samples = int(num_samples)
        self.height, self.width = int(height), int(width)
        self.frame_ids = frame_ids
        self.seed = int(seed)
        self.frames_per_world = int(frames_per_world)
        self.right_fraction = float(right_fraction)
        self.far_depth = float(far_depth)
        self._margin = max([abs(f) for f in frame_ids if f != "s"] + [0])
        self._k_norm = KITTI_NORMALIZED_K.astype(np.float64)
        self._views = _ViewCache(view_cache_bytes)

    def __getstate__(self):
        # Worker processes of the input pipeline receive a pickled source: each starts its own cache.
        state = dict(self.__dict__)
        state["_views"] = self._views.max_bytes
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._views = _ViewCache(state["_views"])

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Cheap record of sample ``index``: world seed, frame, target side."""
        index = int(index)
        if index < 0:
            index += self.num_samples
        if not 0 <= index < self.num_samples:
            raise IndexError(f"SyntheticSource: index {index} outside 0..{self.num_samples - 1}.")
        w, f = divmod(index, self.frames_per_world)
        side = "l"
        if self.right_fraction > 0.0:
            key = [self.seed, _SPLIT_OFFSETS[self.split], index, 0x51DE]
            if np.random.default_rng(np.random.SeedSequence(key)).random() < self.right_fraction:
                side = "r"
        return dict(
            world_seed=world_seed(self.split, w, self.seed),
            frame=self._margin + f,
            side=side,
            index=index,
        )

    def world(self, record: dict[str, Any]) -> SyntheticWorld:
        """The (cached) world of a record."""
        return _cached_world(
            int(record["world_seed"]),
            self.frames_per_world + 2 * self._margin,
            self.far_depth,
            self._k_norm.tobytes(),
        )

    def load(self, record: dict[str, Any]) -> dict[str, np.ndarray]:
        """Render the sample of ``record`` (plain numpy, picklable).

        Returns: ``images`` uint8 [F,H,W,3] in ``frame_ids`` order (target first; 's' = the other
        camera at the same instant), ``K_norm`` float32 [3,3], ``side_sign`` float32 scalar (-1
        left target, +1 right), ``depth_gt`` float32 [H,W] metres of the target (camera z, in
        ``(0, far_depth]``; far_depth for sky), ``poses_gt`` float32 [F-1,4,4] target -> source
        transforms (for 's' the true 0.54 m stereo shift), ``textureless`` bool [H,W] of the
        target, ``index`` int64 scalar.
        """
        world = self.world(record)
        n, side = int(record["frame"]), record["side"]
        other = "r" if side == "l" else "l"
        views = [(n + f, side) if f != "s" else (n, other) for f in self.frame_ids]
        rendered = [self._view(world, int(record["world_seed"]), *view) for view in views]
        poses = [world.relative_pose(views[0], v) for v in views[1:]]
        _, depth, textureless = rendered[0]
        return dict(
            images=np.stack([image for image, _, _ in rendered]),
            K_norm=self._k_norm.astype(np.float32),
            side_sign=np.float32(-1.0 if side == "l" else 1.0),
            depth_gt=depth.copy(),  # the cache keeps its own
            poses_gt=np.asarray(poses, np.float32).reshape(len(views) - 1, 4, 4),
            textureless=textureless.copy(),
            index=np.int64(record["index"]),
        )

    def _view(
        self, world: SyntheticWorld, seed: int, frame: int, side: str
    ) -> tuple[np.ndarray, ...]:
        """(uint8 image [H,W,3], depth float32 [H,W], textureless bool [H,W]) of one view, rendered
        or from the cache."""
        key = (seed, frame, side)
        view = self._views.get(key)
        if view is None:
            r = world.render(frame, side, self.height, self.width)
            view = (_to_uint8(r["image"]), r["depth"], r["textureless"])
            self._views.put(key, view)
        return view


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# export in the KITTI raw layout
# --------------------------------------------------------------------------------------------


def _timestamp(date: str, frame: int) -> str:
    """A KITTI-style timestamp line at 10 Hz: ``yyyy-mm-dd hh:mm:ss.nnnnnnnnn``."""
    seconds, tenth = divmod(int(frame), 10)
    minutes, sec = divmod(seconds, 60)
    hours, minute = divmod(minutes, 60)
    day = date.replace("_", "-")
    return f"{day} {hours:02d}:{minute:02d}:{sec:02d}.{tenth * 100_000_000:09d}\n"


def _fmt(values) -> str:
    return " ".join(f"{float(v):e}" for v in np.ravel(values))


def _cam_to_cam_text(K: np.ndarray, height: int, width: int) -> str:
    """calib_cam_to_cam.txt text: cameras 00/02 at the origin, 01/03 0.54 m to their right,
    no distortion, identity rectification."""
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam in range(4):
        tx = -STEREO_BASELINE_M if cam in (1, 3) else 0.0
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = K[0, 0] * tx  # as in KITTI: P_rect = K [I | t], t = -camera centre
        lines += [
            f"S_{cam:02d}: {_fmt([width, height])}",
            f"K_{cam:02d}: {_fmt(K)}",
            f"D_{cam:02d}: {_fmt(np.zeros(5))}",
            f"R_{cam:02d}: {_fmt(np.eye(3))}",
            f"T_{cam:02d}: {_fmt([tx, 0.0, 0.0])}",
            f"S_rect_{cam:02d}: {_fmt([width, height])}",
            f"R_rect_{cam:02d}: {_fmt(np.eye(3))}",
            f"P_rect_{cam:02d}: {_fmt(P)}",
        ]
    return "\n".join(lines) + "\n"


# Velodyne axes (x forward, y left, z up) to camera axes (x right, y down, z forward), no offset:
# then a Velodyne point's forward coordinate equals its camera-z depth.
_VELO_TO_CAM_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

# OXTS packets: the IMU coincides with the Velodyne (identity calib_imu_to_velo), and the OXTS
# world is east-north-up with the drive heading east, i.e. the world axes are the Velodyne axes
# of an unrotated camera. Positions go through the KITTI devkit's Mercator projection (scale
# cos(lat0), lat0 = the first packet's latitude) around an arbitrary reference point.
_EARTH_RADIUS_M = 6378137.0
_OXTS_LAT0, _OXTS_LON0, _OXTS_ALT0 = 49.0, 8.4, 110.0
_OXTS_FIELDS = (
    "lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl wu "
    "pos_accuracy vel_accuracy navstat numsats posmode velmode orimode"
).split()


def _oxts_packets(world: SyntheticWorld) -> np.ndarray:
    """[N,30] OXTS packets of the left camera's drive (only the pose fields are simulated)."""
    T_imu_to_cam = np.eye(4)
    T_imu_to_cam[:3, :3] = _VELO_TO_CAM_R
    A = np.eye(4)  # our world (x right, y down, z forward) -> east-north-up
    A[:3, :3] = _VELO_TO_CAM_R.T
    poses = [A @ world.camera_to_world(f, "l") @ T_imu_to_cam for f in range(world.num_frames)]
    scale = math.cos(math.radians(_OXTS_LAT0))
    north0 = math.log(math.tan(math.radians(90.0 + _OXTS_LAT0) / 2))
    mercator0 = np.array(
        [
            scale * _EARTH_RADIUS_M * math.radians(_OXTS_LON0),
            scale * _EARTH_RADIUS_M * north0,
            _OXTS_ALT0,
        ]
    )
    packets = np.zeros((len(poses), len(_OXTS_FIELDS)))
    for i, T in enumerate(poses):
        # Positions relative to the first frame, so that the first packet sits at lat0 exactly.
        tx, ty, alt = T[:3, 3] - poses[0][:3, 3] + mercator0
        R = T[:3, :3]  # = Rz(yaw) Ry(pitch) Rx(roll)
        packets[i, :6] = (
            math.degrees(2.0 * math.atan(math.exp(ty / (scale * _EARTH_RADIUS_M)))) - 90.0,
            math.degrees(tx / (scale * _EARTH_RADIUS_M)),
            alt,
            math.atan2(R[2, 1], R[2, 2]),
            -math.asin(max(-1.0, min(1.0, R[2, 0]))),
            math.atan2(R[1, 0], R[0, 0]),
        )
    return packets


def _write_oxts(world: SyntheticWorld, drive_dir: pathlib.Path, date: str) -> None:
    """``oxts/data/*.txt`` (30 numbers a line), ``oxts/timestamps.txt``, ``oxts/dataformat.txt``."""
    data = drive_dir / "oxts" / "data"
    data.mkdir(parents=True, exist_ok=True)
    for f, packet in enumerate(_oxts_packets(world)):
        values = [f"{v:.15g}" for v in packet[:25]] + [str(int(v)) for v in packet[25:]]
        (data / f"{f:010d}.txt").write_text(" ".join(values) + "\n")
    (drive_dir / "oxts" / "timestamps.txt").write_text(
        "".join(_timestamp(date, f) for f in range(world.num_frames))
    )
    (drive_dir / "oxts" / "dataformat.txt").write_text(
        "synthetic OXTS packets: lat, lon (deg), alt (m), roll, pitch, yaw (rad) describe the "
        "simulated drive; all other fields are not simulated and written as 0\n"
        + "".join(f"{name}\n" for name in _OXTS_FIELDS)
    )


def export_kitti_layout(
    out_dir: str | os.PathLike,
    *,
    num_train_drives: int = 2,
    num_test_drives: int = 1,
    frames_per_drive: int = 20,
    height: int = 192,
    width: int = 640,
    seed: int = 0,
    date: str = "2000_01_01",
    far_depth: float = FAR_DEPTH_M,
) -> dict[str, Any]:
    """Write synthetic drives as a folder in the KITTI raw layout (readable like kitti_raw_tiny).

    Layout under ``out_dir``:
      ``<date>/calib_cam_to_cam.txt`` (K, P_rect_00..03, R_rect, S_rect ...; camera 03 is 0.54 m
      right of 02, so (P_rect_02[0,3] - P_rect_03[0,3]) / fx = 0.54), ``calib_velo_to_cam.txt``
      (an axis permutation, T = 0: a point's Velodyne x is its camera depth) and
      ``calib_imu_to_velo.txt`` (identity);
      ``<date>/<date>_drive_XXXX_sync/image_0{2,3}/data/0000000000.png`` (RGB) with
      ``timestamps.txt`` (10 Hz); ground-truth depth of both cameras as
      ``proj_depth/groundtruth/image_0{2,3}/*.png`` (uint16, depth * 256, 0 = invalid, as the
      KITTI depth benchmark) and ``proj_depth/velodyne/image_0{2,3}/*.npz`` (key
      ``velodyne_depth``, float32 metres, 0 = invalid, as kitti_raw_tiny); the sky and
      everything at ``far_depth`` is written as 0 ("no return");
      ``poses/<date>_drive_XXXX_sync.txt``: left-camera (02) poses in the KITTI odometry format
      (12 numbers a line, camera-i points -> camera-0 points of the drive);
      ``splits/synthetic/{train,test}_files.txt``: ``date/drive frame side`` lines (frames that
      have both neighbours; train lists both cameras, test the left one, like the Eigen split).
    Train drives are numbered from 0001 and use train worlds, test drives from 0101 with test
    worlds (``world_seed(split, i, seed)``). ``oxts/`` packets carry the left camera's
    trajectory (lat/lon/alt/roll/pitch/yaw through the devkit's Mercator convention; the other
    24 fields are 0). No Velodyne scans are written.

    Returns: dict with ``root`` (Path), ``train_files``/``test_files`` (Paths) and ``drives``
    (list of (split, drive folder Path, world seed)).
    """
    if frames_per_drive < 3:
        raise ValueError(
            f"export_kitti_layout: frames_per_drive must be >= 3 (a target needs two "
            f"neighbours), got {frames_per_drive}."
        )
    root = pathlib.Path(out_dir)
    date_dir = root / date
    date_dir.mkdir(parents=True, exist_ok=True)
    K = KITTI_NORMALIZED_K.astype(np.float64) * np.array([[width], [height], [1.0]])
    stamp = "calib_time: 01-Jan-2000 00:00:00\n"
    (date_dir / "calib_cam_to_cam.txt").write_text(_cam_to_cam_text(K, height, width))
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"{stamp}R: {_fmt(_VELO_TO_CAM_R)}\nT: {_fmt(np.zeros(3))}\n"
        f"delta_f: {_fmt(np.zeros(2))}\ndelta_c: {_fmt(np.zeros(2))}\n"
    )
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"{stamp}R: {_fmt(np.eye(3))}\nT: {_fmt(np.zeros(3))}\n"
    )
    split_dir = root / "splits" / "synthetic"
    split_dir.mkdir(parents=True, exist_ok=True)
    (root / "poses").mkdir(exist_ok=True)

    lines: dict[str, list[str]] = {"train": [], "test": []}
    drives = []
    plan = [("train", i, 1 + i) for i in range(num_train_drives)]
    plan += [("test", i, 101 + i) for i in range(num_test_drives)]
    for split, index, number in plan:
        wseed = world_seed(split, index, seed)
        world = SyntheticWorld(wseed, frames_per_drive, far_depth)
        drive = f"{date}_drive_{number:04d}_sync"
        _write_drive(world, date_dir / drive, date, height, width)
        _write_oxts(world, date_dir / drive, date)
        poses = [world.relative_pose((f, "l"), (0, "l"))[:3] for f in range(frames_per_drive)]
        (root / "poses" / f"{drive}.txt").write_text("".join(_fmt(p) + "\n" for p in poses))
        drives.append((split, date_dir / drive, wseed))
        sides = ("l", "r") if split == "train" else ("l",)
        targets = range(1, frames_per_drive - 1)
        lines[split] += [f"{date}/{drive} {f} {side}" for f in targets for side in sides]

    paths = {}
    for split in ("train", "test"):
        path = split_dir / f"{split}_files.txt"
        path.write_text("".join(line + "\n" for line in lines[split]))
        paths[f"{split}_files"] = path
    return dict(root=root, drives=drives, **paths)


def _write_drive(
    world: SyntheticWorld, drive_dir: pathlib.Path, date: str, height: int, width: int
) -> None:
    """Images, timestamps and ground-truth depth of both cameras of one drive."""
    stamps = "".join(_timestamp(date, f) for f in range(world.num_frames))
    for cam, side in (("image_02", "l"), ("image_03", "r")):
        img_dir = drive_dir / cam / "data"
        gt_dir = drive_dir / "proj_depth" / "groundtruth" / cam
        npz_dir = drive_dir / "proj_depth" / "velodyne" / cam
        for folder in (img_dir, gt_dir, npz_dir):
            folder.mkdir(parents=True, exist_ok=True)
        (drive_dir / cam / "timestamps.txt").write_text(stamps)
        for f in range(world.num_frames):
            r = world.render(f, side, height, width)
            name = f"{f:010d}"
            depth = np.where(r["depth"] < world.far_depth, r["depth"], 0.0).astype(np.float32)
            bgr = cv2.cvtColor(_to_uint8(r["image"]), cv2.COLOR_RGB2BGR)
            depth_png = np.round(depth * 256.0).clip(0, 65535).astype(np.uint16)
            for path, image in (
                (img_dir / f"{name}.png", bgr),
                (gt_dir / f"{name}.png", depth_png),
            ):
                if not cv2.imwrite(str(path), image):
                    raise OSError(
                        f"export_kitti_layout: could not write {path}; check the folder "
                        f"is writable and has space."
                    )
            np.savez_compressed(npz_dir / f"{name}.npz", velodyne_depth=depth)
