"""The input pipeline's fast paths give the arrays of the straightforward computation.

Each reference is written out here as the pipeline computed it before it was made faster: numpy
broadcasts for the colour jitter, ``np.mod`` for the hue wrap, a float copy through a reversed
stride for the flip, a separate resize and jitter of the pose inputs, numpy's channel reversal
after ``cv2.imread``. They run on four frames of the shared KITTI drive (colour JPEGs at 375x1242)
when it is there, and always on seeded synthetic frames. The benchmark's own behaviour (its CPU
accounting, its message without the drive) is checked at the end.
"""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from fmdepth_jax.data import pipeline as pl
from fmdepth_jax.data.kitti import formats
from suite_env import ROOT, load_script, subprocess_env

FRAME_IDS = (0, -1, 1, "s")
DRIVE_LINE = "2011_09_26/2011_09_26_drive_0005_sync 0000000010 l"
GREY = np.array([0.2989, 0.587, 0.114], np.float32)
K_NORM = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]], np.float32)
ATOL = 1e-6  # float32 round-off of a different order of the same sums


class NoiseSource:
    """One sample of four seeded frames at 60x200: noise with saturated patches (0 and 255), so
    that clipping and every hue sector are met."""

    frame_ids = FRAME_IDS

    def __len__(self):
        return 1

    def __getitem__(self, i):
        return {"index": int(i)}

    def load(self, record):
        rng = np.random.default_rng(7)
        images = rng.integers(0, 256, (4, 60, 200, 3), dtype=np.uint8)
        images[:, :10, :20] = 255
        images[:, -10:, -20:] = 0
        images[:, 20:30, 50:90] = [250, 10, 5]  # a saturated red: hue near the 0/360 wrap
        return {"images": images, "K_norm": K_NORM, "side_sign": np.float32(-1.0), "index": 0}


@pytest.fixture(scope="module", params=["synthetic", "kitti_drive"])
def case(request):
    """(source, image size, a smaller pose size) on synthetic frames or on the shared drive."""
    if request.param == "synthetic":
        return NoiseSource(), (32, 96), (16, 48)
    from fmdepth_jax.data.kitti import KittiRawSource

    root = request.getfixturevalue("shared_data") / "kitti_raw_0005"
    return KittiRawSource(root, [DRIVE_LINE], frame_ids=FRAME_IDS), (192, 640), (96, 320)


@pytest.fixture(scope="module")
def unit_images(case):
    """float32 [4,H,W,3] in [0,1]: the case's frames area-resized to its image size."""
    source, (h, w), _ = case
    native = source.load(source[0])["images"]
    frames = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in native]
    return np.stack(frames).astype(np.float32) / np.float32(255.0)


# ----------------------------------------------------------------------------------------------
# The reference computations
# ----------------------------------------------------------------------------------------------
def ref_brightness(x, f):
    return np.clip(x * np.float32(f), 0.0, 1.0)


def ref_contrast(x, f):
    mean = (x @ GREY).mean(axis=(-2, -1), keepdims=True)[..., None]
    f = np.float32(f)
    return np.clip(f * x + (1.0 - f) * mean, 0.0, 1.0)


def ref_saturation(x, f):
    grey = (x @ GREY)[..., None]
    f = np.float32(f)
    return np.clip(f * x + (1.0 - f) * grey, 0.0, 1.0)


def ref_hue(x, shift):
    tall = np.ascontiguousarray(x.reshape(-1, x.shape[-2], 3), dtype=np.float32)
    hsv = cv2.cvtColor(tall, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(shift * 360.0), 360.0)
    return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0).reshape(x.shape)


def ref_jitter(x, params):
    ops = (
        lambda y: ref_brightness(y, params.brightness),
        lambda y: ref_contrast(y, params.contrast),
        lambda y: ref_saturation(y, params.saturation),
        lambda y: ref_hue(y, params.hue),
    )
    for i in params.order:
        x = ops[i](x)
    return x


