"""Data: the synthetic world, KITTI readers and the grain pipeline.

``make_source(data_config, split)`` builds the random-access source that a run config names.
"""

from __future__ import annotations

import os
import pathlib
import time

import ml_collections

from fmdepth_jax.data import kitti, video
from fmdepth_jax.data.synthetic import SyntheticSource
from fmdepth_jax.runtime import errors, logs

SPLITS = ("train", "val", "test")

# Synthetic worlds are fixed (world seed 0 for train and test, 1 for validation) so that runs
# with different training seeds are evaluated on the same test images.
_SYNTHETIC_WORLDS = {"train": ("train", 0), "val": ("test", 1), "test": ("test", 0)}


#: ``data.intrinsics`` -> the KITTI sources' ``intrinsics``; ``eval.ground_truth`` -> their ``depth``.
KITTI_INTRINSICS = {"fixed": "monodepth2", "calibrated": "calibration"}
KITTI_GROUND_TRUTH = {"velodyne": "eigen", "improved": "improved"}


def make_source(
    data: ml_collections.ConfigDict,
    split: str,
    *,
    ground_truth: str | None = None,
    gt_root: str = "",
):
    """The source of ``split`` ("train" | "val" | "test") for the config's ``data`` block.

    ``ground_truth`` (``eval.ground_truth``: "velodyne" | "improved") pins where a KITTI raw source
    takes depth from; None: wherever it is (training's layout prior). ``gt_root`` (``eval.gt_root``):
    the depth maps of own footage (``data.name="video"``; its test split is the held-out part)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    frame_ids = tuple(data.frame_ids)
    if data.name == "synthetic":
        world_split, world_seed = _SYNTHETIC_WORLDS[split]
        count = {"train": data.num_train, "val": data.num_val, "test": data.num_test}[split]
        # Test and validation render one target per world stretch so they cover many streets.
        per_world = 100 if split == "train" else max(1, min(8, count))
        return SyntheticSource(
            split=world_split,
            num_samples=count,
            height=data.height,
            width=data.width,
            frame_ids=frame_ids,
            seed=world_seed,
            frames_per_world=per_world,
        )
    if data.name in ("kitti_raw", "kitti_odom"):
        if not data.root:
            raise errors.ConfigError(
                f"data.name={data.name!r} needs --config.data.root=<KITTI folder> "
                f"(see docs/data.md)"
            )
        inline = tuple(data.get(f"{split}_lines", ()))
        if inline:
            split_file = list(inline)
        else:
            if not data.split_dir:
                raise errors.ConfigError(
                    f"data.name={data.name!r} needs --config.data.split_dir=<folder with "
                    f"the split files> (see docs/data.md)"
                )
            split_file = pathlib.Path(data.split_dir) / data[f"{split}_split"]
            if not split_file.is_file():
                raise FileNotFoundError(
                    f"split file {split_file} (data.{split}_split) does not exist"
                )
        intrinsics = KITTI_INTRINSICS[data.get("intrinsics", "fixed")]
        if data.name == "kitti_raw":
            depth = KITTI_GROUND_TRUTH[ground_truth] if ground_truth else "auto"
            return kitti.KittiRawSource(
                data.root,
                split_file,
                frame_ids=frame_ids,
                image_ext=data.image_ext,
                intrinsics=intrinsics,
                depth=depth,
                skip_unreadable=data.skip_unreadable,
            )
        return kitti.KittiOdometrySource(
            data.root,
            split_file,
            frame_ids=frame_ids,
            image_ext=data.image_ext,
            cameras=data.get("cameras", "auto"),
            intrinsics=intrinsics,
            skip_unreadable=data.skip_unreadable,
        )
    if data.name == "video":
        return video.make_video_source(data, split, gt_root=gt_root)
    raise errors.ConfigError(
        f"unknown data.name {data.name!r}; use synthetic, kitti_raw, kitti_odom or video"
    )


def check_files(
    source, split: str, *, skip_unreadable: bool = False, progress_over: int = 2000
) -> list[str]:
    """Checks, before anything is trained on it, that every image a split's lines name exists.

    One pass over the source's records (no decoding); a progress line on stderr for splits of more
    than ``progress_over`` samples. Sources without files (the synthetic world) pass at once.
    Returns the problems (``"file, line N ('split line'): why"``) when ``skip_unreadable`` (the
    pipeline then replaces those samples); otherwise raises ``errors.DataError`` naming the first
    and how many there are.
    """
    entries = getattr(source, "entries", None)
    if entries is None:
        return []
    problems: list[str] = []
    first_is_an_image = False  # the advice of the message depends on what the first problem is
    start = time.time()
    total = len(source)
    for index in range(total):
        entry = entries[index]
        origin = f"data.{split}_lines" if entry.source == "<lines>" else entry.source
        where = (
            f"{origin}, line {entry.line} ({entry.text()!r})" if entry.line else f"{entry.text()!r}"
        )
        try:
            record = source[index]
        except (
            errors.DataError,
            OSError,
        ) as error:  # the calibration, a pinned ground truth: it says what to do
            problems.append(f"{where}: {error}")
        else:
            absent = [p for p in record.get("image_paths", ()) if not os.path.isfile(p)]
            if absent:
                first_is_an_image = first_is_an_image or len(problems) == 0
                problems.append(f"{where}: image {absent[0]} does not exist")
        if total > progress_over and ((index + 1) % 1000 == 0 or index + 1 == total):
            logs.print_progress(
                f"checking the {split} split's files", index + 1, total, start, "samples"
            )
    if problems and not skip_unreadable:
        more = (
            f" ({len(problems) - 1} more of the {total} samples too)" if len(problems) > 1 else ""
        )
        advice = (
            " Check data.root and data.image_ext, fix the split, or set data.skip_unreadable=True "
            "to skip such samples."
            if first_is_an_image
            else ""
        )
        raise errors.DataError(f"the {split} split: {problems[0]}{more}.{advice}")
    if problems:
        print(
            f"{split} split: {len(problems)} of {total} samples name missing files and will be "
            f"skipped (data.skip_unreadable); the first: {problems[0]}",
            flush=True,
        )
    return problems
