"""KITTI readers against real data (../shared/data, see PROVENANCE.md) and hand-made broken files.

Expectations come from the calibration files themselves (numbers read off by hand), independent
numpy projections / reprojections written here, and photometric consistency of real images.
"""

import datetime
import logging
import pathlib

import cv2
import numpy as np
import pytest

from fmdepth_jax.data import kitti

DRIVE = "2011_09_26/2011_09_26_drive_0023_sync"


# ----------------------------------------------------------------------------------------------
# helpers (independent of the module under test)
# ----------------------------------------------------------------------------------------------


def sparse_warp_l1(target, source, depth, K, T):
    """Mean L1 (RGB in [0,1]) between target and the bilinearly reprojected source on the valid
    depth pixels that land inside the source; also the unwarped L1 on the same pixels.

    target, source: uint8 [H,W,3]; depth [H,W] (0 = invalid); K [3,3]; T [4,4] target->source.
    """
    v, u = np.nonzero(depth > 0)
    points = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * depth[v, u]
    moved = T[:3, :3] @ points + T[:3, 3:]
    pix = K @ moved
    us, vs = pix[0] / pix[2], pix[1] / pix[2]
    height, width = depth.shape
    ok = (moved[2] > 0) & (us >= 0) & (vs >= 0) & (us <= width - 1) & (vs <= height - 1)
    us, vs, u, v = us[ok], vs[ok], u[ok], v[ok]
    u0, v0 = np.floor(us).astype(int), np.floor(vs).astype(int)
    u1, v1 = np.minimum(u0 + 1, width - 1), np.minimum(v0 + 1, height - 1)
    a, b = (us - u0)[:, None], (vs - v0)[:, None]
    src = source.astype(np.float64) / 255.0
    tgt = target.astype(np.float64) / 255.0
    warped = (
        (1 - a) * (1 - b) * src[v0, u0]
        + a * (1 - b) * src[v0, u1]
        + (1 - a) * b * src[v1, u0]
        + a * b * src[v1, u1]
    )
    return np.abs(warped - tgt[v, u]).mean(), np.abs(src[v, u] - tgt[v, u]).mean()


def numbers_after(path, key):
    """The numbers of ``key:`` in a calibration text file, read without the module."""
    for line in pathlib.Path(path).read_text().splitlines():
        if line.startswith(key + ":"):
            return np.array(line.split(":", 1)[1].split(), np.float64)
    raise AssertionError(f"{key} not in {path}")


@pytest.fixture(scope="module")
def raw_root(shared_data):
    return shared_data / "kitti_raw_tiny"


@pytest.fixture(scope="module")
def velo_frame(shared_data):
    return shared_data / "kitti_velodyne_frame"


@pytest.fixture(scope="module")
def velo_depth(velo_frame):
    """Ground truth of the single Velodyne frame, object-format calibration."""
    return kitti.generate_depth_map(
        velo_frame / "calib" / "000001.txt",
        velo_frame / "velodyne" / "0000000001.bin",
        image_shape=(375, 1242),
    )


# ----------------------------------------------------------------------------------------------
# splits
# ----------------------------------------------------------------------------------------------


def test_real_split_files_parse(shared_data):
    eigen = kitti.read_split(shared_data / "splits" / "eigen" / "test_files.txt")
    assert len(eigen) == 697
    assert eigen[0] == kitti.SplitEntry(
        "2011_09_26/2011_09_26_drive_0002_sync",
        69,
        "l",
        str(shared_data / "splits" / "eigen" / "test_files.txt"),
        1,
    )
    assert {e.side for e in eigen} == {"l"}
    zhou = kitti.read_split(shared_data / "splits" / "eigen_zhou" / "train_files.txt")
    assert len(zhou) == 39810 and zhou[1].frame == 1 and zhou[0].side == "r"
    odom = kitti.read_split(shared_data / "splits" / "odom" / "test_files_09.txt", "odom")
    assert odom[0].folder == "09" and odom[2].frame == 2 and odom[0].text("odom") == "9 0 l"


