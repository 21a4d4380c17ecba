"""``SyntheticSource``: the random-access source of synthetic samples (docs/design.md §4.1), the
seeds of the train and test worlds, and the cache of rendered views."""

from __future__ import annotations

import collections
import functools
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from fmdepth_jax.config_base import KITTI_NORMALIZED_K
from fmdepth_jax.data.synthetic.street import FAR_DEPTH_M
from fmdepth_jax.data.synthetic.world import SyntheticWorld, _to_uint8

# World seeds: the split picks a disjoint range (train and test never share a world).
_SPLIT_OFFSETS = {"train": 0, "test": 500_000}
_WORLDS_PER_SPLIT = 500_000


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