def ref_inputs(native, size, flip, params):
    """float32 [F,h,w,3]: resize (area when shrinking), convert, flip the float copy, jitter."""
    h, w = size
    x = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in native])
    x = x.astype(np.float32) / np.float32(255.0)
    if flip:
        x = np.ascontiguousarray(x[:, :, ::-1])
    return x, (ref_jitter(x, params) if params is not None else x)


PARAMS = pl.JitterParams(
    brightness=1.17, contrast=0.84, saturation=1.19, hue=0.09, order=(3, 1, 0, 2)
)


# ----------------------------------------------------------------------------------------------
# Colour jitter
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [0.8, 0.93, 1.2])
def test_brightness_contrast_saturation_match_the_numpy_formulas(unit_images, factor):
    x = unit_images
    for fast, ref in (
        (pl.adjust_brightness, ref_brightness),
        (pl.adjust_contrast, ref_contrast),
        (pl.adjust_saturation, ref_saturation),
    ):
        got = fast(x, factor)
        assert got.dtype == np.float32 and got.shape == x.shape
        np.testing.assert_allclose(got, ref(x, factor), rtol=0, atol=ATOL, err_msg=fast.__name__)


@pytest.mark.parametrize("shift", [-0.5, -0.1, -0.004, 0.0, 0.05, 0.1, 0.5])
def test_hue_wrap_matches_np_mod(unit_images, shift):
    """Shifts of both signs push hues past 0 and 360 (the saturated red sits next to the wrap)."""
    np.testing.assert_allclose(
        pl.adjust_hue(unit_images, shift), ref_hue(unit_images, shift), rtol=0, atol=ATOL
    )


def test_contrast_uses_each_frames_own_mean(unit_images):
    """A frame darkened to half keeps its own (halved) mean: the blend of frame 0 is unchanged."""
    x = unit_images[:2].copy()
    x[1] *= 0.5
    both = pl.adjust_contrast(x, 0.8)
    np.testing.assert_allclose(both[0], pl.adjust_contrast(x[:1], 0.8)[0], rtol=0, atol=ATOL)
    np.testing.assert_allclose(both, ref_contrast(x, 0.8), rtol=0, atol=ATOL)


def test_color_jitter_matches_reference_and_leaves_its_input(unit_images):
    before = unit_images.copy()
    got = pl.color_jitter(unit_images, PARAMS)
    np.testing.assert_array_equal(unit_images, before)
    assert not np.shares_memory(got, unit_images)
    np.testing.assert_allclose(got, ref_jitter(unit_images, PARAMS), rtol=0, atol=ATOL)


# ----------------------------------------------------------------------------------------------
# Flip, conversion, pose inputs
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flip", [False, True])
def test_flip_then_convert_equals_convert_then_flip(case, flip):
    source = case[0]
    frames = source.load(source[0])["images"]
    expected = frames.astype(np.float32) / np.float32(255.0)
    if flip:
        expected = np.ascontiguousarray(expected[:, :, ::-1])
    got = pl.unit_frames(frames, flip)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("params", [None, PARAMS], ids=["plain", "jittered"])
@pytest.mark.parametrize("pose", ["same_size", "smaller"])
def test_sample_entry_equals_separate_resize_and_jitter(case, flip, params, pose):
    """The batch entry's images, inputs and pose inputs equal resizing, converting, flipping and
    jittering each of them on its own, whether the pose inputs reuse the images or not."""
    source, size, smaller = case
    pose_size = size if pose == "same_size" else smaller
    element = pl.LoadAndResize(source, *size, *pose_size).map(0)
    assert ("pose_images" in element) == (pose == "smaller")
    entry = pl.finalize_sample(element, flip, params)
    native = source.load(source[0])["images"]
    images, images_aug = ref_inputs(native, size, flip, params)
    _, pose_aug = ref_inputs(native, pose_size, flip, params)
    np.testing.assert_array_equal(entry["images"], images)
    np.testing.assert_allclose(entry["images_aug"], images_aug, rtol=0, atol=ATOL)
    assert entry["pose_images_aug"].shape == (4, *pose_size, 3)
    np.testing.assert_allclose(entry["pose_images_aug"], pose_aug, rtol=0, atol=ATOL)
    expected_cx = size[1] - 1 - element["K"][0, 2] if flip else element["K"][0, 2]
    assert entry["K"][0, 2] == pytest.approx(expected_cx)


