"""Tests of the grain input pipeline (fmdepth_jax/data/pipeline.py).

Expectations come from independent computations in the test: OpenCV called directly, a
pixel-centre nearest-neighbour index formula, colorsys for the hue rotation, hand-written sign
patterns for mirrored poses, and projections of a 3-D point for mirrored intrinsics.
"""

import colorsys
import json

import cv2
import numpy as np
import pytest

from fmdepth_jax.data import pipeline as pl

NATIVE_H, NATIVE_W = 48, 160
H, W = 32, 96
FRAME_IDS = (0, -1, 1, "s")
K_NORM = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]], np.float32)
GREY_LEVELS = (51, 77, 102, 128)  # one constant grey per frame, low enough that x1.2 never clips


def _random_rigid(rng):
    """A random rotation (QR of a Gaussian matrix, det +1) and translation as a [4,4] transform."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = q
    T[:3, 3] = rng.normal(size=3)
    return T


class FakeSource:
    """Seeded random samples following the data contract.

    kind: 'random' (independent random frames), 'same' (all frames one random image) or 'grey'
    (frame f a constant grey GREY_LEVELS[f]). Indices in ``unreadable`` load as None, those in
    ``broken`` raise OSError.
    """

    def __init__(self, n, kind="random", frame_ids=FRAME_IDS, unreadable=(), broken=()):
        self.n, self.kind, self.frame_ids = n, kind, tuple(frame_ids)
        self.unreadable, self.broken = set(unreadable), set(broken)

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"seed": 1000 + int(i), "index": int(i)}

    def load(self, record):
        i = record["index"]
        if i in self.unreadable:
            return None
        if i in self.broken:
            raise OSError(f"fake file of sample {i} is truncated")
        rng = np.random.default_rng(record["seed"])
        F = len(self.frame_ids)
        if self.kind == "grey":
            images = np.stack(
                [np.full((NATIVE_H, NATIVE_W, 3), g, np.uint8) for g in GREY_LEVELS[:F]]
            )
        elif self.kind == "same":
            images = np.repeat(
                rng.integers(0, 256, (1, NATIVE_H, NATIVE_W, 3), dtype=np.uint8), F, axis=0
            )
        else:
            images = rng.integers(0, 256, (F, NATIVE_H, NATIVE_W, 3), dtype=np.uint8)
        depth = rng.uniform(1.0, 80.0, (NATIVE_H, NATIVE_W)).astype(np.float32)
        depth[rng.random((NATIVE_H, NATIVE_W)) < 0.7] = 0.0
        return {
            "images": images,
            "K_norm": K_NORM.copy(),
            "side_sign": np.float32(-1.0 if i % 2 == 0 else 1.0),
            "depth_gt": depth,
            "poses_gt": np.stack([_random_rigid(rng) for _ in range(F - 1)]),
            "textureless": rng.random((NATIVE_H, NATIVE_W)) < 0.3,
            "index": np.int64(i),
        }


def _make(source, **kw):
    args = dict(height=H, width=W, pose_height=H, pose_width=W, batch_size=2, seed=0)
    args.update(kw)
    return pl.make_dataset(source, pl.PipelineOptions(**args))


def _map(source, **kw):
    args = dict(height=H, width=W, pose_height=H, pose_width=W, batch_size=2, seed=0)
    args.update(kw)
    return pl.make_map_dataset(source, pl.PipelineOptions(**args))


def _take(ds_or_it, n):
    it = iter(ds_or_it)
    return [next(it) for _ in range(n)]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=k)


def _samples(batches):
    """Batches -> list of per-sample dicts (key -> row)."""
    return [
        {k: np.asarray(v)[i] for k, v in b.items()} for b in batches for i in range(len(b["index"]))
    ]


@pytest.fixture(scope="module")
def source():
    return FakeSource(10)


# ----------------------------------------------------------------------------------------------
# Shapes, resizing, geometry
# ----------------------------------------------------------------------------------------------
def test_shapes_and_dtypes(source):
    batch = _take(_make(source, pose_height=16, pose_width=48), 1)[0]
    F = len(FRAME_IDS)
    expected = {
        "images": ((2, F, H, W, 3), np.float32),
        "images_aug": ((2, F, H, W, 3), np.float32),
        "pose_images_aug": ((2, F, 16, 48, 3), np.float32),
        "K": ((2, 3, 3), np.float32),
        "stereo_T": ((2, 4, 4), np.float32),
        "flip": ((2,), np.float32),
        "depth_gt": ((2, H, W), np.float32),
        "poses_gt": ((2, F - 1, 4, 4), np.float32),
        "textureless": ((2, H, W), np.bool_),
        "index": ((2,), np.int64),
    }
    assert set(batch) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert batch[key].shape == shape, key
        assert batch[key].dtype == dtype, key
    for key in ("images", "images_aug", "pose_images_aug"):
        assert 0.0 <= batch[key].min() and batch[key].max() <= 1.0


def test_no_stereo_key_without_s_frame():
    batch = _take(_make(FakeSource(4, frame_ids=(0, -1, 1))), 1)[0]
    assert "stereo_T" not in batch
    assert batch["images"].shape[1] == 3 and batch["poses_gt"].shape[1] == 2


def test_resize_matches_opencv_and_nearest_gt(source):
    """Loss images INTER_AREA (downsizing), pose images INTER_LINEAR (upsizing), gt nearest at
    pixel centres; checked against cv2.resize called directly and an index formula."""
    ds = _map(source, augment=False, shuffle=False, repeat=False, pose_height=64, pose_width=192)
    batch = ds[0]
    for row, index in enumerate(batch["index"]):
        native = source.load(source[int(index)])
        for f in range(len(FRAME_IDS)):
            area = cv2.resize(native["images"][f], (W, H), interpolation=cv2.INTER_AREA)
            np.testing.assert_array_equal(
                np.round(batch["images"][row, f] * 255).astype(np.uint8), area
            )
            linear = cv2.resize(native["images"][f], (192, 64), interpolation=cv2.INTER_LINEAR)
            np.testing.assert_array_equal(
                np.round(batch["pose_images_aug"][row, f] * 255).astype(np.uint8), linear
            )
        rows = np.floor((np.arange(H) + 0.5) * NATIVE_H / H).astype(int)
        cols = np.floor((np.arange(W) + 0.5) * NATIVE_W / W).astype(int)
        np.testing.assert_array_equal(
            batch["depth_gt"][row], native["depth_gt"][np.ix_(rows, cols)]
        )
        np.testing.assert_array_equal(
            batch["textureless"][row], native["textureless"][np.ix_(rows, cols)]
        )
        np.testing.assert_array_equal(batch["poses_gt"][row], native["poses_gt"])


def test_keep_gt_native(source):
    batch = _map(source, augment=False, shuffle=False, repeat=False, keep_gt_native=True)[0]
    assert batch["depth_gt"].shape == (2, NATIVE_H, NATIVE_W)
    assert batch["textureless"].shape == (2, NATIVE_H, NATIVE_W)
    np.testing.assert_array_equal(batch["depth_gt"][1], source.load(source[1])["depth_gt"])


def test_intrinsics_and_stereo_unflipped(source):
    from fmdepth_jax import geometry

    batch = _map(source, augment=False, shuffle=False, repeat=False)[0]
    hand = np.array([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(batch["K"], np.stack([hand, hand]), rtol=1e-6)
    np.testing.assert_allclose(
        batch["K"], np.asarray(geometry.scale_intrinsics(K_NORM[None], H, W)).repeat(2, 0)
    )
    # Index 0 is a left target (side -1), index 1 a right one: T[0,3] = side * 0.015, rest identity.
    for row, side in enumerate((-1.0, 1.0)):
        expected = np.eye(4, dtype=np.float32)
        expected[0, 3] = side * 0.015
        np.testing.assert_allclose(batch["stereo_T"][row], expected, atol=1e-8)
    np.testing.assert_allclose(
        batch["stereo_T"],
        np.asarray(geometry.stereo_transform(np.array([-1.0, 1.0]), np.ones(2))),
        atol=1e-8,
    )
    np.testing.assert_array_equal(batch["flip"], [0.0, 0.0])
    np.testing.assert_array_equal(batch["images_aug"], batch["images"])


# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------
def test_flip_mirrors_images_geometry_and_ground_truth():
    """With flip p=0.5 and jitter p=0.5: a flipped sample's un-jittered images, gt and geometry are
    the mirrored versions of the same sample without augmentation; unflipped ones are unchanged."""
    src = FakeSource(16)
    plain = _samples(list(_map(src, augment=False, shuffle=False, repeat=False)))
    aug = _samples(list(_map(src, augment=True, shuffle=False, repeat=False)))
    flips = np.array([s["flip"] for s in aug])
    assert 0 < flips.sum() < len(flips), "seed should give both flipped and unflipped samples"
    sign = np.array([-1.0, 1.0, 1.0, 1.0])
    for p, a in zip(plain, aug):
        assert p["index"] == a["index"]
        if a["flip"] == 1.0:
            np.testing.assert_array_equal(a["images"], p["images"][:, :, ::-1])
            np.testing.assert_array_equal(a["depth_gt"], p["depth_gt"][:, ::-1])
            np.testing.assert_array_equal(a["textureless"], p["textureless"][:, ::-1])
            np.testing.assert_allclose(
                a["poses_gt"], p["poses_gt"] * sign[:, None] * sign[None, :], atol=1e-6
            )
            assert a["stereo_T"][0, 3] == pytest.approx(-p["stereo_T"][0, 3])
            assert a["K"][0, 2] == pytest.approx(W - 1 - p["K"][0, 2])
            np.testing.assert_array_equal(
                np.delete(a["K"].ravel(), 2), np.delete(p["K"].ravel(), 2)
            )
            # A point X seen at column u is seen at W-1-u by the mirrored camera viewing (-x, y, z).
            X = np.array([1.3, -0.4, 7.0])
            u = (p["K"] @ X)[0] / X[2]
            u_mirror = (a["K"] @ (X * [-1, 1, 1]))[0] / X[2]
            assert u_mirror == pytest.approx(W - 1 - u, abs=1e-4)
        else:
            for key in ("images", "depth_gt", "textureless", "poses_gt", "stereo_T", "K"):
                np.testing.assert_array_equal(a[key], p[key], err_msg=key)


def test_jitter_only_on_inputs_and_identical_across_frames():
    """Constant grey frames: brightness is the only operation that changes them (contrast blends
    with the frame's own mean, saturation with the pixel's grey, hue has no effect on grey), so
    jittered frames keep the ratios of the grey levels: one factor for all frames of a sample."""
    src = FakeSource(16, kind="grey")
    batches = list(
        _map(src, augment=True, shuffle=False, repeat=False, pose_height=16, pose_width=48)
    )
    levels = np.array(GREY_LEVELS, np.float32) / 255.0
    num_jittered = 0
    for s in _samples(batches):
        np.testing.assert_allclose(
            s["images"].mean(axis=(1, 2, 3)), levels, rtol=1e-6
        )  # never jittered
        means = s["images_aug"].mean(axis=(1, 2, 3))
        np.testing.assert_allclose(means / means[0], levels / levels[0], rtol=2e-4)
        factor = means[0] / levels[0]
        assert 0.8 - 1e-3 <= factor <= 1.2 + 1e-3
        np.testing.assert_allclose(s["pose_images_aug"].mean(axis=(1, 2, 3)), means, rtol=1e-5)
        num_jittered += abs(factor - 1.0) > 1e-3
    assert 0 < num_jittered < 16, "seed should give both jittered and plain samples"


def test_jitter_same_parameters_on_textured_frames():
    """All frames one random texture: whatever was drawn, the jittered frames stay identical."""
    src = FakeSource(12, kind="same")
    samples = _samples(list(_map(src, augment=True, shuffle=False, repeat=False)))
    changed = 0
    for s in samples:
        for f in range(1, len(FRAME_IDS)):
            np.testing.assert_allclose(s["images_aug"][f], s["images_aug"][0], atol=1e-6)
        changed += not np.allclose(s["images_aug"], s["images"])
    assert changed > 0


def test_color_ops_match_independent_formulas():
    rng = np.random.default_rng(3)
    x = rng.random((2, 3, 4, 3)).astype(np.float32)
    grey = 0.2989 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]
    np.testing.assert_allclose(pl.adjust_brightness(x, 1.15), np.clip(x * 1.15, 0, 1), atol=1e-6)
    mean = grey.mean(axis=(1, 2))[:, None, None, None]
    np.testing.assert_allclose(
        pl.adjust_contrast(x, 0.85), np.clip(0.85 * x + 0.15 * mean, 0, 1), atol=1e-6
    )
    np.testing.assert_allclose(
        pl.adjust_saturation(x, 1.2), np.clip(1.2 * x - 0.2 * grey[..., None], 0, 1), atol=1e-6
    )
    shift = -0.07
    expected = np.empty_like(x)
    for idx in np.ndindex(x.shape[:3]):
        h, s, v = colorsys.rgb_to_hsv(*x[idx])
        expected[idx] = colorsys.hsv_to_rgb((h + shift) % 1.0, s, v)
    np.testing.assert_allclose(pl.adjust_hue(x, shift), expected, atol=1e-4)
    # One parameter draw applied to a stack equals applying it to each frame separately.
    params = pl.draw_augmentation(np.random.default_rng(0), jitter_prob=1.0)[1]
    stacked = pl.color_jitter(x, params)
    for f in range(2):
        np.testing.assert_allclose(stacked[f], pl.color_jitter(x[f : f + 1], params)[0], atol=1e-6)


def test_draw_augmentation_ranges_and_probabilities():
    rng = np.random.default_rng(0)
    draws = [pl.draw_augmentation(rng) for _ in range(400)]
    flip_rate = np.mean([d[0] for d in draws])
    jitter_rate = np.mean([d[1] is not None for d in draws])
    assert 0.4 < flip_rate < 0.6 and 0.4 < jitter_rate < 0.6
    for _, p in draws:
        if p is not None:
            assert (
                0.8 <= p.brightness <= 1.2
                and 0.8 <= p.contrast <= 1.2
                and 0.8 <= p.saturation <= 1.2
            )
            assert -0.1 <= p.hue <= 0.1 and sorted(p.order) == [0, 1, 2, 3]


# ----------------------------------------------------------------------------------------------
# Determinism, checkpointable state, epochs, process slices
# ----------------------------------------------------------------------------------------------
def test_same_seed_same_batches_different_seed_different(source):
    a = _take(_make(source, seed=5), 4)
    b = _take(_make(source, seed=5), 4)
    _assert_batches_equal(a, b)
    c = _take(_make(source, seed=6), 4)
    differs = any(
        not np.array_equal(x["index"], y["index"])
        or not np.array_equal(x["images_aug"], y["images_aug"])
        for x, y in zip(a, c)
    )
    assert differs


def test_restore_from_state_gives_the_same_following_batches(source):
    it = iter(_make(source, seed=1))
    _take(it, 3)
    state = it.get_state()
    json.dumps(state)  # the state is stored with the model checkpoint: must be plain data
    following = _take(it, 4)  # crosses the epoch boundary at 5 batches
    restored = iter(_make(source, seed=1))
    restored.set_state(state)
    _assert_batches_equal(following, _take(restored, 4))


@pytest.mark.slow  # four spawned grain workers import numpy, OpenCV and grain: ~35 s on 2 cores
def test_two_workers_restore_and_match_single_process(source):
    single = _take(_make(source, seed=2), 5)
    it = iter(_make(source, seed=2, num_workers=2))
    try:
        first = _take(it, 2)
        state = it.get_state()
        following = _take(it, 3)
    finally:
        it.close()
    _assert_batches_equal(first + following, single)
    restored = iter(_make(source, seed=2, num_workers=2))
    try:
        restored.set_state(state)
        _assert_batches_equal(following, _take(restored, 3))
    finally:
        restored.close()


def test_epoch_without_repeat_drops_remainder():
    src = FakeSource(7)
    batches = list(_make(src, repeat=False, shuffle=False))
    assert [b["index"].tolist() for b in batches] == [[0, 1], [2, 3], [4, 5]]
    shuffled = list(_make(src, repeat=False, shuffle=True))
    assert len(shuffled) == 3 and all(len(b["index"]) == 2 for b in shuffled)
    assert len({int(i) for b in shuffled for i in b["index"]}) == 6


def test_repeat_reshuffles_each_epoch(source):
    batches = _take(_make(source, batch_size=5, augment=False), 4)
    epochs = [np.concatenate([b["index"] for b in batches[e * 2 : e * 2 + 2]]) for e in range(2)]
    assert sorted(epochs[0]) == sorted(epochs[1]) == list(range(10))
    assert not np.array_equal(epochs[0], epochs[1])


def test_process_slices_are_disjoint_and_cover_the_source():
    src = FakeSource(11)
    seen = []
    for p in range(3):
        ds = _make(src, batch_size=1, repeat=False, process_index=p, process_count=3)
        idx = [int(b["index"][0]) for b in ds]
        assert sorted(idx) == list(range(p, 11, 3))
        seen.append(set(idx))
    assert set.union(*seen) == set(range(11))
    assert sum(len(s) for s in seen) == 11


def test_bad_arguments_name_the_problem():
    with pytest.raises(ValueError, match="process_index"):
        _make(FakeSource(4), process_index=2, process_count=2)
    with pytest.raises(ValueError, match="batch_size"):
        _make(FakeSource(3), batch_size=4, repeat=False)


# ----------------------------------------------------------------------------------------------
# Unreadable samples
# ----------------------------------------------------------------------------------------------
def test_unreadable_samples_fail_without_skip():
    with pytest.raises(ValueError, match="skip_unreadable"):
        list(_make(FakeSource(6, unreadable={3}), batch_size=1, repeat=False, shuffle=False))
    with pytest.raises(OSError, match="truncated"):
        list(_make(FakeSource(6, broken={2}), batch_size=1, repeat=False, shuffle=False))


def test_unreadable_samples_are_replaced_and_counted():
    src = FakeSource(8, unreadable={3}, broken={6})
    batches = list(_make(src, batch_size=2, repeat=False, shuffle=False, skip_unreadable=True))
    assert [b["index"].tolist() for b in batches] == [[0, 1], [2, 4], [4, 5], [7, 7]]
    counts = np.concatenate([b["num_unreadable"] for b in batches])
    assert counts.tolist() == [0, 0, 0, 1, 0, 0, 1, 0] and counts.dtype == np.int32
    replaced = batches[1]
    np.testing.assert_array_equal(replaced["images"][1], batches[2]["images"][0])  # same sample 4
    with pytest.raises(RuntimeError, match="consecutive"):
        list(
            _make(
                FakeSource(20, unreadable=set(range(20))),
                batch_size=1,
                repeat=False,
                skip_unreadable=True,
            )
        )


# ----------------------------------------------------------------------------------------------
# Global arrays on a mesh of fake CPU devices
# ----------------------------------------------------------------------------------------------
def test_to_global_shards_leading_axis():
    """runtime.parallel.to_global on the pipeline's batches (it lives beside the mesh code)."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from fmdepth_jax.runtime import parallel

    assert jax.device_count() == 8, "conftest should provide 8 fake CPU devices"
    mesh = jax.make_mesh((8,), ("data",), axis_types=(jax.sharding.AxisType.Explicit,))
    batch = _take(_make(FakeSource(8), batch_size=8), 1)[0]
    arrays = parallel.to_global(batch, mesh)
    assert arrays.keys() == batch.keys()
    for key, arr in arrays.items():
        assert isinstance(arr, jax.Array)
        # Without jax_enable_x64, jax stores the int64 index as int32.
        assert arr.shape == batch[key].shape, key
        assert arr.dtype == jax.dtypes.canonicalize_dtype(batch[key].dtype), key
        assert arr.sharding.is_equivalent_to(NamedSharding(mesh, P("data")), arr.ndim), key
        assert len(arr.addressable_shards) == 8
        for shard in arr.addressable_shards:
            row = shard.index[0].start
            assert shard.data.shape == (1, *batch[key].shape[1:])
            np.testing.assert_array_equal(
                np.asarray(shard.data), batch[key][row : row + 1], err_msg=key
            )
        np.testing.assert_array_equal(np.asarray(arr), batch[key])
    with pytest.raises(ValueError, match="images"):
        parallel.to_global({"images": batch["images"][:4]}, mesh)
    with pytest.raises(ValueError, match="no 'batch' axis"):
        parallel.to_global(batch, mesh, data_axis="batch")


