"""Depth ground truth of KITTI raw: the Velodyne scans projected as the Eigen benchmark does
(docs/method.md §8.1), projected depth maps, and the ground-truth files of a split."""

from __future__ import annotations

import os
import pathlib
import sys
import zipfile
from collections.abc import Iterable

import cv2
import numpy as np

from fmdepth_jax.data.kitti.formats import (
    RAW_SIDE_TO_CAMERA,
    KittiCalibration,
    KittiDataError,
    PathLike,
    SplitEntry,
    _rigid,
    load_calibration,
    load_raw_calibration,
    read_split,
)

#: The two ground truths of the KITTI depth evaluation, by the name ``eval.ground_truth`` uses
#: ('velodyne' is 'eigen' here), with the files that hold each (relative to the drive folder, in
#: the order looked for) and what to do when a frame has none. Never one in place of the other.
GROUND_TRUTHS = {
    "eigen": {
        "name": "Velodyne ground truth (Eigen protocol)",
        "files": (
            ("velodyne_points/data", "bin"),
            ("proj_depth/velodyne/image_0{cam}", "npz"),
            ("proj_depth/velodyne/image_0{cam}", "png"),
        ),
        "otherwise": "Keep the Velodyne scans of the test drives (docs/data.md); the depth benchmark's "
        "improved maps are eval.ground_truth='improved' with the eigen_benchmark split.",
    },
    "improved": {
        "name": "improved ground truth (KITTI depth benchmark)",
        "files": (("proj_depth/groundtruth/image_0{cam}", "png"),),
        "otherwise": "Copy the depth benchmark's groundtruth maps into the drive folders (docs/data.md) "
        "and use the eigen_benchmark split (652 frames that have them), or evaluate against "
        "the Velodyne scans with eval.ground_truth='velodyne'.",
    },
}


# ----------------------------------------------------------------------------------------------
# Velodyne ground truth (Eigen benchmark, docs/method.md §8.1)
# ----------------------------------------------------------------------------------------------


def read_velodyne(path: PathLike) -> np.ndarray:
    """``velodyne_points/data/NNNNNNNNNN.bin`` -> float32 [N,4] (x forward, y left, z up, reflectance)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Velodyne scan {path} does not exist")
    points = np.fromfile(path, dtype=np.float32)
    if points.size % 4:
        raise KittiDataError(
            f"Velodyne scan {path} holds {points.size} floats, not a multiple of 4 (truncated file?)"
        )
    return points.reshape(-1, 4)


def generate_depth_map(
    calib_dir: PathLike | KittiCalibration,
    velo_path: PathLike,
    cam: int = 2,
    *,
    image_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sparse ground-truth depth [H,W] float32 (metres, 0 = no point) from one Velodyne scan.

    The Eigen-benchmark recipe (docs/method.md §8.1, as Monodepth2 computes it): keep points with
    x >= 0, project with P_rect_0cam · R_rect_00 · T_velo->cam, depth = the point's Velodyne forward
    coordinate x (not camera z), pixel = (round(u) - 1, round(v) - 1), keep pixels inside the
    image, and where several points land on one pixel keep the nearest.

    calib_dir: a raw date folder, an object-format calib file, or a KittiCalibration.
    image_shape: (H, W); defaults to S_rect_0cam of raw calibration (required for the object format,
      e.g. ``cv2.imread(image).shape[:2]``).
    """
    calib = load_calibration(calib_dir)
    if image_shape is None:
        if cam not in calib.image_sizes:
            raise ValueError(
                f"calibration {calib.source} has no image size (object format): pass image_shape=(H, W) "
                "of the camera's image"
            )
        width, height = calib.image_sizes[cam]
    else:
        height, width = (int(s) for s in image_shape)
    velo = read_velodyne(velo_path).astype(np.float64)
    velo = velo[velo[:, 0] >= 0]
    points = np.concatenate([velo[:, :3], np.ones((len(velo), 1))], axis=1)  # reflectance -> 1
    R_rect = _rigid(calib.R_rect_00, np.zeros(3))
    P_velo_to_image = calib.P_rect[cam] @ R_rect @ calib.T_cam0_velo  # [3,4]
    uvw = points @ P_velo_to_image.T
    # np.round (half to even) and the -1 reproduce the reference's MATLAB-era pixel convention;
    # a point on the camera plane (w = 0) gives inf/nan and fails the inside test below.
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(uvw[:, 0] / uvw[:, 2]) - 1
        v = np.round(uvw[:, 1] / uvw[:, 2]) - 1
    depth = velo[:, 0]
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    flat = np.full(height * width, np.inf)
    np.minimum.at(flat, (v[inside] * width + u[inside]).astype(np.int64), depth[inside])
    flat[~np.isfinite(flat)] = 0.0
    return np.maximum(flat, 0.0).reshape(height, width).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Eigen ground-truth export / import
# ----------------------------------------------------------------------------------------------


def raw_velodyne_path(data_root: PathLike, entry: SplitEntry) -> pathlib.Path:
    return (
        pathlib.Path(data_root)
        / entry.folder
        / "velodyne_points"
        / "data"
        / f"{entry.frame:010d}.bin"
    )