@pytest.mark.parametrize(
    "bad, why",
    [
        ("2011_09_26/2011_09_26_drive_0002_sync 0000000069", "2 fields"),
        ("2011_09_26/2011_09_26_drive_0002_sync 12a l", "frame"),
        ("2011_09_26/2011_09_26_drive_0002_sync 5 x", "side"),
        ("2011_09_26_drive_0002_sync 5 l", "date/drive"),
    ],
)
def test_bad_split_line_names_file_and_line(tmp_path, bad, why):
    path = tmp_path / "split.txt"
    path.write_text(f"2011_09_26/2011_09_26_drive_0002_sync 1 l\n\n{bad}\n")
    with pytest.raises(kitti.KittiDataError) as err:
        kitti.read_split(path)
    assert str(path) in str(err.value) and "line 3" in str(err.value) and why in str(err.value)
    with pytest.raises(kitti.KittiDataError, match=r"<lines>, line 1"):
        kitti.KittiRawSource(tmp_path, [bad])


def test_bad_odometry_split_line(tmp_path):
    path = tmp_path / "odom.txt"
    path.write_text("9 0 l\nnine 1 l\n")
    with pytest.raises(kitti.KittiDataError, match=r"odom.txt, line 2: sequence 'nine'"):
        kitti.read_split(path, "odom")


# ----------------------------------------------------------------------------------------------
# calibration, intrinsics, stereo
# ----------------------------------------------------------------------------------------------


def test_intrinsics_equal_calibration_file(raw_root):
    c2c = raw_root / "2011_09_26" / "calib_cam_to_cam.txt"
    P2 = numbers_after(c2c, "P_rect_02").reshape(3, 4)
    width, height = numbers_after(c2c, "S_rect_02")
    source = kitti.KittiRawSource(raw_root, [f"{DRIVE} 1 l", f"{DRIVE} 1 r"], frame_ids=(0,))
    K_norm = source.load(source[0])["K_norm"]
    np.testing.assert_allclose(
        K_norm,
        [
            [P2[0, 0] / width, 0, P2[0, 2] / width],
            [0, P2[1, 1] / height, P2[1, 2] / height],
            [0, 0, 1],
        ],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        [K_norm[0, 0], K_norm[1, 1], K_norm[0, 2], K_norm[1, 2]],
        [0.581, 1.924, 0.491, 0.461],
        atol=1e-3,
    )  # PROVENANCE
    P3 = numbers_after(c2c, "P_rect_03").reshape(3, 4)
    np.testing.assert_allclose(
        source.load(source[1])["K_norm"][:2], (P3[:2, :3] / [[width], [height]]), rtol=1e-6
    )
    md2 = kitti.KittiRawSource(raw_root, [f"{DRIVE} 1 l"], frame_ids=(0,), intrinsics="monodepth2")
    np.testing.assert_array_equal(
        md2.load(md2[0])["K_norm"], np.float32([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]])
    )


