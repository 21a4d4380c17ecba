"""The street of a synthetic world: its dimensions, materials, boxes and the camera's path.

Everything here is a deterministic function of the world seed (``fmdepth_jax.data.synthetic``
describes the world); the renderer (``world``) and the textures (``textures``) read it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

CAMERA_HEIGHT_M = 1.65
STEREO_BASELINE_M = 0.54
FAR_DEPTH_M = 80.0
ROAD_HALF_WIDTH_M = 6.0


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


def _hash_salt(*parts: int) -> int:
    """One non-negative integer salt (< 2^48) from several (world seed, stream, rank ...)."""
    h = 1469598103934665603
    for p in parts:
        h = ((h ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h >> 16


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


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