# ----------------------------------------------------------------------------------------------
# The synthetic source of fmdepth_jax/data/synthetic/
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic_source():
    synthetic = pytest.importorskip("fmdepth_jax.data.synthetic")
    # Samples 0 and 1 of this seed have a left and a right target.
    return synthetic.SyntheticSource(
        "train", 4, height=NATIVE_H, width=NATIVE_W, seed=0, right_fraction=0.5
    )


def test_synthetic_source_through_the_pipeline(synthetic_source):
    src = synthetic_source
    F = len(src.frame_ids)
    a = _take(_make(src, seed=3, pose_height=16, pose_width=48), 2)
    _assert_batches_equal(a, _take(_make(src, seed=3, pose_height=16, pose_width=48), 2))
    batch = a[0]
    assert batch["images"].shape == (2, F, H, W, 3) and batch["images"].dtype == np.float32
    assert batch["pose_images_aug"].shape == (2, F, 16, 48, 3)
    assert batch["depth_gt"].shape == (2, H, W) and batch["textureless"].dtype == np.bool_
    sample = src.load(src[int(batch["index"][0])])
    np.testing.assert_allclose(
        batch["K"][0][[0, 1], [0, 1]],
        np.asarray(sample["K_norm"])[[0, 1], [0, 1]] * [W, H],
        rtol=1e-5,
    )


