"""Tests of the procedural street (fmdepth_jax/data/synthetic/).

Expectations are independent of the renderer: a numpy reprojection written here, the plane /
box equations of the layout, finite image differences, the real KITTI calibration format.
"""

import json
import pickle

import cv2
import numpy as np
import pytest

from fmdepth_jax import geometry
from fmdepth_jax.data import kitti
from fmdepth_jax.data import synthetic as syn
from suite_env import ROOT, load_script

H, W = 96, 320  # the default training resolution of the synthetic data
FRAME_IDS = (0, -1, 1, "s")


@pytest.fixture(scope="module")
def source():
    return syn.SyntheticSource(
        "train", num_samples=300, height=H, width=W, frame_ids=FRAME_IDS, frames_per_world=100
    )


@pytest.fixture(scope="module")
def samples(source):
    """Four samples from three worlds (frames chosen to spread over the drives)."""
    return [source.load(source[i]) for i in (3, 60, 140, 275)]


def _pixel_K(height, width):
    return np.array([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1.0]])


def _warp_numpy(src, depth, K, T):
    """Reference view synthesis: sample ``src`` [H,W,C] at pi(T pi^-1(p, depth)) bilinearly
    (pixel centres at integers, border clamp). Returns (warped, valid)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    X = rays * depth[..., None]
    Y = X @ T[:3, :3].T + T[:3, 3]
    z = Y[..., 2]
    pu = K[0, 0] * Y[..., 0] / z + K[0, 2]
    pv = K[1, 1] * Y[..., 1] / z + K[1, 2]
    valid = (z > 0) & (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    pu, pv = np.clip(pu, 0, w - 1), np.clip(pv, 0, h - 1)
    u0 = np.minimum(np.floor(pu), w - 2).astype(int)
    v0 = np.minimum(np.floor(pv), h - 2).astype(int)
    a, b = (pu - u0)[..., None], (pv - v0)[..., None]
    top = src[v0, u0] * (1 - a) + src[v0, u0 + 1] * a
    bottom = src[v0 + 1, u0] * (1 - a) + src[v0 + 1, u0 + 1] * a
    return top * (1 - b) + bottom * b, valid


def _l1(x, y, mask):
    return float(np.abs(x - y).mean(-1)[mask].mean())


# --------------------------------------------------------------------------------------------
# determinism, splits, sample format
# --------------------------------------------------------------------------------------------


def test_same_seed_gives_identical_bytes():
    a = syn.SyntheticWorld(123).render(7, "l", 32, 96)
    b = syn.SyntheticWorld(123).render(7, "l", 32, 96)
    for key in ("image", "depth", "textureless", "material", "surface"):
        assert a[key].tobytes() == b[key].tobytes(), key
    # A longer drive only extends the street: the same seed renders the same frames.
    short, long = syn.SyntheticWorld(123, num_frames=60), syn.SyntheticWorld(123, num_frames=400)
    for f in (7, 31, 59):
        for side in ("l", "r"):
            x, y = short.render(f, side, 48, 160), long.render(f, side, 48, 160)
            assert x["image"].tobytes() == y["image"].tobytes(), (f, side)
    assert len(long.layout.lo) > len(short.layout.lo)
    assert syn.SyntheticWorld(124).render(7, "l", 32, 96)["image"].tobytes() != a["image"].tobytes()


def test_source_deterministic_and_picklable(source, samples):
    again = pickle.loads(pickle.dumps(source))  # grain workers receive a pickled source
    s2 = again.load(again[3])
    for key, value in samples[0].items():
        assert np.asarray(value).tobytes() == np.asarray(s2[key]).tobytes(), key
    restored = pickle.loads(pickle.dumps(samples[0]))
    assert all(isinstance(v, (np.ndarray, np.generic)) for v in restored.values())


def test_view_cache_renders_each_view_once_and_changes_no_sample(monkeypatch):
    """Neighbouring samples share views: with the cache each view is rendered once, and every sample
    is byte-identical to one rendered from scratch; the cache stays within its bytes."""
    kwargs = dict(num_samples=6, height=16, width=48, frame_ids=FRAME_IDS, frames_per_world=3)
    plain = syn.SyntheticSource("train", view_cache_bytes=0, **kwargs)
    cached = syn.SyntheticSource("train", **kwargs)
    renders = []
    original = syn.SyntheticWorld.render
    monkeypatch.setattr(
        syn.SyntheticWorld,
        "render",
        lambda self, frame, side, *a: (
            renders.append((self.seed, frame, side)) or original(self, frame, side, *a)
        ),
    )
    order = (4, 0, 2, 1, 5, 3, 0)  # shuffled, and sample 0 twice
    expected = [plain.load(plain[i]) for i in order]
    assert len(renders) == 4 * len(order)
    renders.clear()
    for i, want in zip(order, expected):
        got = cached.load(cached[i])
        for key, value in want.items():
            assert np.asarray(value).tobytes() == np.asarray(got[key]).tobytes(), (i, key)
    # 2 worlds x 3 targets: left frames 0..4 (targets 1..3 and their neighbours), right frames 1..3.
    assert len(renders) == len(set(renders)) == 2 * (5 + 3)
    got["depth_gt"][:] = -1.0  # a caller writing into its sample leaves the cache alone
    assert cached.load(cached[3])["depth_gt"].min() > 0
    one_view = 16 * 48 * (3 + 4 + 1)  # uint8 image, float32 depth, bool mask
    small = syn.SyntheticSource("train", view_cache_bytes=3 * one_view, **kwargs)
    for i in range(6):
        small.load(small[i])
    assert small._views._bytes <= 3 * one_view and len(small._views._views) == 3
    again = pickle.loads(pickle.dumps(cached))  # a worker process starts with an empty cache
    assert again._views.max_bytes == cached._views.max_bytes and not again._views._views
    assert again.load(again[2])["images"].tobytes() == expected[2]["images"].tobytes()


def test_train_and_test_splits_differ():
    train = syn.SyntheticSource("train", num_samples=10, height=32, width=96)
    test = syn.SyntheticSource("test", num_samples=10, height=32, width=96)
    assert train[0]["world_seed"] != test[0]["world_seed"]
    assert train.load(train[0])["images"].tobytes() != test.load(test[0])["images"].tobytes()
    # Seed ranges are disjoint for any world index and dataset seed.
    train_seeds = {syn.world_seed("train", i, s) for i in (0, 1, 499_999) for s in (0, 1)}
    test_seeds = {syn.world_seed("test", i, s) for i in (0, 1, 499_999) for s in (0, 1)}
    assert not train_seeds & test_seeds
    with pytest.raises(ValueError, match="split"):
        syn.SyntheticSource("val")


def test_sample_shapes_and_dtypes(source, samples):
    s = samples[0]
    assert source.frame_ids == FRAME_IDS and len(source) == 300
    assert s["images"].shape == (4, H, W, 3) and s["images"].dtype == np.uint8
    assert s["K_norm"].dtype == np.float32
    np.testing.assert_array_equal(
        s["K_norm"], np.float32([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]])
    )
    assert s["side_sign"].dtype == np.float32 and s["side_sign"].shape == ()
    assert s["side_sign"] == -1
    assert s["depth_gt"].shape == (H, W) and s["depth_gt"].dtype == np.float32
    assert s["poses_gt"].shape == (3, 4, 4) and s["poses_gt"].dtype == np.float32
    assert s["textureless"].shape == (H, W) and s["textureless"].dtype == bool
    assert s["index"].dtype == np.int64 and int(s["index"]) == 3
    mono = syn.SyntheticSource("test", num_samples=4, height=32, width=96, frame_ids=(0, -1, 1))
    m = mono.load(mono[1])
    assert m["images"].shape == (3, 32, 96, 3) and m["poses_gt"].shape == (2, 4, 4)
    with pytest.raises(IndexError):
        mono[4]
    with pytest.raises(ValueError, match="frame_ids"):
        syn.SyntheticSource(frame_ids=(-1, 0, 1))


def test_poses_are_rigid_and_match_the_motion(samples):
    """Temporal poses: rotations, the camera advances ~1 m per frame; stereo: x shift of 0.54 m."""
    for s in samples:
        for T in s["poses_gt"]:
            R = T[:3, :3].astype(np.float64)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
            assert np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])
        prev, nxt, stereo = s["poses_gt"]
        # Target points seen from the previous camera (1 m behind) are ~1 m further away.
        assert 0.85 < prev[2, 3] < 1.15 and -1.15 < nxt[2, 3] < -0.85
        assert np.degrees(np.arccos(np.clip((np.trace(prev[:3, :3]) - 1) / 2, -1, 1))) < 2.0
        expected = np.eye(4)
        expected[0, 3] = -0.54  # a left-camera point is 0.54 m further left in the right camera
        np.testing.assert_allclose(stereo, expected, atol=1e-6)


def test_right_camera_targets():
    src = syn.SyntheticSource("train", num_samples=20, height=32, width=96, right_fraction=1.0)
    s = src.load(src[5])
    assert s["side_sign"] == 1.0
    np.testing.assert_allclose(s["poses_gt"][2][:3, 3], [0.54, 0, 0], atol=1e-6)
    # The target is the right view of the same instant as the left-target sample.
    left_source = syn.SyntheticSource("train", num_samples=20, height=32, width=96)
    left = left_source.load(src[5] | {"side": "l"})
    assert left["images"][3].tobytes() == s["images"][0].tobytes()
    half = syn.SyntheticSource("train", num_samples=200, height=32, width=96, right_fraction=0.5)
    share = np.mean([half[i]["side"] == "r" for i in range(200)])
    assert 0.35 < share < 0.65


# --------------------------------------------------------------------------------------------
# geometry: depth, layout, warping
# --------------------------------------------------------------------------------------------


def test_depth_is_finite_and_matches_the_scene():
    world = syn.SyntheticWorld(syn.world_seed("test", 0))
    r = world.render(30, "l", H, W)
    depth, surface = r["depth"].astype(np.float64), r["surface"]
    assert np.all(depth > 0) and np.all(depth <= world.far_depth)
    np.testing.assert_array_equal(depth[surface == 0], world.far_depth)
    pose = world.camera_to_world(30, "l")
    K = _pixel_K(H, W)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    P = pose[:3, 3] + (rays * depth[..., None]) @ pose[:3, :3].T  # world points of the hits
    ground = surface == 1
    assert ground.mean() > 0.1
    np.testing.assert_allclose(P[ground][:, 1], 1.65, atol=2e-3 * 80)  # on the plane y = 1.65
    near_ground = ground & (depth < 20)
    np.testing.assert_allclose(P[near_ground][:, 1], 1.65, atol=2e-4 * 20)
    # Box hits lie on the surface of the box they report.
    lay = world.layout
    boxes = surface >= 2
    k = surface[boxes] - 2
    p = P[boxes]
    tol = 1e-4 * depth[boxes][:, None] + 1e-4
    assert np.all((p >= lay.lo[k] - tol) & (p <= lay.hi[k] + tol))
    on_face = np.minimum(np.abs(p - lay.lo[k]), np.abs(p - lay.hi[k])).min(1)
    assert np.all(on_face < tol[:, 0])


@pytest.fixture(scope="module")
def warp_ratios(samples):
    """Mean L1 of (warped source vs target) / (unwarped source vs target) per source."""
    K = _pixel_K(H, W)
    out = []
    for s in samples:
        img = s["images"].astype(np.float64) / 255.0
        depth = s["depth_gt"].astype(np.float64)
        row = []
        for j, T in enumerate(s["poses_gt"].astype(np.float64), start=1):
            warped, valid = _warp_numpy(img[j], depth, K, T)
            wrong, valid_w = _warp_numpy(img[j], depth, K, np.linalg.inv(T))
            row.append(
                (
                    _l1(warped, img[0], valid),
                    _l1(img[j], img[0], valid),
                    _l1(wrong, img[0], valid_w),
                )
            )
        out.append(row)
    return np.array(out)  # [samples, sources, (warped, unwarped, inverse pose)]


def test_warping_with_true_depth_and_pose_explains_the_views(warp_ratios):
    ratio = warp_ratios[..., 0] / warp_ratios[..., 1]
    print("\nwarp/unwarped L1 ratio per sample (sources -1, +1, s):\n", np.round(ratio, 3))
    print("mean per source:", np.round(ratio.mean(0), 3))
    assert np.all(ratio[:, :2] < 0.7) and np.all(ratio[:, :2].mean(0) < 0.5)  # temporal
    assert np.all(ratio[:, 2] < 0.35)  # stereo
    # The inverse transform (the classic sign bug) is clearly worse than the true one.
    assert np.all(warp_ratios[..., 2] > 1.5 * warp_ratios[..., 0])


def test_geometry_warp_agrees(samples):
    """The project's warp (fmdepth_jax.geometry) reproduces the numpy reprojection on this data."""
    s = samples[1]
    img = s["images"].astype(np.float32) / 255.0
    K = _pixel_K(H, W).astype(np.float32)
    n = len(s["poses_gt"])
    depth = np.repeat(s["depth_gt"][None], n, 0)
    warped, valid = geometry.warp(img[1:], depth, np.repeat(K[None], n, 0), s["poses_gt"])
    warped, valid = np.asarray(warped), np.asarray(valid)
    ratios = []
    for j in range(n):
        ref, ref_valid = _warp_numpy(
            img[j + 1].astype(np.float64),
            depth[j].astype(np.float64),
            K.astype(np.float64),
            s["poses_gt"][j].astype(np.float64),
        )
        both = valid[j] & ref_valid
        assert both.mean() > 0.97 * ref_valid.mean()
        np.testing.assert_allclose(warped[j][both], ref[both], atol=2e-3)
        ratios.append(_l1(warped[j], img[0], valid[j]) / _l1(img[j + 1], img[0], valid[j]))
    print("\ngeometry.warp ratios (sources -1, +1, s):", np.round(ratios, 3))
    assert max(ratios[:2]) < 0.7 and ratios[2] < 0.35