def test_shared_per_sample_arrays_stack_once():
    """Keys holding the very same array in every sample share one stacked array; keys with equal
    but distinct arrays get arrays of their own; every value is the plain np.stack."""
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(3):
        a = rng.random((2, 4, 5, 3), dtype=np.float32)
        samples.append({"images": a, "images_aug": a, "pose_images_aug": a.copy(), "flip": 1.0})
    batch = pl.stack_batch(samples)
    for key in samples[0]:
        np.testing.assert_array_equal(batch[key], np.stack([s[key] for s in samples]))
    assert batch["images_aug"] is batch["images"]
    assert not np.shares_memory(batch["pose_images_aug"], batch["images"])


def test_pose_inputs_at_the_image_size_are_the_jittered_images():
    """Through the pipeline, every draw: the pose inputs are the network inputs, and the jitter
    (probability 1) did reach them."""
    opts = dict(batch_size=1, shuffle=False, num_epochs=6, jitter_prob=1.0)
    ds = pl.make_map_dataset(NoiseSource(), pl.PipelineOptions(32, 96, 32, 96, **opts))
    for i in range(6):
        batch = ds[i]
        np.testing.assert_array_equal(batch["pose_images_aug"], batch["images_aug"])
        assert not np.allclose(batch["images_aug"], batch["images"], atol=1e-3)


