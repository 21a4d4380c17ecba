"""Data: the synthetic world, KITTI readers and the grain pipeline.

``make_source(data_config, split)`` builds the random-access source that a run config names.
"""

from __future__ import annotations

import pathlib

import ml_collections

SPLITS = ("train", "val", "test")

# Synthetic worlds are fixed (world seed 0 for train and test, 1 for validation) so that runs
# with different training seeds are evaluated on the same test images.
_SYNTHETIC_WORLDS = {"train": ("train", 0), "val": ("test", 1), "test": ("test", 0)}


def make_source(data: ml_collections.ConfigDict, split: str):
    """The source of ``split`` ("train" | "val" | "test") for the config's ``data`` block."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    frame_ids = tuple(data.frame_ids)
    if data.name == "synthetic":
        from fmdepth_jax.data.synthetic import SyntheticSource

        world_split, world_seed = _SYNTHETIC_WORLDS[split]
        count = {"train": data.num_train, "val": data.num_val, "test": data.num_test}[split]
        # Test and validation render one target per world stretch so they cover many streets.
        per_world = 100 if split == "train" else max(1, min(8, count))
        return SyntheticSource(split=world_split, num_samples=count, height=data.height,
                               width=data.width, frame_ids=frame_ids, seed=world_seed,
                               frames_per_world=per_world)
    if data.name in ("kitti_raw", "kitti_odom"):
        if not data.root:
            raise ValueError(f"data.name={data.name!r} needs --config.data.root=<KITTI folder> "
                             f"(see docs/data.md)")
        inline = tuple(data.get(f"{split}_lines", ()))
        if inline:
            split_file = list(inline)
        else:
            if not data.split_dir:
                raise ValueError(f"data.name={data.name!r} needs --config.data.split_dir=<folder with "
                                 f"the split files> (see docs/data.md)")
            split_file = pathlib.Path(data.split_dir) / data[f"{split}_split"]
            if not split_file.is_file():
                raise FileNotFoundError(f"split file {split_file} (data.{split}_split) does not exist")
        from fmdepth_jax.data import kitti

        if data.name == "kitti_raw":
            return kitti.KittiRawSource(data.root, split_file, frame_ids=frame_ids,
                                        image_ext=data.image_ext, skip_unreadable=data.skip_unreadable)
        return kitti.KittiOdometrySource(data.root, split_file, frame_ids=frame_ids,
                                         image_ext=data.image_ext, skip_unreadable=data.skip_unreadable)
    raise ValueError(f"unknown data.name {data.name!r}; use synthetic, kitti_raw or kitti_odom")