# --------------------------------------------------------------------------------------------
# the textureless mask
# --------------------------------------------------------------------------------------------


def _gradient(image_uint8):
    """Largest channel-mean absolute forward difference to the right/down neighbour, [H,W]."""
    im = image_uint8.astype(np.float64) / 255.0
    g = np.zeros(im.shape[:2])
    g[:, :-1] = np.abs(np.diff(im, axis=1)).mean(-1)
    g[:-1] = np.maximum(g[:-1], np.abs(np.diff(im, axis=0)).mean(-1))
    return g


def test_textureless_mask_is_large_and_really_flat(samples):
    shares, inside, outside, p99 = [], [], [], []
    for s in samples:
        mask = s["textureless"]
        g = _gradient(s["images"][0])
        # Forward differences of the last row/column point outside; the mask's 3x3 test covers
        # the neighbours used here.
        shares.append(mask.mean())
        inside.append(g[mask].mean())
        outside.append(g[~mask].mean())
        p99.append(np.percentile(g[mask], 99))
    print(
        f"\ntextureless share per sample: {np.round(shares, 3)}; mean |grad| inside "
        f"{np.mean(inside):.4f} vs outside {np.mean(outside):.4f}; "
        f"99th pct inside {np.max(p99):.4f}"
    )
    assert np.mean(shares) > 0.2 and min(shares) > 0.05
    assert np.mean(inside) < 0.15 * np.mean(outside)
    # Under 8 grey levels per pixel almost everywhere in the mask (the largest steps left are
    # the haze ramps of far walls seen at grazing angles; textured pixels average about 9).
    assert max(p99) < 0.03


