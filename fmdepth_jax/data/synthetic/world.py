"""``SyntheticWorld``: one street's cameras and its renderer (analytic ray casting and shading).

A view is ray-cast against the ground plane and the street's boxes, shaded (Lambertian sun and
ambient, sky gradient, distance haze) and returned with its exact depth and textureless mask
(``fmdepth_jax.data.synthetic`` defines both).
"""

from __future__ import annotations

import functools

import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K
from fmdepth_jax.data.synthetic.street import (
    _TEXTURELESS_LUT,
    CAMERA_HEIGHT_M,
    FAR_DEPTH_M,
    SKY,
    STEREO_BASELINE_M,
    _build_layout,
    _hash_salt,
    _sample_trajectory,
)
from fmdepth_jax.data.synthetic.textures import _box_albedo, _ground_albedo, _Textures

# Nothing in the layout comes closer to a camera than this (cars start 3.2 m to the side).
_NEAR_M = 0.05
# Textures are box-filtered over this many pixel footprints: slightly softer than one pixel, so
# that resampling a textured surface from another viewpoint (bilinear warping) stays accurate.
_FILTER_SCALE = 1.6
# Boxes whose screen rectangle has at least this many pixels are ray-cast one at a time.
_LOOP_MIN_AREA = 1500


# Lighting (y down, so a negative y component points up towards the sun).
_SUN = np.array([0.45, -0.8, -0.4]) / np.linalg.norm([0.45, -0.8, -0.4])
_AMBIENT, _DIFFUSE = 0.55, 0.5
_SKY_HORIZON = np.array([0.80, 0.84, 0.88])
_SKY_ZENITH = np.array([0.42, 0.60, 0.86])
_GROUND_TINT = (1.0, 0.99, 0.97)


# Corners of a unit box by bit (bit 0: x, bit 1: y, bit 2: z) and the 12 edges between them.
_CORNER_BITS = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], bool)  # [8,3]
_EDGES = np.array([(i, i | (1 << a)) for a in range(3) for i in range(8) if not (i >> a) & 1])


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


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
