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

from fmdepth_jax.data.synthetic.kitti_export import export_kitti_layout
from fmdepth_jax.data.synthetic.source import VIEW_CACHE_BYTES, SyntheticSource, world_seed
from fmdepth_jax.data.synthetic.street import (
    BRICK,
    CAMERA_HEIGHT_M,
    CAR_GLASS,
    CAR_PAINT,
    FAR_DEPTH_M,
    FLAT_WALL,
    MATERIAL_NAMES,
    POLE,
    ROAD,
    ROAD_HALF_WIDTH_M,
    SIDEWALK,
    SIDING,
    SKY,
    STEREO_BASELINE_M,
    TEXTURELESS_MATERIALS,
    TYRE,
    WINDOWS,
    Layout,
    Trajectory,
)
from fmdepth_jax.data.synthetic.world import SyntheticWorld

__all__ = [
    "CAMERA_HEIGHT_M",
    "STEREO_BASELINE_M",
    "FAR_DEPTH_M",
    "ROAD_HALF_WIDTH_M",
    "SKY",
    "ROAD",
    "SIDEWALK",
    "BRICK",
    "WINDOWS",
    "SIDING",
    "FLAT_WALL",
    "CAR_PAINT",
    "CAR_GLASS",
    "TYRE",
    "POLE",
    "MATERIAL_NAMES",
    "TEXTURELESS_MATERIALS",
    "Layout",
    "Trajectory",
    "SyntheticWorld",
    "SyntheticSource",
    "VIEW_CACHE_BYTES",
    "world_seed",
    "export_kitti_layout",
]