def test_textureless_mask_follows_materials():
    world = syn.SyntheticWorld(syn.world_seed("train", 7))
    r = world.render(50, "r", 48, 160)
    mat = r["material"]
    assert np.all(np.isin(mat[r["textureless"]], syn.TEXTURELESS_MATERIALS))
    textured = np.isin(mat, [syn.ROAD, syn.BRICK, syn.WINDOWS, syn.SIDING, syn.SIDEWALK])
    assert textured.mean() > 0.2 and not np.any(r["textureless"] & textured)


def test_render_benchmark_prints_its_figures(capsys):
    """bench/render.py (the renderer's timing lives there, not in an assert) runs and prints one
    JSON line whose figures are consistent with each other."""
    bench = load_script("bench_render", ROOT / "bench" / "render.py")
    out = bench.main(["--frames", "2", "--height", "32", "--width", "64"])
    assert json.loads(capsys.readouterr().out) == out
    assert out["resolution"] == [32, 64] and out["frames_timed"] == 2
    assert 0 < out["wall_min"] <= out["wall_median"] <= out["wall_max"] and out["cpu_median"] > 0


# --------------------------------------------------------------------------------------------
# export in the KITTI raw layout
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_kitti")
    info = syn.export_kitti_layout(
        root,
        num_train_drives=1,
        num_test_drives=1,
        frames_per_drive=4,
        height=48,
        width=160,
        seed=3,
    )
    return root, info


