"""How an original frame becomes a network frame (cut, fitted: ``data.crop``, ``data.fit``) and
back, and what that does to its pixel intrinsics."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import cv2
import numpy as np

from fmdepth_jax.runtime import errors

FITS = ("crop", "pad", "stretch")


@dataclasses.dataclass(frozen=True)
class FrameGeometry:
    """How an original frame [H0,W0] becomes a network frame [H,W].

    Cut ``crop`` = (top, bottom, left, right) pixels, resize the rest to ``resized_hw``, then take
    the [H,W] window at ``offset`` = (oy, ox) of it (negative: pad by -oy, -ox pixels). A pixel
    coordinate u of the original frame maps to ``(u - left) * sx - ox`` (and v likewise).
    """

    source_hw: tuple[int, int]
    crop: tuple[int, int, int, int]
    resized_hw: tuple[int, int]
    offset: tuple[int, int]
    out_hw: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """(sy, sx): resized size over the cut size."""
        top, bottom, left, right = self.crop
        cut_h, cut_w = self.source_hw[0] - top - bottom, self.source_hw[1] - left - right
        return self.resized_hw[0] / cut_h, self.resized_hw[1] / cut_w


def plan_geometry(
    source_hw: tuple[int, int], crop: Sequence[int], out_hw: tuple[int, int], fit: str = "crop"
) -> FrameGeometry:
    """The ``FrameGeometry`` of ``fit`` ("crop" | "pad" | "stretch") for frames of ``source_hw``."""
    if fit not in FITS:
        raise errors.ConfigError(f"data.fit={fit!r}: must be one of {', '.join(FITS)}")
    top, bottom, left, right = (int(c) for c in crop)
    cut_h, cut_w = source_hw[0] - top - bottom, source_hw[1] - left - right
    if cut_h < 8 or cut_w < 8:
        raise errors.ConfigError(
            f"data.crop={tuple(crop)} (top, bottom, left, right) leaves {cut_h}x{cut_w} of "
            f"{source_hw[0]}x{source_hw[1]} frames; cut less"
        )
    height, width = out_hw
    if fit == "stretch":
        return FrameGeometry(
            tuple(source_hw), (top, bottom, left, right), (height, width), (0, 0), (height, width)
        )
    scale = (max if fit == "crop" else min)(height / cut_h, width / cut_w)
    # The side that decides the scale matches the output exactly; the other rounds to a whole pixel.
    resized = (
        height if math.isclose(scale, height / cut_h) else max(1, round(cut_h * scale)),
        width if math.isclose(scale, width / cut_w) else max(1, round(cut_w * scale)),
    )
    if fit == "crop":
        resized = (max(resized[0], height), max(resized[1], width))
    else:
        resized = (min(resized[0], height), min(resized[1], width))
    offset = ((resized[0] - height) // 2, (resized[1] - width) // 2)
    if fit == "pad":
        offset = (-((height - resized[0]) // 2), -((width - resized[1]) // 2))
    return FrameGeometry(
        tuple(source_hw), (top, bottom, left, right), resized, offset, (height, width)
    )


def apply_geometry(
    image: np.ndarray, geometry: FrameGeometry, *, nearest: bool = False
) -> np.ndarray:
    """An original frame [H0,W0,...] -> [H,W,...] (area/bilinear for images, nearest for depth maps)."""
    top, bottom, left, right = geometry.crop
    h0, w0 = geometry.source_hw
    cut = image[top : h0 - bottom, left : w0 - right]
    rh, rw = geometry.resized_hw
    if nearest:
        flag = cv2.INTER_NEAREST_EXACT
    else:
        flag = cv2.INTER_AREA if rh <= cut.shape[0] and rw <= cut.shape[1] else cv2.INTER_LINEAR
    resized = cv2.resize(cut, (rw, rh), interpolation=flag) if cut.shape[:2] != (rh, rw) else cut
    oy, ox = geometry.offset
    height, width = geometry.out_hw
    if oy >= 0 and ox >= 0:
        return np.ascontiguousarray(resized[oy : oy + height, ox : ox + width])
    out = np.zeros((height, width, *resized.shape[2:]), resized.dtype)
    out[-oy : -oy + rh, -ox : -ox + rw] = resized
    return out


def restore_geometry(depth: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """A network-frame depth map [H,W] -> [H0,W0] of the original frame, 0 where the network saw
    nothing (cut, cropped away, or padding); resized through disparity, bilinear."""
    top, _, left, _ = geometry.crop
    sy, sx = geometry.scale
    oy, ox = geometry.offset
    (height, width), (rh, rw) = geometry.out_hw, geometry.resized_hw
    r0, r1 = max(0, -oy), min(height, rh - oy)
    c0, c1 = max(0, -ox), min(width, rw - ox)
    y0, y1 = round(top + (r0 + oy) / sy), round(top + (r1 + oy) / sy)
    x0, x1 = round(left + (c0 + ox) / sx), round(left + (c1 + ox) / sx)
    disparity = 1.0 / np.maximum(np.asarray(depth[r0:r1, c0:c1], np.float32), 1e-12)
    disparity = cv2.resize(disparity, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    out = np.zeros(geometry.source_hw, np.float32)
    out[y0:y1, x0:x1] = 1.0 / np.maximum(disparity, 1e-12)
    return out


def transform_intrinsics(K: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """Pixel intrinsics [3,3] of the original frames -> those of the network frames."""
    top, _, left, _ = geometry.crop
    sy, sx = geometry.scale
    oy, ox = geometry.offset
    K = np.array(K, np.float64, copy=True)
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] - left) * sx - ox
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] - top) * sy - oy
    return K
