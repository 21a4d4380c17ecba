"""Own footage (fmdepth_jax/data/video/, configs/video.py): the 7 real KITTI raw frames written into
an MP4 and into a folder with other names, the 11 greyscale odometry frames as a second sequence.

Intrinsics given each way must agree with KITTI's calibration carried through the crop and resize
(worked by hand below); every kind of unusable frame is dropped with a count or stops with an error
naming the file; one slow test trains, evaluates and predicts through the entry points.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from fmdepth_jax import config_base
from fmdepth_jax.data import make_source, video
from fmdepth_jax.data.video.source import _SOURCES
from fmdepth_jax.runtime import errors
from suite_env import subprocess_env

ROOT = pathlib.Path(__file__).resolve().parents[1]
RAW_DRIVE = "kitti_raw_tiny/2011_09_26/2011_09_26_drive_0023_sync"
HEIGHT, WIDTH = (
    64,
    192,
)  # the KITTI frames (1242x375, aspect 3.31) are wider: fit "crop" cuts columns


def _config(root, cache, **data):
    config = config_base.load_config("configs/video.py:tiny")
    config.data.root = str(root)
    config.data.cache_dir = str(cache)
    config.data.height, config.data.width = HEIGHT, WIDTH
    config.data.pose_height, config.data.pose_width = HEIGHT, WIDTH
    for key, value in data.items():
        config.data[key] = value
    return config


def _source(config, split="train"):
    _SOURCES.clear()  # each test builds its own (the cache on disk is what is shared)
    return make_source(config.data, split, gt_root=str(config.eval.gt_root))


@pytest.fixture(scope="module")
def footage(shared_data, tmp_path_factory):
    """kitti.mp4 (7 frames), frames/ (the same 7 PNGs named shot_1, shot_4, ... shot_19: natural order
    differs from text order), odom/ (11 greyscale frames with the benchmark's calib.txt), the lidar
    depth of the 7 frames as 16-bit PNGs, and the calibration."""
    from fmdepth_jax.data import kitti

    base = tmp_path_factory.mktemp("video")
    drive = shared_data / RAW_DRIVE
    pngs = sorted((drive / "image_02" / "data").glob("*.png"))
    frames = base / "frames"
    frames.mkdir()
    names = [f"shot_{1 + 3 * i}" for i in range(len(pngs))]
    for name, png in zip(names, pngs):
        shutil.copy(png, frames / f"{name}.png")
    first = cv2.imread(str(pngs[0]))
    mp4 = base / "kitti.mp4"
    writer = cv2.VideoWriter(
        str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (first.shape[1], first.shape[0])
    )
    assert writer.isOpened()
    for png in pngs:
        writer.write(cv2.imread(str(png)))
    writer.release()
    mp4_hw = (
        cv2.VideoCapture(str(mp4)).read()[1].shape[:2]
    )  # the MPEG-4 encoder rounds odd sizes down
    odom = base / "odom"
    shutil.copytree(shared_data / "kitti_odom_sample" / "00" / "image_0", odom)
    shutil.copy(shared_data / "kitti_odom_sample" / "00" / "calib.txt", odom / "calib.txt")
    gt = base / "gt"
    gt.mkdir()
    for name, png in zip(names, pngs):
        lidar = np.load(drive / "proj_depth" / "velodyne" / "image_02" / f"{png.stem}.npz")[
            "velodyne_depth"
        ]
        assert cv2.imwrite(str(gt / f"{name}.png"), np.round(lidar * 256).astype(np.uint16))
    calib = kitti.load_raw_calibration(shared_data / "kitti_raw_tiny" / "2011_09_26")
    P2, P3 = calib.P_rect[2], calib.P_rect[3]
    return dict(
        base=base,
        frames=frames,
        names=names,
        mp4=mp4,
        mp4_hw=mp4_hw,
        odom=odom,
        gt=gt,
        drive=drive,
        pngs=pngs,
        K=P2[:3, :3],
        baseline=float((P2[0, 3] - P3[0, 3]) / P2[0, 0]),
        cache=base / "cache",
        hw=first.shape[:2],
    )


def _expected_k_norm(K: np.ndarray, source_hw, out_hw=(HEIGHT, WIDTH)) -> np.ndarray:
    """The crop fit by hand: scale so the frame covers out_hw, cut the excess columns evenly."""
    (h0, w0), (h, w) = source_hw, out_hw
    s = max(h / h0, w / w0)
    sy, sx = (h / h0, round(w0 * s) / w0) if s == h / h0 else (round(h0 * s) / h0, w / w0)
    ox, oy = (round(w0 * sx) - w) // 2, (round(h0 * sy) - h) // 2
    fx, fy, cx, cy = K[0, 0] * sx, K[1, 1] * sy, K[0, 2] * sx - ox, K[1, 2] * sy - oy
    return np.array([[fx / w, 0, cx / w], [0, fy / h, cy / h], [0, 0, 1]])


# ----------------------------------------------------------------------------------------------
# Intrinsics, each way
# ----------------------------------------------------------------------------------------------
def test_intrinsics_each_way_agree_with_the_calibration(footage, tmp_path):
    K, (h0, w0) = footage["K"], footage["hw"]
    expected = _expected_k_norm(K, (h0, w0))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ways = {
        "pixels": dict(intrinsics=f"{fx},{fy},{cx},{cy}"),
        "normalised": dict(intrinsics=f"{fx / w0},{fy / h0},{cx / w0},{cy / h0}"),
    }
    for way, fields in ways.items():
        source = _source(_config(footage["frames"], footage["cache"], **fields))
        got = source.load(source[0])["K_norm"]
        np.testing.assert_allclose(got, expected, rtol=1e-5, err_msg=way)
        assert source.sequences[0].intrinsics_from.startswith("data.intrinsics")
    # Files beside the frames: a plain 3x3 matrix, and KITTI's calib_cam_to_cam.txt as calib.txt
    # (its P_rect_02 line is the one read; it also holds K_00, P_rect_00 and others).
    for name, text in (
        ("intrinsics.txt", "\n".join(" ".join(f"{v:.9g}" for v in row) for row in K)),
        ("calib.txt", (footage["drive"].parent / "calib_cam_to_cam.txt").read_text()),
    ):
        folder = tmp_path / name.split(".")[0]
        shutil.copytree(footage["frames"], folder)
        (folder / name).write_text(text)
        source = _source(_config(folder, footage["cache"]))
        np.testing.assert_allclose(
            source.load(source[0])["K_norm"], expected, rtol=1e-5, err_msg=name
        )
        assert source.sequences[0].intrinsics_from == str(folder / name)
    # The video, whose frames have 374 rows (the encoder rounds 375 down): the calibration through its size.
    source = _source(_config(footage["mp4"], footage["cache"], intrinsics=f"{fx},{fy},{cx},{cy}"))
    np.testing.assert_allclose(
        source.load(source[0])["K_norm"], _expected_k_norm(K, footage["mp4_hw"]), rtol=1e-5
    )


def test_field_of_view_is_a_guess_with_a_warning(footage):
    K, (h0, w0) = footage["K"], footage["hw"]
    fov = math.degrees(2 * math.atan(w0 / 2 / K[0, 0]))  # KITTI's horizontal field of view, 81.7°
    with pytest.warns(UserWarning, match="a guess"):
        source = _source(_config(footage["frames"], footage["cache"], fov_deg=fov))
    got, expected = source.load(source[0])["K_norm"], _expected_k_norm(K, (h0, w0))
    np.testing.assert_allclose(got[0, 0], expected[0, 0], rtol=1e-5)  # the focal length it implies
    # Square pixels, up to the whole-pixel rounding of the resized width (212 for 211.97).
    np.testing.assert_allclose(got[1, 1] * HEIGHT, got[0, 0] * WIDTH, rtol=3e-4)


def test_missing_intrinsics_lists_the_three_ways(footage):
    with pytest.raises(errors.ConfigError) as caught:
        _source(_config(footage["frames"], footage["cache"]))
    message = str(caught.value)
    assert "data.intrinsics=fx,fy,cx,cy" in message and "intrinsics.txt or calib.txt" in message
    assert "data.fov_deg" in message and "frames" in message


def test_bad_intrinsics_settings_are_config_errors(footage, tmp_path):
    config = _config(footage["frames"], footage["cache"], intrinsics="721,721,600")
    assert any("data.intrinsics='721,721,600'" in p for p in config_base.config_problems(config))
    bad = tmp_path / "intrinsics.txt"
    bad.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(errors.DataError, match="intrinsics file .*6 numbers"):
        video.read_intrinsics_file(bad)


# ----------------------------------------------------------------------------------------------
# Geometry: crop, fit, and the intrinsics that follow
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fit", ["crop", "pad", "stretch"])
def test_geometry_moves_pixels_where_the_intrinsics_say(fit):
    """An image whose value at each pixel is its own column (row) coordinate: after the cut and fit,
    the value at network pixel u is the original coordinate that transform_intrinsics maps to u."""
    h0, w0, crop = 120, 300, (10, 20, 6, 14)
    rows, cols = np.mgrid[0:h0, 0:w0].astype(np.float32)
    geometry = video.plan_geometry((h0, w0), crop, (64, 96), fit)
    got_cols = video.apply_geometry(cols, geometry)
    got_rows = video.apply_geometry(rows, geometry)
    K = np.array([[200.0, 0, 150.0], [0, 200.0, 60.0], [0, 0, 1]])
    K_net = video.transform_intrinsics(K, geometry)
    # The principal point (150, 60) of the original lands at K_net's (cx, cy): read there.
    u, v = K_net[0, 2], K_net[1, 2]
    assert abs(np.interp(u, np.arange(96), got_cols[int(round(v))]) - 150.0) < 1.0
    assert abs(np.interp(v, np.arange(64), got_rows[:, int(round(u))]) - 60.0) < 1.0
    # The focal length scales with the columns' spacing.
    spacing = np.median(np.diff(got_cols[32, 20:70]))
    np.testing.assert_allclose(K_net[0, 0], 200.0 / spacing, rtol=0.02)
    if fit == "pad":
        assert np.all(got_cols[0] == 0) or np.all(got_cols[:, 0] == 0)  # the bars are black
    # Depth mapped back onto the original frame: constant depth stays constant where the network
    # saw the frame and is 0 where it did not (the cut margins always).
    back = video.restore_geometry(np.full((64, 96), 5.0, np.float32), geometry)
    assert (
        back.shape == (h0, w0)
        and np.all(back[: crop[0]] == 0)
        and np.all(back[:, w0 - crop[3] :] == 0)
    )
    assert np.allclose(back[back > 0], 5.0, rtol=1e-5) and np.count_nonzero(back) > 0.3 * h0 * w0


def test_any_multiple_of_32_and_aspect_kept(footage):
    for h, w in ((96, 160), (224, 416)):  # not multiples of 64
        config = _config(
            footage["frames"],
            footage["cache"],
            intrinsics="721.5,721.5,609.6,172.9",
            height=h,
            width=w,
            pose_height=h,
            pose_width=w,
        )
        assert config_base.config_problems(config) == []
        sample = _source(config).load(_source(config)[0])
        assert sample["images"].shape == (3, h, w, 3)
        # Aspect kept: a circle would stay a circle, i.e. the two axes are scaled alike.
        k = sample["K_norm"]
        np.testing.assert_allclose(k[0, 0] * w, k[1, 1] * h, rtol=0.01)
    config = _config(footage["frames"], footage["cache"], height=80)
    assert any("data.height=80" in p for p in config_base.config_problems(config))


# ----------------------------------------------------------------------------------------------
# Sequences, splits, stride
# ----------------------------------------------------------------------------------------------
def test_two_sequences_are_never_bridged_and_stride_picks_neighbours(footage, tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(footage["mp4"], root / "a_kitti.mp4")
    shutil.copytree(footage["odom"], root / "b_odom")
    (root / "intrinsics.txt").write_text("718.856 0 607.1928\n0 718.856 185.2157\n0 0 1\n")
    config = _config(root, footage["cache"], frame_stride=2, val_fraction=0.0)
    source = _source(config)
    assert [s.prepared.name for s in source.sequences] == ["a_kitti.mp4", "b_odom"]
    # b_odom's calib.txt (P0) wins over the root's intrinsics.txt for its frames; a_kitti uses the root's.
    assert source.sequences[1].intrinsics_from.endswith("calib.txt")
    assert source.sequences[0].intrinsics_from.endswith("intrinsics.txt")
    # Stride 2 and frames (0, -1, 1): targets 2..4 of the 7-frame video and 2..8 of the 11 odometry frames.
    positions = {0: [], 1: []}
    for i in range(len(source)):
        record = source[i]
        positions[record["sequence"]].append(record["position"])
        sample = source.load(record)
        frames = video.open_frames(source.sequences[record["sequence"]].prepared)
        for k, offset in enumerate((0, -2, 2)):
            np.testing.assert_array_equal(sample["images"][k], frames[record["position"] + offset])
    assert positions == {0: [2, 3, 4], 1: [2, 3, 4, 5, 6, 7, 8]}
    # The greyscale frames come out as three equal channels.
    odom = source.load(source[3])["images"]
    assert np.array_equal(odom[..., 0], odom[..., 1])
    # A network frame equals the original frame put through the geometry by hand.
    original = cv2.cvtColor(cv2.imread(str(footage["odom"] / "000002.png")), cv2.COLOR_BGR2RGB)
    geometry = video.plan_geometry(original.shape[:2], (0, 0, 0, 0), (HEIGHT, WIDTH), "crop")
    np.testing.assert_array_equal(
        source.load(source[3])["images"][0], video.apply_geometry(original, geometry)
    )


def test_validation_part_is_the_end_of_each_sequence(footage):
    config = _config(footage["odom"], footage["cache"], val_fraction=0.3)
    train, val = _source(config, "train"), _source(config, "val")
    train_pos = [train[i]["position"] for i in range(len(train))]
    val_pos = [val[i]["position"] for i in range(len(val))]
    # 11 frames, the last ceil(3.3) = 4 held out: training windows 0..6, validation windows 7..10.
    assert train_pos == [1, 2, 3, 4, 5] and val_pos == [8, 9]
    assert _source(config, "test").targets == val.targets
    config.data.val_fraction = 0.0
    with pytest.raises(FileNotFoundError, match="no validation part"):
        _source(config, "val")


def test_frame_folder_is_in_natural_order(footage):
    seq = video.find_sequences(footage["frames"])[0]
    assert [p.stem for p in seq.frames] == footage["names"]  # shot_1, shot_4, ..., shot_10, ...


# ----------------------------------------------------------------------------------------------
# Frames that are not usable
# ----------------------------------------------------------------------------------------------
def _folder_of(footage, tmp_path, name, count=7):
    folder = tmp_path / name
    folder.mkdir()
    for png in footage["pngs"][:count]:
        shutil.copy(png, folder / png.name)
    (folder / "calib.txt").write_text(
        (footage["drive"].parent / "calib_cam_to_cam.txt").read_text()
    )
    return folder


def test_unreadable_frame_is_dropped_counted_and_splits_the_sequence(footage, tmp_path, capsys):
    folder = _folder_of(footage, tmp_path, "corrupt")
    (folder / "0000000003.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    source = _source(_config(folder, footage["cache"], val_fraction=0.0))
    report = capsys.readouterr().out
    assert "1 unreadable frames" in report and "0000000003" in report
    assert source.report["dropped_frames"]["unreadable"] == 1
    # Frames 0-2 and 4-6 are two segments: targets 1 and 5 (by name), none whose window spans frame 3.
    assert [source[i]["name"] for i in range(len(source))] == ["0000000001", "0000000005"]


def test_frame_of_another_size_is_dropped(footage, tmp_path):
    folder = _folder_of(footage, tmp_path, "sizes")
    image = cv2.imread(str(folder / "0000000005.png"))
    cv2.imwrite(str(folder / "0000000005.png"), cv2.resize(image, (640, 192)))
    source = _source(_config(folder, footage["cache"], val_fraction=0.0))
    assert source.report["dropped_frames"]["other size"] == 1
    assert "192x640" in source.sequences[0].prepared.dropped["other size"][0]
    assert [source[i]["name"] for i in range(len(source))] == [
        "0000000001",
        "0000000002",
        "0000000003",
    ]


def test_static_camera_targets_are_dropped(footage, tmp_path):
    folder = _folder_of(footage, tmp_path, "static", count=4)
    for k in range(
        4, 8
    ):  # the camera stops: frame 3 repeated (with a little noise, as a sensor gives)
        image = cv2.imread(str(folder / "0000000003.png")).astype(np.int16)
        noise = np.random.default_rng(k).integers(-2, 3, image.shape)
        cv2.imwrite(str(folder / f"{k:010d}.png"), np.clip(image + noise, 0, 255).astype(np.uint8))
    source = _source(_config(folder, footage["cache"], val_fraction=0.0))
    # Targets 1, 2 move; 3..6 have a static neighbour (3 -> 4 is the stop).
    assert [source[i]["name"] for i in range(len(source))] == ["0000000001", "0000000002"]
    assert source.report["dropped_targets"]["static"] == 4
    config = _config(folder, footage["cache"], val_fraction=0.0, static_threshold=0.0)
    assert len(_source(config)) == 6  # the check off keeps them


def test_all_static_or_too_short_is_an_error_saying_why(footage, tmp_path):
    short = _folder_of(footage, tmp_path, "short", count=2)
    with pytest.raises(
        errors.DataError, match=r"shorter than the 3-frame window: short \(2 frames\)"
    ):
        _source(_config(short, footage["cache"]))
    frozen = tmp_path / "frozen"
    frozen.mkdir()
    for k in range(5):
        shutil.copy(footage["pngs"][0], frozen / f"{k}.png")
    (frozen / "calib.txt").write_text(
        (footage["drive"].parent / "calib_cam_to_cam.txt").read_text()
    )
    with pytest.raises(errors.DataError, match="3 static targets"):
        _source(_config(frozen, footage["cache"], val_fraction=0.0))


def test_video_that_cannot_be_decoded_names_the_file(footage, tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video" * 10)
    with pytest.raises(errors.DataError, match=str(broken)):
        _source(_config(broken, footage["cache"], intrinsics="700,700,600,180"))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no frames here")
    with pytest.raises(errors.DataError, match="holds no frames"):
        _source(_config(empty, footage["cache"]))
    with pytest.raises(errors.DataError, match="does not exist"):
        _source(_config(tmp_path / "nowhere", footage["cache"]))


def test_cache_is_reused_and_an_interrupted_one_is_never_read(footage, tmp_path):
    cache = tmp_path / "cache"
    seq = video.find_sequences(footage["frames"])[0]
    first = video.prepare_sequence(seq, (HEIGHT, WIDTH), cache_dir=cache)
    stamp = first.frames_file.stat().st_mtime_ns
    again = video.prepare_sequence(seq, (HEIGHT, WIDTH), cache_dir=cache)
    assert again.frames_file.stat().st_mtime_ns == stamp and again.names == first.names
    # A truncated frames file (a crash while copying a cache) is prepared again, not read.
    with open(first.frames_file, "r+b") as f:
        f.truncate(100)
    redone = video.prepare_sequence(seq, (HEIGHT, WIDTH), cache_dir=cache)
    assert redone.frames_file.stat().st_size == 7 * HEIGHT * WIDTH * 3
    np.testing.assert_array_equal(video.open_frames(redone)[2], video.open_frames(again)[2])


# ----------------------------------------------------------------------------------------------
# Ground truth and stereo
# ----------------------------------------------------------------------------------------------
def test_ground_truth_png_follows_the_frames_geometry(footage):
    config = _config(
        footage["frames"], footage["cache"], val_fraction=0.3, intrinsics="721.5,721.5,609.6,172.9"
    )
    config.eval.gt_root = str(footage["gt"])
    source = _source(config, "test")
    record = source[0]
    depth = source.load(record)["depth_gt"]
    lidar = np.load(
        footage["drive"]
        / "proj_depth"
        / "velodyne"
        / "image_02"
        / f"{footage['pngs'][footage['names'].index(record['name'])].stem}.npz"
    )["velodyne_depth"]
    expected = video.apply_geometry(lidar, source.geometry[0], nearest=True)
    assert depth.shape == (HEIGHT, WIDTH)
    np.testing.assert_allclose(depth, expected, atol=1 / 256)  # the png's resolution
    assert 0.01 < np.mean(depth > 0) < 0.2


def test_stereo_partner_and_metric_scale(footage, tmp_path):
    right = tmp_path / "right"
    right.mkdir()
    for name, png in zip(
        footage["names"], sorted((footage["drive"] / "image_03" / "data").glob("*.png"))
    ):
        shutil.copy(png, right / f"{name}.png")
    config = _config(
        footage["frames"],
        footage["cache"],
        frame_ids=(0, -1, 1, "s"),
        stereo_root=str(right),
        stereo_baseline=footage["baseline"],
        intrinsics="721.5,721.5,609.6,172.9",
    )
    assert config_base.config_problems(config) == []
    source = _source(config)
    sample = source.load(source[0])
    partner = cv2.cvtColor(cv2.imread(str(right / f"{source[0]['name']}.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(
        sample["images"][3], video.apply_geometry(partner, source.geometry[0])
    )
    # KITTI's 0.533 m baseline over the nominal 0.015: the 35.5 that the usual 36 rounds.
    assert abs(config_base.stereo_scale(config) - footage["baseline"] / 0.015) < 1e-9
    assert 35.0 < config_base.stereo_scale(config) < 36.0
    config.data.stereo_baseline = 0.0
    assert any("data.stereo_baseline" in p for p in config_base.config_problems(config))


# ----------------------------------------------------------------------------------------------
# Through the entry points
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_train_evaluate_predict_on_two_real_sequences(footage, tmp_path):
    """train.py on the MP4 and the odometry frames; evaluate.py with and without ground truth;
    predict.py on the MP4 (depth maps and the disparity movie)."""
    root = tmp_path / "root"
    root.mkdir()
    shutil.copytree(footage["frames"], root / "kitti")
    (root / "kitti" / "intrinsics.txt").write_text(
        "721.5377 0 609.5593\n0 721.5377 172.854\n0 0 1\n"
    )
    shutil.copytree(footage["odom"], root / "odom")
    workdir = tmp_path / "run"
    common = [
        "--config=configs/video.py:tiny",
        f"--config.data.root={root}",
        f"--config.data.cache_dir={footage['cache']}",
        "--config.num_devices=1",
    ]
    proc = subprocess.run(
        [
            sys.executable,
            "train.py",
            *common,
            "--config.data.val_fraction=0.3",
            f"--workdir={workdir}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "2 sequence(s), 18 frames" in proc.stdout and "kitti (frames, 375x1242)" in proc.stdout
    assert (
        "Self-supervised loss on the" in proc.stdout and (workdir / "depth_examples.png").is_file()
    )
    results = json.loads((workdir / "results.json").read_text())
    assert np.isfinite(results["self_supervised"]["total"]) and results["ground_truth"] == "none"

    gt = tmp_path / "gt"
    shutil.copytree(footage["gt"], gt / "kitti")
    # The odometry frames have no depth: the test split is the whole kitti sequence alone.
    proc = subprocess.run(
        [
            sys.executable,
            "evaluate.py",
            *common,
            f"--checkpoint={workdir}",
            f"--workdir={tmp_path / 'eval'}",
            f"--config.eval.gt_root={gt}",
            "--config.data.val_fraction=0.0",
            "--config.data.val_sequences=('kitti',)",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "| model (median scaling) |" in proc.stdout and "depth maps of" in proc.stdout

    out = tmp_path / "predicted"
    proc = subprocess.run(
        [
            sys.executable,
            "predict.py",
            f"--checkpoint={workdir}",
            str(footage["mp4"]),
            f"--out={out}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    movie = cv2.VideoCapture(str(out / "kitti_disp.mp4"))
    assert int(movie.get(cv2.CAP_PROP_FRAME_COUNT)) == 7
    ok, frame = movie.read()
    assert ok and frame.shape == (
        2 * 64,
        96,
        3,
    )  # the tiny config's 64x96: input above, disparity below
    assert np.load(out / "kitti_000003.npy").shape == (64, 96)


def test_held_out_part_without_a_window_turns_validation_off(footage, tmp_path):
    # 7 frames, the last one held out: no 3-frame window fits in it. Training keeps its targets;
    # the validation split is "absent" (training warns and goes on), not an error that stops it.
    config = _config(
        footage["frames"], footage["cache"], intrinsics="721.5,721.5,609.6,172.9", val_fraction=0.1
    )
    assert len(_source(config, "train")) == 4
    with pytest.raises(video.NoHeldOutTargets, match="raise data.val_fraction"):
        _source(config, "val")
    assert issubclass(video.NoHeldOutTargets, FileNotFoundError)


def test_intrinsics_no_camera_has_are_refused(footage):
    for bad in (
        "721.5,721.5,2000,172.9",
        "4.5,4.5,0.5,0.5",
    ):  # cx off the frame; normalised >= 4 read as pixels
        with pytest.raises(errors.ConfigError, match="cannot be a camera"):
            _source(_config(footage["frames"], footage["cache"], intrinsics=bad))


def test_stereo_root_inside_the_root_is_not_a_sequence_and_gt_inside_is_refused(footage, tmp_path):
    root = tmp_path / "rig"
    shutil.copytree(footage["frames"], root / "left")
    shutil.copytree(footage["frames"], root / "right")
    config = _config(root / "left", footage["cache"], intrinsics="721.5,721.5,609.6,172.9")
    config.data.root = str(root)
    config.data.stereo_root = str(root / "right")
    assert [s.name for s in video.find_sequences(root, exclude=(root / "right",))] == ["left"]
    config.eval.gt_root = str(root / "depth")
    with pytest.raises(errors.ConfigError, match="lies inside data.root"):
        _source(config, "test")