def test_export_calibration_and_images(exported):
    root, info = exported
    date = "2000_01_01"
    cam = kitti.read_calib_file(root / date / "calib_cam_to_cam.txt")
    K = _pixel_K(48, 160)
    P2, P3 = cam["P_rect_02"].reshape(3, 4), cam["P_rect_03"].reshape(3, 4)
    np.testing.assert_allclose(P2[:, :3], K, rtol=1e-6)
    np.testing.assert_allclose(P3[:, :3], K, rtol=1e-6)
    np.testing.assert_allclose((P2[0, 3] - P3[0, 3]) / P2[0, 0], 0.54, rtol=1e-6)
    np.testing.assert_allclose(cam["S_rect_02"], [160, 48])
    np.testing.assert_allclose(cam["R_rect_00"].reshape(3, 3), np.eye(3))
    velo = kitti.read_calib_file(root / date / "calib_velo_to_cam.txt")
    # Velodyne forward (x) is camera forward (z): its x coordinate is the camera depth.
    np.testing.assert_allclose(velo["R"].reshape(3, 3) @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(velo["T"], 0)

    _, drive_dir, seed = info["drives"][0]  # the first train drive
    world = syn.SyntheticWorld(seed, 4)
    for f in range(4):
        for cam_dir, side in (("image_02", "l"), ("image_03", "r")):
            r = world.render(f, side, 48, 160)
            name = f"{f:010d}.png"
            png = cv2.imread(str(drive_dir / cam_dir / "data" / name), cv2.IMREAD_UNCHANGED)
            assert png.shape == (48, 160, 3)
            expected = np.round(r["image"] * 255).astype(np.uint8)
            np.testing.assert_array_equal(png[..., ::-1], expected)
            gt = cv2.imread(
                str(drive_dir / "proj_depth" / "groundtruth" / cam_dir / name), cv2.IMREAD_UNCHANGED
            )
            assert gt.dtype == np.uint16
            finite = r["depth"] < world.far_depth
            np.testing.assert_allclose(
                gt[finite] / 256.0, r["depth"][finite], atol=0.5 / 256 + 1e-6
            )
            assert np.all(gt[~finite] == 0)
            npz = np.load(drive_dir / "proj_depth" / "velodyne" / cam_dir / f"{f:010d}.npz")
            np.testing.assert_array_equal(npz["velodyne_depth"], np.where(finite, r["depth"], 0))
    poses = np.loadtxt(root / "poses" / f"{drive_dir.name}.txt").reshape(-1, 3, 4)
    assert poses.shape == (4, 3, 4)
    np.testing.assert_allclose(poses[0], np.eye(4)[:3], atol=1e-9)
    rel = np.linalg.inv(np.vstack([poses[2], [0, 0, 0, 1]])) @ np.vstack([poses[1], [0, 0, 0, 1]])
    np.testing.assert_allclose(rel, world.relative_pose((1, "l"), (2, "l")), atol=1e-5)


def _devkit_oxts_poses(packets):
    """IMU -> world poses [N,4,4] from OXTS packets, KITTI devkit convention (Mercator with
    scale cos(lat of the first packet), R = Rz(yaw) Ry(pitch) Rx(roll))."""
    radius = 6378137.0
    scale = np.cos(np.radians(packets[0, 0]))
    poses = []
    for lat, lon, alt, roll, pitch, yaw in packets[:, :6]:
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        cy, sy = np.cos(yaw), np.sin(yaw)
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = Rz @ Ry @ Rx
        T[:3, 3] = (
            scale * radius * np.radians(lon),
            scale * radius * np.log(np.tan(np.radians(90 + lat) / 2)),
            alt,
        )
        poses.append(T)
    return np.array(poses)


def test_export_oxts_gives_the_true_motion(exported):
    """Camera motion recovered from the OXTS packets the devkit way equals the world's poses."""
    root, info = exported
    _, drive_dir, seed = info["drives"][0]
    world = syn.SyntheticWorld(seed, 4)
    packets = np.array(
        [np.loadtxt(drive_dir / "oxts" / "data" / f"{f:010d}.txt") for f in range(4)]
    )
    assert packets.shape == (4, 30)
    velo = kitti.read_calib_file(root / "2000_01_01" / "calib_velo_to_cam.txt")
    imu = kitti.read_calib_file(root / "2000_01_01" / "calib_imu_to_velo.txt")
    T_cam_velo, T_velo_imu = np.eye(4), np.eye(4)
    T_cam_velo[:3, :3], T_cam_velo[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    T_velo_imu[:3, :3], T_velo_imu[:3, 3] = imu["R"].reshape(3, 3), imu["T"]
    # Camera 02 = rectified camera 0 here (R_rect_00 = I, P_rect_02[:, 3] = 0, checked above).
    T_world_cam = _devkit_oxts_poses(packets) @ np.linalg.inv(T_cam_velo @ T_velo_imu)
    for target, source in ((1, 0), (1, 2), (3, 2), (0, 3)):
        rel = np.linalg.inv(T_world_cam[source]) @ T_world_cam[target]
        np.testing.assert_allclose(
            rel, world.relative_pose((target, "l"), (source, "l")), atol=2e-5
        )


def test_export_split_files_point_at_files(exported):
    root, info = exported
    for name, sides in (("train_files", {"l", "r"}), ("test_files", {"l"})):
        lines = info[name].read_text().splitlines()
        assert lines and {line.split()[2] for line in lines} == sides
        for line in lines:
            folder, frame, side = line.split()
            cam = "image_02" if side == "l" else "image_03"
            for f in (int(frame) - 1, int(frame), int(frame) + 1):  # neighbours exist
                assert (root / folder / cam / "data" / f"{f:010d}.png").is_file(), line
    assert info["train_files"] == root / "splits" / "synthetic" / "train_files.txt"


def test_export_matches_the_real_kitti_layout(exported, shared_data):
    """Same file names and calibration keys as the real kitti_raw_tiny folder."""
    root, info = exported
    real = shared_data / "kitti_raw_tiny" / "2011_09_26"
    ours = root / "2000_01_01"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        real_calib, our_calib = (
            kitti.read_calib_file(real / name),
            kitti.read_calib_file(ours / name),
        )
        assert set(real_calib) <= set(our_calib), name
        for key in real_calib:  # same number of values per key
            assert real_calib[key].size == our_calib[key].size, (name, key)
    real_drive = real / "2011_09_26_drive_0023_sync"
    drive = info["drives"][0][1]
    for rel in (
        "image_02/data/0000000000.png",
        "image_03/data/0000000000.png",
        "image_02/timestamps.txt",
        "proj_depth/velodyne/image_02/0000000000.npz",
        "oxts/data/0000000000.txt",
        "oxts/timestamps.txt",
        "oxts/dataformat.txt",
    ):
        assert (real_drive / rel).exists() and (drive / rel).exists(), rel
    real_oxts = (real_drive / "oxts" / "data" / "0000000000.txt").read_text().split()
    our_oxts = (drive / "oxts" / "data" / "0000000000.txt").read_text().split()
    assert len(real_oxts) == len(our_oxts) == 30
    assert all("." not in v for v in real_oxts[25:] + our_oxts[25:])  # the 5 integer fields
    real_stamp = (real_drive / "image_02" / "timestamps.txt").read_text().splitlines()[0]
    our_stamp = (drive / "image_02" / "timestamps.txt").read_text().splitlines()[1]
    assert len(real_stamp) == len(our_stamp) and our_stamp.endswith(".100000000")
    real_npz = np.load(real_drive / "proj_depth" / "velodyne" / "image_02" / "0000000000.npz")
    our_npz = np.load(drive / "proj_depth" / "velodyne" / "image_02" / "0000000000.npz")
    assert real_npz.files == our_npz.files
    assert real_npz["velodyne_depth"].dtype == our_npz["velodyne_depth"].dtype
