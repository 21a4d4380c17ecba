"""KITTI odometry metric, trajectories and snippet ATE against independent expectations.

The protocols are those of docs/method.md §8.2 and §8.3.
"""

import math

import numpy as np
import pytest

from fmdepth_jax.evaluation import (
    KITTI_LENGTHS,
    align_scale,
    chain_relative_poses,
    kitti_odometry_errors,
    read_kitti_poses,
    relative_poses,
    snippet_ate,
    snippets_from_trajectory,
    to_homogeneous,
    trajectory_from_target_to_next,
    write_kitti_poses,
)

DEG_PER_100M = 180.0 / math.pi * 100.0  # rad/m -> deg/100 m


# ---------------------------------------------------------------------------------------------
# Independent helpers (written separately from the library on purpose)
# ---------------------------------------------------------------------------------------------


def rodrigues(v):
    """Axis-angle [3] -> rotation [3,3] via the matrix exponential series of the cross matrix."""
    v = np.asarray(v, dtype=np.float64)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out, term = np.eye(3), np.eye(3)
    for n in range(1, 20):
        term = term @ k / n
        out = out + term
    return out


def rot_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rigid(rotation=np.eye(3), translation=(0.0, 0.0, 0.0)):
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def chain_by_loop(rel):
    """abs[0] = I, abs[i+1] = abs[i] @ rel[i], written as a plain loop."""
    poses = [np.eye(4)]
    for step in rel:
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def straight_line(num_frames, step=1.0):
    """Ground truth driving straight along the camera z axis with a constant step (metres)."""
    return np.stack([rigid(translation=(0.0, 0.0, step * i)) for i in range(num_frames)])