def test_synthetic_nominal_stereo_agrees_with_rendered_geometry(synthetic_source):
    """The nominal stereo_T (from side and flip signs) must point the same way along x as the
    renderer's true target->partner transform (poses_gt of 's'), flipped or not."""
    src = synthetic_source
    assert src.frame_ids[-1] == "s"
    for flip_prob in (0.0, 1.0):
        batches = list(_map(src, shuffle=False, repeat=False, flip_prob=flip_prob, jitter_prob=0.0))
        sides = np.concatenate([b["stereo_T"][:, 0, 3] for b in batches])
        true_x = np.concatenate([b["poses_gt"][:, -1, 0, 3] for b in batches])
        assert set(np.sign(sides * (1 if flip_prob == 0 else -1)).tolist()) == {
            -1.0,
            1.0,
        }  # both sides
        np.testing.assert_array_equal(np.sign(sides), np.sign(true_x))
        np.testing.assert_allclose(np.abs(sides), 0.015, rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# Real KITTI frames (../shared/data/kitti_raw_tiny)
# ----------------------------------------------------------------------------------------------
def test_real_kitti_frames_native_gt_and_stereo_direction(shared_data):
    """Real calibration: the nominal stereo_T points along x the same way as the true target ->
    partner transform from the calibration files, for both sides, flipped or not; native-size
    depth ground truth is passed through untouched (mirrored when flipped)."""
    kitti = pytest.importorskip("fmdepth_jax.data.kitti")
    drive = "2011_09_26/2011_09_26_drive_0023_sync"
    src = kitti.KittiRawSource(shared_data / "kitti_raw_tiny", [f"{drive} 2 l", f"{drive} 3 r"])
    native = [src.load(src[i]) for i in range(2)]
    for flip_prob in (0.0, 1.0):
        batches = list(
            _map(
                src,
                batch_size=1,
                shuffle=False,
                repeat=False,
                keep_gt_native=True,
                flip_prob=flip_prob,
                jitter_prob=0.0,
            )
        )
        assert [int(b["index"][0]) for b in batches] == [0, 1]
        for b, n in zip(batches, native):
            assert b["images"].shape == (1, 4, H, W, 3)
            expected_gt = n["depth_gt"][:, ::-1] if flip_prob else n["depth_gt"]
            np.testing.assert_array_equal(b["depth_gt"][0], expected_gt)
            assert np.sign(b["stereo_T"][0, 0, 3]) == np.sign(b["poses_gt"][0, -1, 0, 3]) != 0
            assert np.sign(b["stereo_T"][0, 0, 3]) == n["side_sign"] * (-1 if flip_prob else 1)