# ----------------------------------------------------------------------------------------------
# Decoding and OpenCV's threads
# ----------------------------------------------------------------------------------------------
def _old_read_rgb(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(image[:, :, :3][:, :, ::-1])


def test_read_rgb_equals_numpy_channel_reversal_on_pngs(tmp_path):
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    bgra = np.concatenate([bgr, rng.integers(0, 256, (20, 30, 1), dtype=np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "bgr.png"), bgr)
    cv2.imwrite(str(tmp_path / "bgra.png"), bgra)
    for name in ("bgr.png", "bgra.png"):
        got = formats.read_rgb(tmp_path / name)
        assert got.flags.c_contiguous
        np.testing.assert_array_equal(got, bgr[:, :, ::-1])
        np.testing.assert_array_equal(got, _old_read_rgb(tmp_path / name))
        # half-size decoding is for JPEGs: a PNG comes at its full size whatever is asked
        got = formats.read_rgb(tmp_path / name, half_size_jpeg=True)
        np.testing.assert_array_equal(got, bgr[:, :, ::-1])


def test_read_rgb_equals_numpy_channel_reversal_on_drive_jpegs(shared_data):
    drive = shared_data / "kitti_raw_0005" / DRIVE_LINE.split()[0]
    for cam in ("image_02", "image_03"):
        path = drive / cam / "data" / "0000000010.jpg"
        got = formats.read_rgb(path)
        assert got.shape == (375, 1242, 3) and got.flags.c_contiguous
        np.testing.assert_array_equal(got, _old_read_rgb(path))


def test_half_size_decoding_of_a_drive_jpeg(shared_data):
    path = shared_data / "kitti_raw_0005" / DRIVE_LINE.split()[0] / "image_02/data/0000000010.jpg"
    got = formats.read_rgb(path, half_size_jpeg=True)
    assert got.shape == (188, 621, 3)  # ceil(375 / 2), ceil(1242 / 2)
    np.testing.assert_array_equal(got, cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_2)[..., ::-1])


def test_half_size_frames_keep_the_native_geometry_and_depth(shared_data):
    """A scored frame (it has a Velodyne scan): intrinsics, depth and poses are those of the full
    decode; a size above half the native one decodes in full."""
    from fmdepth_jax.data.kitti import KittiRawSource

    line = "2011_09_26/2011_09_26_drive_0005_sync 0000000096 l"
    source = KittiRawSource(shared_data / "kitti_raw_0005", [line], frame_ids=FRAME_IDS)
    record = source[0]
    full = source.load(record)
    half = source.load(record, shrink_to=(96, 320))
    assert half["images"].shape == (4, 188, 621, 3)
    assert full["depth_gt"].shape == (375, 1242) and (full["depth_gt"] > 0).sum() > 1000
    for key in ("K_norm", "depth_gt", "poses_gt", "side_sign"):
        np.testing.assert_array_equal(half[key], full[key], err_msg=key)
    np.testing.assert_array_equal(
        source.load(record, shrink_to=(192, 640))["images"], full["images"]
    )


def test_half_size_decoding_is_closer_to_the_full_decode_than_bilinear_is(case):
    """At 96x320 the half-size decode's frames, area-resized, differ from the full path's by no more
    than bilinear resizing differs from area resizing of the same frames (mean and max); where it
    does not apply (synthetic frames, or 192x640 from 375x1242) the option changes nothing."""
    source = case[0]
    sizes = [(96, 320), (192, 640)] if not isinstance(source, NoiseSource) else [(32, 96)]
    for h, w in sizes:
        on = pl.LoadAndResize(source, h, w, h, w, half_size_jpeg=True).map(0)["images"]
        off = pl.LoadAndResize(source, h, w, h, w).map(0)["images"]
        if (h, w) != (96, 320):
            np.testing.assert_array_equal(on, off)
            continue
        reduced = [
            cv2.imread(p, cv2.IMREAD_REDUCED_COLOR_2)[..., ::-1] for p in source[0]["image_paths"]
        ]
        expected = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in reduced])
        np.testing.assert_array_equal(on, expected)
        native = source.load(source[0])["images"]
        bilinear = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) for f in native])
        d_half = np.abs(on.astype(np.float32) - off) / 255
        d_bilinear = np.abs(bilinear.astype(np.float32) - off) / 255
        assert 0 < d_half.mean() <= d_bilinear.mean() and d_half.max() <= d_bilinear.max()


def test_opencv_threads_are_set_where_samples_are_read():
    previous = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        pl.make_dataset(NoiseSource(), pl.PipelineOptions(32, 96, 32, 96, batch_size=1))
        assert cv2.getNumThreads() == pl.OPENCV_THREADS == 1
        cv2.setNumThreads(2)
        pl._worker_init(0, 2, opencv_threads=1)  # what each grain worker runs at start-up
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(previous)


# ----------------------------------------------------------------------------------------------
# The benchmark
# ----------------------------------------------------------------------------------------------
def test_bench_counts_the_cpu_of_live_children():
    bench = load_script("bench_input_pipeline", ROOT / "bench" / "input_pipeline.py")
    busy = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.6: pass\nprint(1)\ntime.sleep(30)"
    before = bench.tree_cpu_seconds()
    child = subprocess.Popen([sys.executable, "-c", busy], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "1"  # the child has burnt its CPU and still lives
        assert bench.tree_cpu_seconds() - before >= 0.4
    finally:
        child.kill()
        child.wait()


def test_bench_without_the_drive_says_where_it_looked(tmp_path):
    missing = tmp_path / "nothing_here"
    result = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "input_pipeline.py")],
        env=subprocess_env(FMDEPTH_SHARED_DATA=str(missing)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert str(missing / "kitti_raw_0005") in lines[0] and "FMDEPTH_SHARED_DATA" in lines[0]