def test_stereo_baseline_and_transforms(raw_root):
    calib = kitti.load_raw_calibration(raw_root / "2011_09_26")
    baseline = kitti.stereo_baseline(calib.P_rect[2], calib.P_rect[3])
    assert baseline == pytest.approx(0.5327, abs=1e-4)
    # (44.85728 + 339.5242) / 721.5377, read off calib_cam_to_cam.txt by hand
    assert baseline == pytest.approx((4.485728e01 + 3.395242e02) / 7.215377e02, rel=1e-9)
    T_left = kitti.true_stereo_transform(calib.P_rect[2], calib.P_rect[3])
    T_right = kitti.true_stereo_transform(calib.P_rect[3], calib.P_rect[2])
    assert T_left[0, 3] == pytest.approx(-baseline, abs=1e-4)  # side_sign -1 for the left camera
    np.testing.assert_allclose(T_left @ T_right, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(T_left[:3, :3], np.eye(3))
    for side in (-1.0, 1.0):
        for flip in (-1.0, 1.0):
            T = kitti.nominal_stereo_transform(side, flip)
            expected = np.eye(4)
            expected[0, 3] = side * flip * 0.015
            np.testing.assert_array_equal(T, expected)


def test_object_and_raw_calibration_agree(raw_root, velo_frame):
    raw = kitti.load_raw_calibration(raw_root / "2011_09_26")
    obj = kitti.load_object_calibration(velo_frame / "calib" / "000001.txt")
    for cam in range(4):
        np.testing.assert_allclose(obj.P_rect[cam], raw.P_rect[cam])
    np.testing.assert_allclose(obj.R_rect_00, raw.R_rect_00)
    np.testing.assert_allclose(obj.T_cam0_velo, raw.T_cam0_velo)
    np.testing.assert_allclose(obj.T_velo_imu, raw.T_velo_imu)
    assert raw.image_sizes[2] == (1242, 375) and obj.image_sizes == {}


def test_calibration_missing_key_names_file_and_key(tmp_path, raw_root, velo_frame):
    src = raw_root / "2011_09_26"
    date = tmp_path / "2011_09_26"
    date.mkdir()
    for name in ("calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        (date / name).write_text((src / name).read_text())
    lines = (src / "calib_cam_to_cam.txt").read_text().splitlines()
    (date / "calib_cam_to_cam.txt").write_text(
        "\n".join(l for l in lines if not l.startswith("P_rect_02"))
    )
    with pytest.raises(kitti.KittiDataError) as err:
        kitti.load_raw_calibration(date)
    assert "calib_cam_to_cam.txt" in str(err.value) and "'P_rect_02'" in str(err.value)
    obj = tmp_path / "000001.txt"
    obj.write_text(
        "\n".join(
            l
            for l in (velo_frame / "calib" / "000001.txt").read_text().splitlines()
            if not l.startswith("Tr_velo_to_cam")
        )
    )
    with pytest.raises(kitti.KittiDataError, match=r"000001.txt has no key 'Tr_velo_to_cam'"):
        kitti.generate_depth_map(
            obj, velo_frame / "velodyne" / "0000000001.bin", image_shape=(375, 1242)
        )
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam.txt"):
        kitti.load_raw_calibration(tmp_path)


# ----------------------------------------------------------------------------------------------
# OXTS poses
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def warp_fn():
    """fmdepth_jax.geometry.warp (jitted) when it is there, else None (use the numpy sparse warp)."""
    try:
        from fmdepth_jax.geometry import warp
    except ImportError:
        return None
    import jax

    return jax.jit(warp)


def test_oxts_poses_make_temporal_warp_better(raw_root, warp_fn):
    source = kitti.KittiRawSource(raw_root, [f"{DRIVE} 2 l"], frame_ids=(0, 1))
    sample = source.load(source[0])
    images, depth = sample["images"], sample["depth_gt"]
    npz = raw_root / DRIVE / "proj_depth" / "velodyne" / "image_02" / "0000000002.npz"
    np.testing.assert_array_equal(depth, np.load(npz)["velodyne_depth"])  # the projected lidar
    K = sample["K_norm"].astype(np.float64) * [[1242], [375], [1]]
    T = sample["poses_gt"][0].astype(np.float64)
    assert sample["poses_gt"].shape == (1, 4, 4)
    if warp_fn is None:
        err, unwarped = sparse_warp_l1(images[0], images[1], depth, K, T)
        err_inv, _ = sparse_warp_l1(images[0], images[1], depth, K, np.linalg.inv(T))
    else:
        img = images.astype(np.float32) / 255.0
        warped, valid = warp_fn(
            np.stack([img[1], img[1]]),
            np.stack([depth, depth]),
            np.stack([K, K]).astype(np.float32),
            np.stack([T, np.linalg.inv(T)]).astype(np.float32),
        )
        warped, valid = np.asarray(warped), np.asarray(valid) & (depth > 0)
        l1 = np.abs(warped - img[0]).mean(-1)
        err, err_inv = l1[0][valid[0]].mean(), l1[1][valid[1]].mean()
        unwarped = np.abs(img[1] - img[0]).mean(-1)[valid[0]].mean()
    logging.getLogger(__name__).info(
        "OXTS warp L1 %.4f, unwarped %.4f, inverse %.4f", err, unwarped, err_inv
    )
    print(f"OXTS temporal warp: L1 {err:.4f}, unwarped {unwarped:.4f}, inverse pose {err_inv:.4f}")
    assert err < 0.5 * unwarped  # PROVENANCE: about 0.065 against 0.17
    assert err_inv > unwarped


def test_oxts_translation_matches_integrated_speed(raw_root):
    """Independent physics: the 0->6 displacement equals the integrated forward speed (vf, vl)."""
    drive = raw_root / DRIVE / "oxts"
    packets = np.stack([np.loadtxt(drive / "data" / f"{i:010d}.txt") for i in range(7)])
    stamps = [
        datetime.datetime.strptime(l[:26], "%Y-%m-%d %H:%M:%S.%f")
        for l in (drive / "timestamps.txt").read_text().splitlines()[:7]
    ]
    dt = np.diff([(s - stamps[0]).total_seconds() for s in stamps])
    speed = np.hypot(packets[:, 8], packets[:, 9])
    travelled = np.sum(dt * (speed[1:] + speed[:-1]) / 2)
    calib = kitti.load_raw_calibration(raw_root / "2011_09_26")
    T = kitti.oxts_relative_transforms(packets[[0, 6]], kitti.T_cam_imu(calib, 2))[0]
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(travelled, rel=0.05)
    # driving forward: points of frame 0 lie behind the camera of frame 6 (camera z = forward)
    assert T[2, 3] < -0.95 * np.linalg.norm(T[:3, 3])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Velodyne ground truth
# ----------------------------------------------------------------------------------------------


def test_generate_depth_map_matches_loop_projection(velo_frame, velo_depth):
    calib = {}
    for line in (velo_frame / "calib" / "000001.txt").read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            calib[key] = np.array(values.split(), np.float64)
    P2 = calib["P2"].reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    Tr = np.vstack([calib["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    M = P2 @ R0 @ Tr
    points = (
        np.fromfile(velo_frame / "velodyne" / "0000000001.bin", np.float32)
        .reshape(-1, 4)
        .astype(np.float64)
    )
    expected = np.zeros((375, 1242))
    for x, y, z, _ in points:
        if x < 0:
            continue
        a, b, c = M @ (x, y, z, 1.0)
        col, row = int(np.round(a / c)) - 1, int(np.round(b / c)) - 1
        if (
            0 <= col < 1242
            and 0 <= row < 375
            and (expected[row, col] == 0 or x < expected[row, col])
        ):
            expected[row, col] = x
    assert velo_depth.dtype == np.float32 and velo_depth.shape == (375, 1242)
    np.testing.assert_allclose(velo_depth, expected, rtol=1e-6)
    assert 0.02 < (velo_depth > 0).mean() < 0.08 and velo_depth.max() < 120


def test_generate_depth_map_raw_dir_equals_object_format(raw_root, velo_frame, velo_depth):
    from_raw = kitti.generate_depth_map(
        raw_root / "2011_09_26", velo_frame / "velodyne" / "0000000001.bin"
    )
    np.testing.assert_array_equal(from_raw, velo_depth)
    with pytest.raises(ValueError, match="image_shape"):
        kitti.generate_depth_map(
            velo_frame / "calib" / "000001.txt", velo_frame / "velodyne" / "0000000001.bin"
        )


def test_velodyne_depth_lands_on_image_structure(velo_frame, velo_depth):
    left = kitti.read_rgb(velo_frame / "image_2" / "0000000001.png")
    right = kitti.read_rgb(velo_frame / "image_3" / "0000000001.png")
    calib = kitti.load_object_calibration(velo_frame / "calib" / "000001.txt")
    T = kitti.true_stereo_transform(calib.P_rect[2], calib.P_rect[3])
    K = calib.P_rect[2][:3, :3]
    err, unwarped = sparse_warp_l1(left, right, velo_depth, K, T)
    wrong, _ = sparse_warp_l1(left, right, velo_depth, K, np.linalg.inv(T))
    print(
        f"Velodyne stereo warp: L1 {err:.4f}, unwarped {unwarped:.4f}, wrong direction {wrong:.4f}"
    )
    assert err < 0.5 * unwarped and wrong > unwarped


# ----------------------------------------------------------------------------------------------
# raw source
# ----------------------------------------------------------------------------------------------


def test_raw_source_sample(raw_root):
    source = kitti.KittiRawSource(
        raw_root, [f"{DRIVE} 6 l", f"{DRIVE} 3 r"], frame_ids=(0, -1, 1, "s")
    )
    assert len(source) == 2 and source.frame_ids == (0, -1, 1, "s")
    record = source[0]
    img = raw_root / DRIVE
    assert record["image_paths"] == [
        str(img / "image_02/data/0000000006.png"),
        str(img / "image_02/data/0000000005.png"),
        str(img / "image_02/data/0000000006.png"),
        str(img / "image_03/data/0000000006.png"),
    ]
    sample = source.load(record)
    assert sample["images"].shape == (4, 375, 1242, 3) and sample["images"].dtype == np.uint8
    bgr = cv2.imread(str(img / "image_02/data/0000000005.png"))
    np.testing.assert_array_equal(sample["images"][1], bgr[:, :, ::-1])  # RGB order
    np.testing.assert_array_equal(
        sample["images"][2], sample["images"][0]
    )  # frame 7 absent -> centre
    assert sample["side_sign"] == np.float32(-1.0) and sample["index"] == 0
    assert sample["poses_gt"].shape == (3, 4, 4) and sample["poses_gt"].dtype == np.float32
    np.testing.assert_allclose(sample["poses_gt"][1], np.eye(4), atol=1e-6)  # fallback: identity
    assert (
        sample["poses_gt"][0][2, 3] > 0.8
    )  # the previous camera is ~0.9 m behind: points move forward
    assert sample["poses_gt"][2][0, 3] == pytest.approx(-0.5327, abs=1e-4)
    assert sample["depth_gt"].shape == (375, 1242) and sample["depth_gt"].dtype == np.float32
    right = source.load(source[1])
    assert right["side_sign"] == np.float32(1.0) and right["poses_gt"][2][0, 3] == pytest.approx(
        0.5327, abs=1e-4
    )
    np.testing.assert_array_equal(
        right["depth_gt"],
        np.load(img / "proj_depth/velodyne/image_03/0000000003.npz")["velodyne_depth"],
    )
    # the true stereo transform aligns the partner (here image_02 seen from image_03)
    K = right["K_norm"].astype(np.float64) * [[1242], [375], [1]]
    err, unwarped = sparse_warp_l1(
        right["images"][0], right["images"][3], right["depth_gt"], K, right["poses_gt"][2]
    )
    print(f"raw stereo warp (image_02 into image_03): L1 {err:.4f}, unwarped {unwarped:.4f}")
    assert err < 0.5 * unwarped  # PROVENANCE: about 0.05 against 0.15


@pytest.fixture()
def tmp_raw(tmp_path, raw_root, velo_frame):
    """A KITTI raw tree in tmp_path: the 2011_09_26 calibration, frame 1 as jpg, a Velodyne scan."""
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0099_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        (date / name).parent.mkdir(parents=True, exist_ok=True)
        (date / name).symlink_to(raw_root / "2011_09_26" / name)
    for cam, sub in ((2, "image_2"), (3, "image_3")):
        path = drive / f"image_0{cam}" / "data" / "0000000001.jpg"
        path.parent.mkdir(parents=True)
        assert cv2.imwrite(str(path), cv2.imread(str(velo_frame / sub / "0000000001.png")))
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    (drive / "velodyne_points" / "data" / "0000000001.bin").symlink_to(
        velo_frame / "velodyne" / "0000000001.bin"
    )
    return tmp_path


def test_raw_source_jpg_and_velodyne_depth(tmp_raw, velo_depth):
    line = "2011_09_26/2011_09_26_drive_0099_sync 1 l"
    source = kitti.KittiRawSource(tmp_raw, [line], frame_ids=(0, -1, 1, "s"))
    record = source[0]
    assert (
        record["image_paths"][0].endswith("image_02/data/0000000001.jpg")
        and record["depth_kind"] == "velodyne"
    )
    sample = source.load(record)
    np.testing.assert_array_equal(sample["depth_gt"], velo_depth)
    assert "poses_gt" not in sample  # no OXTS packets in this tree
    png = kitti.KittiRawSource(tmp_raw, [line], frame_ids=(0,), image_ext="png")
    with pytest.raises(FileNotFoundError, match=r"image_02/data/0000000001.png does not exist"):
        png.load(png[0])
    none = kitti.KittiRawSource(tmp_raw, [line], frame_ids=(0, "s"), depth="none")
    assert set(none.load(none[0])) == {"images", "K_norm", "side_sign", "index", "poses_gt"}


def test_unreadable_images_raise_or_skip(tmp_raw, caplog):
    jpg = (
        tmp_raw
        / "2011_09_26"
        / "2011_09_26_drive_0099_sync"
        / "image_02"
        / "data"
        / "0000000001.jpg"
    )
    good = jpg.read_bytes()
    png = jpg.with_suffix(".png")  # auto picks the png first: a truncated one
    png.write_bytes(
        cv2.imencode(".png", cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR))[
            1
        ].tobytes()[:5000]
    )
    lines = [
        "2011_09_26/2011_09_26_drive_0099_sync 1 l",
        "2011_09_26/2011_09_26_drive_0099_sync 2 l",
    ]
    source = kitti.KittiRawSource(tmp_raw, lines, frame_ids=(0,), depth="none")
    with pytest.raises(kitti.KittiDataError, match=r"0000000001.png cannot be decoded"):
        source.load(source[0])
    with pytest.raises(FileNotFoundError, match=r"0000000002.png does not exist"):
        source.load(source[1])
    skipping = kitti.KittiRawSource(
        tmp_raw, lines, frame_ids=(0,), depth="none", skip_unreadable=True
    )
    with caplog.at_level(logging.WARNING):
        assert skipping.load(skipping[0]) is None and skipping.load(skipping[1]) is None
    assert skipping.num_skipped == 2 and "0000000002.png" in skipping.last_skip_message
    assert "skipping unreadable" in caplog.text
    png.unlink()
    assert (
        skipping.load(skipping[0])["images"].shape == (1, 375, 1242, 3)
        and skipping.num_skipped == 2
    )


def test_truncated_velodyne_scan(tmp_path, velo_frame):
    scan = tmp_path / "0000000001.bin"
    scan.write_bytes((velo_frame / "velodyne" / "0000000001.bin").read_bytes()[:1001])
    with pytest.raises(kitti.KittiDataError, match=r"0000000001.bin holds .* not a multiple of 4"):
        kitti.generate_depth_map(velo_frame / "calib" / "000001.txt", scan, image_shape=(375, 1242))


# ----------------------------------------------------------------------------------------------
# Eigen ground-truth export
# ----------------------------------------------------------------------------------------------


def test_export_and_load_eigen_gt(tmp_raw, velo_depth, capsys):
    split = tmp_raw / "test_files.txt"
    split.write_text(
        "2011_09_26/2011_09_26_drive_0099_sync 0000000001 l\n2011_09_26/2011_09_26_drive_0099_sync 1 r\n"
    )
    out = kitti.export_eigen_gt(tmp_raw, split, tmp_raw / "gt" / "gt_depths.npz")
    assert "2/2" in capsys.readouterr().err
    with np.load(out, allow_pickle=False) as archive:  # plain arrays only
        assert archive["depths"].dtype == np.float32 and archive["depths"].shape == (2, 375, 1242)
        assert archive["split_lines"].dtype.kind == "U"
    depths = kitti.load_gt_depths(out, num_expected=2)
    np.testing.assert_array_equal(depths[0], velo_depth)
    right = kitti.generate_depth_map(tmp_raw / "2011_09_26", velo_frame_bin(tmp_raw), cam=3)
    np.testing.assert_array_equal(depths[1], right)
    assert not np.array_equal(depths[0], depths[1])
    assert kitti.read_gt_split_lines(out) == [
        "2011_09_26/2011_09_26_drive_0099_sync 1 l",
        "2011_09_26/2011_09_26_drive_0099_sync 1 r",
    ]
    with pytest.raises(ValueError) as err:
        kitti.load_gt_depths(out, num_expected=697)
    assert (
        str(out) in str(err.value) and "2 depth maps" in str(err.value) and "697" in str(err.value)
    )


def velo_frame_bin(root):
    return (
        root
        / "2011_09_26"
        / "2011_09_26_drive_0099_sync"
        / "velodyne_points"
        / "data"
        / "0000000001.bin"
    )


def test_load_gt_formats(tmp_path):
    rng = np.random.default_rng(0)
    maps = [rng.random((4, 6)).astype(np.float32), rng.random((5, 7)).astype(np.float32)]
    per_image = tmp_path / "ours.npz"
    np.savez(
        per_image, **{f"gt_{i:04d}": m for i, m in enumerate(maps * 6)}
    )  # 12 keys: numeric order
    loaded = kitti.load_gt_depths(per_image, num_expected=12)
    for i, m in enumerate(loaded):
        np.testing.assert_array_equal(m, maps[i % 2])
    monodepth2 = tmp_path / "gt_depths.npz"
    data = np.empty(2, dtype=object)
    data[0], data[1] = maps[0].astype(np.float64), maps[1].astype(np.float64)
    np.savez_compressed(monodepth2, data=data)
    with pytest.raises(
        kitti.KittiDataError, match=r"gt_depths.npz stores an object array.*allow_pickle=True"
    ):
        kitti.load_gt_depths(monodepth2)
    loaded = kitti.load_gt_depths(monodepth2, num_expected=2, allow_pickle=True)
    assert loaded[1].dtype == np.float32
    np.testing.assert_array_equal(loaded[1], maps[1])
    assert kitti.read_gt_split_lines(per_image) is None
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(kitti.KittiDataError, match="junk.npz"):
        kitti.load_gt_depths(tmp_path / "junk.npz")


# ----------------------------------------------------------------------------------------------
# odometry
# ----------------------------------------------------------------------------------------------


def test_odometry_calib_and_poses(shared_data):
    seq = shared_data / "kitti_odom_sample" / "00"
    P = kitti.read_odometry_calib(seq / "calib.txt")
    assert P[0][0, 0] == 7.188560e02 and P[1][0, 3] == -3.861448e02 and P[2][2, 3] == 3.779761e-03
    gt_file = shared_data / "kitti_odom_gt_poses" / "00.txt"
    rows = np.array([l.split() for l in gt_file.read_text().splitlines()[:11]], np.float64)
    poses = kitti.read_odometry_poses(gt_file)
    assert poses.shape == (len(gt_file.read_text().splitlines()), 4, 4)
    np.testing.assert_array_equal(poses[:11, :3].reshape(11, 12), rows)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (len(poses), 1)))

    source = kitti.KittiOdometrySource(
        shared_data / "kitti_odom_sample",
        [0],
        frame_ids=(0, -1, 1, "s"),
        poses_dir=shared_data / "kitti_odom_gt_poses",
    )
    assert len(source) == 11
    sample = source.load(source[5])
    images = sample["images"]
    assert images.shape == (4, 376, 1241, 3)
    np.testing.assert_array_equal(images[..., 0], images[..., 2])  # gray replicated
    gray = cv2.imread(str(seq / "image_0" / "000004.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(images[1, ..., 1], gray)
    np.testing.assert_allclose(sample["K_norm"][0], [718.856 / 1241, 0, 607.1928 / 1241], rtol=1e-6)
    np.testing.assert_allclose(sample["K_norm"][1], [0, 718.856 / 376, 185.2157 / 376], rtol=1e-6)

    def pose(i):
        T = np.eye(4)
        T[:3] = rows[i].reshape(3, 4)
        return T

    np.testing.assert_allclose(sample["poses_gt"][0], np.linalg.inv(pose(4)) @ pose(5), atol=1e-5)
    np.testing.assert_allclose(sample["poses_gt"][1], np.linalg.inv(pose(6)) @ pose(5), atol=1e-5)
    assert sample["poses_gt"][2][0, 3] == pytest.approx(-386.1448 / 718.856, rel=1e-6)
    assert sample["poses_gt"][1][2, 3] < -0.5  # the car drives forward along camera z
    last = source.load(source[10])
    np.testing.assert_array_equal(last["images"][2], last["images"][0])  # frame 11 absent -> centre
    np.testing.assert_allclose(last["poses_gt"][1], np.eye(4), atol=1e-6)


def test_odometry_split_lines_and_right_camera(shared_data):
    source = kitti.KittiOdometrySource(
        shared_data / "kitti_odom_sample",
        ["0 3 r"],
        frame_ids=(0, 1, "s"),
        poses_dir=shared_data / "kitti_odom_gt_poses",
    )
    record = source[0]
    assert record["image_paths"][0].endswith("00/image_1/000003.png") and record["image_paths"][
        2
    ].endswith("00/image_0/000003.png")
    sample = source.load(record)
    assert sample["side_sign"] == np.float32(1.0)
    assert sample["poses_gt"][1][0, 3] == pytest.approx(386.1448 / 718.856, rel=1e-6)
    # camera 1 is camera 0 shifted by -b along x: the same motion seen from there keeps its rotation
    # and picks up (I - R) * offset in translation
    gt = kitti.read_odometry_poses(shared_data / "kitti_odom_gt_poses" / "00.txt")
    T0 = np.linalg.inv(gt[4]) @ gt[3]
    offset = np.array([-386.1448 / 718.856, 0, 0])
    np.testing.assert_allclose(sample["poses_gt"][0][:3, :3], T0[:3, :3], atol=1e-6)
    np.testing.assert_allclose(
        sample["poses_gt"][0][:3, 3], T0[:3, 3] + offset - T0[:3, :3] @ offset, atol=1e-5
    )
    without = kitti.KittiOdometrySource(
        shared_data / "kitti_odom_sample", ["0 3 l"], frame_ids=(0, 1)
    )
    assert "poses_gt" not in without.load(without[0])  # no poses/ folder beside the sample