def export_eigen_gt(
    data_root: PathLike,
    split_file: PathLike | Iterable[str],
    out_path: PathLike,
    *,
    progress: bool = True,
) -> pathlib.Path:
    """Write the Velodyne ground truth of a raw split to a plain float32 ``.npz``.

    Keys: ``depths`` [N,H,W] when all maps share one size, else ``gt_0000`` .. ``gt_{N-1:04d}``
    ([H_i,W_i] each), plus ``split_lines`` (a unicode string array, the canonical split lines).
    No object arrays, so it loads with allow_pickle=False. Camera 2 for side 'l', 3 for 'r'.
    Returns the path written (written to a temporary name first, then renamed).
    """
    data_root = pathlib.Path(data_root)
    entries = read_split(split_file, "raw")
    out_path = pathlib.Path(out_path)
    calibs: dict[str, KittiCalibration] = {}
    depths = []
    for i, entry in enumerate(entries):
        date = entry.folder.split("/")[0]
        if date not in calibs:
            calibs[date] = load_raw_calibration(data_root / date)
        depths.append(
            generate_depth_map(
                calibs[date], raw_velodyne_path(data_root, entry), RAW_SIDE_TO_CAMERA[entry.side]
            )
        )
        if progress:
            print(
                f"\rexport_eigen_gt: {i + 1}/{len(entries)} {entry.text()}",
                end="",
                file=sys.stderr,
                flush=True,
            )
    if progress:
        print(file=sys.stderr)
    arrays: dict[str, np.ndarray] = {
        "split_lines": np.array([e.text() for e in entries], dtype=np.str_)
    }
    if depths and len({d.shape for d in depths}) == 1:
        arrays["depths"] = np.stack(depths)
    else:
        arrays.update({f"gt_{i:04d}": d for i, d in enumerate(depths)})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, out_path)
    return out_path


def load_gt_depths(
    path: PathLike, num_expected: int | None = None, allow_pickle: bool = False
) -> list[np.ndarray]:
    """Read ground-truth depth maps -> list of float32 [H_i,W_i].

    Formats: ours (``depths`` or ``gt_NNNN`` keys, from export_eigen_gt) and Monodepth2's
    ``gt_depths.npz`` (key ``data``, an object array: needs allow_pickle=True, only for trusted files).
    num_expected: the split's length; a different count raises ValueError naming the file and both.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"ground-truth file {path} does not exist (write it with export_eigen_gt)"
        )
    try:
        archive = np.load(path, allow_pickle=allow_pickle)
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise KittiDataError(f"ground-truth file {path} is not a readable .npz: {err}") from None
    with archive:
        keys = list(archive.keys())
        try:
            if "depths" in keys:
                depths = list(archive["depths"])
            elif any(k.startswith("gt_") for k in keys):
                depths = [
                    archive[k]
                    for k in sorted(
                        (k for k in keys if k.startswith("gt_")), key=lambda k: int(k[3:])
                    )
                ]
            elif "data" in keys:
                depths = list(archive["data"])
            else:
                raise KittiDataError(
                    f"ground-truth file {path} has keys {keys}, expected 'depths', 'gt_NNNN' or 'data'"
                )
        except ValueError as err:
            if "allow_pickle" not in str(err):
                raise
            raise KittiDataError(
                f"ground-truth file {path} stores an object array (the Monodepth2 gt_depths.npz format); "
                "pass allow_pickle=True to load it if you trust the file, or re-export it with export_eigen_gt"
            ) from None
    depths = [np.asarray(d, np.float32) for d in depths]
    if num_expected is not None and len(depths) != num_expected:
        raise ValueError(
            f"ground-truth file {path} holds {len(depths)} depth maps but the split has {num_expected} "
            "lines; export it again from the same split file"
        )
    return depths


def read_gt_split_lines(path: PathLike) -> list[str] | None:
    """The split lines recorded by export_eigen_gt, or None for files without them (Monodepth2's)."""
    with np.load(path, allow_pickle=False) as archive:
        return [str(s) for s in archive["split_lines"]] if "split_lines" in archive else None


# ----------------------------------------------------------------------------------------------
# Projected depth maps
# ----------------------------------------------------------------------------------------------


def read_projected_depth(path: PathLike) -> np.ndarray:
    """A projected depth map -> float32 [H,W] metres, 0 = invalid.

    ``.npz`` with key ``velodyne_depth`` / ``depth`` (or a single array), or a KITTI depth-benchmark
    16-bit ``.png`` (value / 256)."""
    path = pathlib.Path(path)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as archive:
                keys = list(archive.keys())
                key = next(
                    (k for k in ("velodyne_depth", "depth") if k in keys),
                    keys[0] if len(keys) == 1 else None,
                )
                if key is None:
                    raise KittiDataError(
                        f"depth file {path} has keys {keys}, expected 'velodyne_depth' or 'depth'"
                    )
                depth = archive[key]
        except (ValueError, OSError, zipfile.BadZipFile) as err:
            raise KittiDataError(f"depth file {path} cannot be read: {err}") from None
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
        if raw is None:
            raise KittiDataError(
                f"depth image {path} cannot be decoded (truncated or corrupt file)"
            )
        depth = raw.astype(np.float32) / 256.0
    if depth.ndim != 2:
        raise KittiDataError(f"depth file {path} holds shape {depth.shape}, expected [H,W]")
    return depth.astype(np.float32)