def devkit_reference(pred, gt, lengths=KITTI_LENGTHS, step_size=10):
    """The KITTI devkit loop (calcSequenceErrors) re-derived with plain Python scans.

    Returns a list of (first, last, length, r_err rad/m, t_err m/m) in the devkit's loop order.
    Inverse products use np.linalg.solve (inv(A) @ B == solve(A, B)) rather than explicit inverses.
    """
    num = len(gt)
    dist = [0.0]
    for i in range(1, num):
        dx = gt[i - 1][0][3] - gt[i][0][3]
        dy = gt[i - 1][1][3] - gt[i][1][3]
        dz = gt[i - 1][2][3] - gt[i][2][3]
        dist.append(dist[i - 1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    errors = []
    for first in range(0, num, step_size):
        for length in lengths:
            last = -1
            for i in range(first, num):
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1:
                continue
            delta_gt = np.linalg.solve(gt[first], gt[last])
            delta_pred = np.linalg.solve(pred[first], pred[last])
            error = np.linalg.solve(delta_pred, delta_gt)
            d = 0.5 * (error[0][0] + error[1][1] + error[2][2] - 1.0)
            r_err = math.acos(max(min(d, 1.0), -1.0))
            t_err = math.sqrt(error[0][3] ** 2 + error[1][3] ** 2 + error[2][3] ** 2)
            errors.append((first, last, float(length), r_err / length, t_err / length))
    return errors


def pooled(errors):
    """(t_err %, r_err deg/100 m, count) of a devkit_reference list."""
    t = sum(e[4] for e in errors) / len(errors)
    r = sum(e[3] for e in errors) / len(errors)
    return t * 100.0, r * DEG_PER_100M, len(errors)


@pytest.fixture(scope="module")
def gt09(shared_data):
    return read_kitti_poses(shared_data / "kitti_odom_gt_poses" / "09.txt")


@pytest.fixture(scope="module")
def gt09_relative(gt09):
    return np.stack([np.linalg.solve(gt09[i], gt09[i + 1]) for i in range(len(gt09) - 1)])


# ---------------------------------------------------------------------------------------------
# Files, shapes, chaining
# ---------------------------------------------------------------------------------------------


def test_read_matches_loadtxt_and_round_trips(gt09, shared_data, tmp_path):
    raw = np.loadtxt(shared_data / "kitti_odom_gt_poses" / "09.txt").reshape(-1, 3, 4)
    assert gt09.shape == (1591, 4, 4)
    np.testing.assert_array_equal(gt09[:, :3, :], raw)
    np.testing.assert_array_equal(gt09[:, 3, :], np.tile([0.0, 0.0, 0.0, 1.0], (1591, 1)))
    path = tmp_path / "poses.txt"
    write_kitti_poses(path, gt09[:, :3, :])  # [N,3,4] accepted as well
    lines = path.read_text().splitlines()
    assert len(lines) == 1591 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti_poses(path), gt09, rtol=1e-8, atol=1e-12)


def test_bad_pose_file_names_the_line(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text(" ".join(["1"] * 12) + "\n" + " ".join(["1"] * 11) + "\n")
    with pytest.raises(ValueError, match=r"line 2: expected 12 numbers"):
        read_kitti_poses(path)


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"\(5, 3, 3\)"):
        kitti_odometry_errors(np.zeros((5, 3, 3)), np.zeros((5, 3, 3)))
    with pytest.raises(ValueError, match=r"\(4, 4, 4\).*\(5, 4, 4\)"):
        kitti_odometry_errors(straight_line(4), straight_line(5))
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        to_homogeneous(np.zeros((2, 4)))


def test_chain_order_by_hand():
    # rel[0]: camera 1 is camera 0 turned +90 deg about y; rel[1]: camera 2 is 1 m along camera 1's x.
    # P2 = rel0 @ rel1, so camera 2 sits at Ry(90) @ (1, 0, 0) = (0, 0, -1) in the world.
    rel = np.stack([rigid(rot_y(math.pi / 2)), rigid(translation=(1.0, 0.0, 0.0))])
    poses = chain_relative_poses(rel)
    np.testing.assert_allclose(poses[2][:3, 3], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(poses[0], np.eye(4))


def test_network_target_to_next_is_inverted():
    # Camera advancing 1 m along z per frame: a point 5 m ahead in frame i is 4 m ahead in frame i+1,
    # so the network's target(i) -> source(i+1) transform is a translation by -1 along z.
    target_to_next = np.stack([rigid(translation=(0.0, 0.0, -1.0))] * 3)
    poses = trajectory_from_target_to_next(target_to_next)
    np.testing.assert_allclose(poses[:, 2, 3], [0.0, 1.0, 2.0, 3.0], atol=1e-12)


def test_chain_and_relative_round_trip_on_09(gt09, gt09_relative):
    np.testing.assert_allclose(relative_poses(gt09), gt09_relative, atol=1e-9)
    np.testing.assert_allclose(
        chain_relative_poses(gt09_relative), chain_by_loop(gt09_relative), atol=1e-9
    )
    np.testing.assert_allclose(
        chain_relative_poses(gt09_relative, initial=gt09[0]), gt09, atol=1e-6
    )
    inverted = np.linalg.inv(gt09_relative)
    np.testing.assert_allclose(
        trajectory_from_target_to_next(inverted, initial=gt09[0]), gt09, atol=1e-6
    )
    with pytest.raises(ValueError, match="unknown convention"):
        chain_relative_poses(gt09_relative, convention="forward")


# ---------------------------------------------------------------------------------------------
# KITTI metric
# ---------------------------------------------------------------------------------------------


def test_ground_truth_against_itself_is_zero_and_segment_count_09(gt09):
    result = kitti_odometry_errors(gt09, gt09)
    assert result["t_err"] < 1e-9
    assert result["r_err"] < 1e-4
    reference = devkit_reference(gt09, gt09)
    assert result["num_segments"] == len(reference)
    np.testing.assert_array_equal(result["segments"]["first"], [e[0] for e in reference])
    np.testing.assert_array_equal(result["segments"]["last"], [e[1] for e in reference])
    for length in KITTI_LENGTHS:
        assert result["per_length"][length]["num_segments"] == sum(
            e[2] == length for e in reference
        )
    print(
        f"sequence 09: {result['num_segments']} segments "
        f"({ {k: v['num_segments'] for k, v in result['per_length'].items()} })"
    )


def _expected_straight_line(num_frames, per_segment):
    """Pooled mean of per_segment(length) over the segments of a 1 m-step straight line.

    With dist[i] = i exactly, the strict rule puts the last frame at first + length + 1; start
    frames 0, 10, ... qualify while first + length + 1 <= num_frames - 1.
    """
    values = []
    for first in range(0, num_frames, 10):
        for length in KITTI_LENGTHS:
            if first + length + 1 <= num_frames - 1:
                values.append(per_segment(length))
    return sum(values) / len(values), len(values)


def test_one_percent_scale_error_on_straight_line():
    num_frames = 1200
    rel = np.stack([rigid(translation=(0.0, 0.0, 1.01))] * (num_frames - 1))
    result = kitti_odometry_errors(chain_relative_poses(rel), straight_line(num_frames))
    # |t_E| = 0.01 * (length + 1) metres over a segment spanning length + 1 frames.
    expected, count = _expected_straight_line(num_frames, lambda L: 0.01 * (L + 1) / L)
    assert result["num_segments"] == count
    assert result["t_err"] == pytest.approx(100 * expected, rel=1e-9)
    assert result["t_err"] == pytest.approx(1.0, rel=0.01)
    assert result["r_err"] < 1e-6
    assert result["per_length"][100]["t_err"] == pytest.approx(1.01, rel=1e-9)


def test_one_percent_scale_error_on_09(gt09, gt09_relative):
    rel = gt09_relative.copy()
    rel[:, :3, 3] *= 1.01
    pred = chain_by_loop(rel)
    result = kitti_odometry_errors(pred, gt09)
    reference = devkit_reference(pred, gt09)
    t_ref, r_ref, count = pooled(reference)
    assert result["num_segments"] == count
    assert result["t_err"] == pytest.approx(t_ref, rel=1e-7)
    # Analytically dP = [R, 1.01 t], dG = [R, t], so E = [I, -0.01 R^T t] and |t_E| = 0.01 |t|:
    # the segment's chord |p_last - p_first|, not its path length. On the curved roads of 09 the
    # chord is well below the length for long segments, so the devkit reports less than 1 %.
    positions = gt09[:, :3, 3]
    chords = [np.linalg.norm(positions[e[1]] - positions[e[0]]) / e[2] for e in reference]
    assert result["t_err"] == pytest.approx(100 * 0.01 * np.mean(chords), rel=1e-7)
    assert 0.9 < result["per_length"][100]["t_err"] <= 1.0101  # short segments: chord ~ path
    assert result["t_err"] < 1.0
    assert result["r_err"] < 1e-3
    print(
        f"1 % scale error on 09: t_err {result['t_err']:.4f} %, per length "
        f"{ {k: round(v['t_err'], 3) for k, v in result['per_length'].items()} }"
    )


def test_constant_yaw_drift_gives_predicted_rotation_error():
    num_frames, delta = 1000, 2e-4  # rad per frame
    rel = np.stack([rigid(rot_y(delta), (0.0, 0.0, 1.0))] * (num_frames - 1))
    result = kitti_odometry_errors(chain_relative_poses(rel), straight_line(num_frames))
    # A segment spans n = length + 1 frames; R_E = Ry(-n delta), so the angle is (length + 1) delta.
    expected, count = _expected_straight_line(num_frames, lambda L: (L + 1) * delta / L)
    assert result["num_segments"] == count
    assert result["r_err"] == pytest.approx(expected * DEG_PER_100M, rel=1e-7)
    assert result["per_length"][100]["r_err"] == pytest.approx(
        101 * delta / 100 * DEG_PER_100M, rel=1e-7
    )
    # Sanity on units: 2e-4 rad/m ~ 1.15 deg/100 m.
    assert 1.1 < result["r_err"] < 1.2


def test_noisy_trajectory_matches_independent_devkit_loop(gt09, gt09_relative):
    rng = np.random.default_rng(2020)
    rel = np.stack(
        [
            step @ rigid(rodrigues(rng.normal(0.0, 1e-3, 3)), rng.normal(0.0, 0.02, 3))
            for step in gt09_relative
        ]
    )
    pred = chain_by_loop(rel)
    result = kitti_odometry_errors(pred, gt09)
    reference = devkit_reference(pred, gt09)
    t_ref, r_ref, count = pooled(reference)
    assert result["num_segments"] == count
    assert result["t_err"] == pytest.approx(t_ref, rel=1e-6)
    assert result["r_err"] == pytest.approx(r_ref, rel=1e-6)
    np.testing.assert_allclose(result["segments"]["t_err"], [e[4] for e in reference], rtol=1e-6)
    np.testing.assert_allclose(result["segments"]["r_err"], [e[3] for e in reference], rtol=1e-6)
    for length in KITTI_LENGTHS:
        chosen = [e for e in reference if e[2] == length]
        assert result["per_length"][length]["t_err"] == pytest.approx(
            100 * sum(e[4] for e in chosen) / len(chosen), rel=1e-6
        )
    assert result["t_err"] > 0.5 and result["r_err"] > 0.1  # the noise is visible
    print(f"noisy 09: t_err {result['t_err']:.3f} %, r_err {result['r_err']:.3f} deg/100 m")


def test_too_short_trajectory_is_an_error():
    with pytest.raises(ValueError, match="shorter than the shortest segment"):
        kitti_odometry_errors(straight_line(50), straight_line(50))


# ---------------------------------------------------------------------------------------------
# Scale alignment
# ---------------------------------------------------------------------------------------------


def test_align_scale_recovers_known_scale(gt09, gt09_relative):
    rel = gt09_relative.copy()
    rel[:, :3, 3] *= 0.3  # monocular prediction at the wrong scale
    pred = chain_by_loop(rel)
    scaled, scale = align_scale(pred, gt09)
    assert scale == pytest.approx(1 / 0.3, rel=1e-6)
    np.testing.assert_allclose(scaled[:, :3, 3], gt09[:, :3, 3], atol=1e-4)
    assert kitti_odometry_errors(scaled, gt09)["t_err"] < 1e-5


def test_align_scale_is_least_squares(gt09):
    rng = np.random.default_rng(7)
    pred = gt09.copy()
    pred[:, :3, 3] = 0.5 * gt09[:, :3, 3] + rng.normal(0.0, 1.0, (len(gt09), 3))
    pred[0] = np.eye(4)
    _, scale = align_scale(pred, gt09)
    gt_positions = gt09[:, :3, 3] - gt09[0, :3, 3]  # gt09[0] is the identity up to 1e-10
    solution = np.linalg.lstsq(pred[:, :3, 3].reshape(-1, 1), gt_positions.reshape(-1), rcond=None)[
        0
    ]
    assert scale == pytest.approx(float(solution[0]), rel=1e-6)


def _horn_rotation(p_c: np.ndarray, g_c: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum |g_c - R p_c|^2 by Horn's quaternion method (1987): the unit
    eigenvector of the largest eigenvalue of the symmetric 4x4 matrix built from M = sum p_c g_c^T."""
    M = p_c.T @ g_c
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = M
    N = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    w, x, y, z = np.linalg.eigh(N)[1][:, -1]
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def test_umeyama_scale_against_the_closed_form_of_a_similarity_fit(gt09):
    """A drifting prediction at a known wrong scale (0.4, rotated by a slow yaw drift and offset):
    the Umeyama scale equals the independent closed form (rotation by Horn's quaternion method,
    then the scale minimising sum |s R p_c - g_c|^2: sum g_c . R p_c / sum |p_c|^2), recovers 1/0.4
    without the drift, and differs from the least-squares scale about the first camera with it."""
    g = gt09[:, :3, 3] - gt09[0, :3, 3]
    n = len(g)
    yaw = np.linspace(0.0, 0.15, n)  # radians of heading drift along the sequence
    drift = (
        np.stack([np.cos(yaw), np.zeros(n), np.sin(yaw)], 1),
        np.stack([-np.sin(yaw), np.zeros(n), np.cos(yaw)], 1),
    )
    drifted = np.stack([np.sum(g * drift[0], 1), g[:, 1], np.sum(g * drift[1], 1)], 1)
    pred = gt09.copy()
    pred[:, :3, 3] = 0.4 * drifted + np.array([3.0, -1.0, 2.0])
    pred[0, :3, 3] = np.array([3.0, -1.0, 2.0])
    p = (np.linalg.inv(pred[0]) @ pred)[:, :3, 3]
    p_c, g_c = p - p.mean(0), g - g.mean(0)
    R = _horn_rotation(p_c, g_c)
    expected = float(np.sum(g_c * (p_c @ R.T)) / np.sum(p_c * p_c))
    _, scale = align_scale(pred, gt09, method="umeyama")
    assert scale == pytest.approx(expected, rel=1e-9)
    _, least_squares = align_scale(pred, gt09)
    assert abs(least_squares - scale) > 0.01 * scale  # the two fits differ on a drifting trajectory
    exact = gt09.copy()
    exact[:, :3, 3] = 0.4 * g
    assert align_scale(exact, gt09, method="umeyama")[1] == pytest.approx(2.5, rel=1e-9)
    with pytest.raises(ValueError, match="method='median'"):
        align_scale(exact, gt09, method="median")


# ---------------------------------------------------------------------------------------------
# Snippet ATE
# ---------------------------------------------------------------------------------------------


def test_snippets_from_trajectory_windows(gt09):
    snippets = snippets_from_trajectory(gt09[:12], length=5)
    assert snippets.shape == (8, 5, 4, 4)
    np.testing.assert_array_equal(snippets[3], gt09[3:8])


def test_snippet_ate_zero_for_perfect_and_scaled(gt09):
    gt = snippets_from_trajectory(gt09[:40])
    assert snippet_ate(gt, gt)["ate_mean"] == pytest.approx(0.0, abs=1e-9)
    # Same snippets in another world frame and at another scale: the per-snippet alignment to the
    # first camera and the least-squares scale remove both.
    world = rigid(rodrigues([0.3, -1.0, 0.2]), (5.0, -2.0, 7.0))
    pred = np.stack([world @ rigid(p[:3, :3], p[:3, 3] * 3.0) for p in gt09[:40]])
    result = snippet_ate(snippets_from_trajectory(pred), gt)
    assert result["ate_mean"] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(result["scales"], 1 / 3, rtol=1e-6)


def test_snippet_ate_hand_worked():
    # gt positions z = 0..4; pred z doubled plus x = 0, 1, -1, 1, -1.
    # s = sum(g.p)/sum(p.p) = 2*30 / (4*30 + 4) = 15/31; residuals: z (2s-1) z_k = -z_k/31,
    # x s x_k; sum of squares = 30/961 + 4*225/961 = 30/31 -> RMSE = sqrt(30/31 / 5) = sqrt(6/31).
    gt = np.stack([rigid(translation=(0.0, 0.0, float(k))) for k in range(5)])[None]
    xs = [0.0, 1.0, -1.0, 1.0, -1.0]
    pred = np.stack([rigid(translation=(xs[k], 0.0, 2.0 * k)) for k in range(5)])[None]
    result = snippet_ate(pred, gt)
    assert result["scales"][0] == pytest.approx(15 / 31, rel=1e-12)
    assert result["ate_mean"] == pytest.approx(math.sqrt(6 / 31), rel=1e-12)
    monodepth2 = snippet_ate(pred, gt, monodepth2_normalisation=True)
    assert monodepth2["ate_mean"] == pytest.approx(math.sqrt(30 / 31) / 5, rel=1e-12)
    # Two snippets (this one and a perfect one): mean sqrt(6/31)/2, std sqrt(6/31)/2.
    both = snippet_ate(np.concatenate([pred, gt]), np.concatenate([gt, gt]))
    assert both["ate_mean"] == pytest.approx(math.sqrt(6 / 31) / 2, rel=1e-12)
    assert both["ate_std"] == pytest.approx(math.sqrt(6 / 31) / 2, rel=1e-12)
