"""Eigen-split depth metrics against values worked out by hand (docs/method.md §8.1)."""

import math

import numpy as np
import pytest

from fmdepth_jax.evaluation import (
    depth,
    depth_metrics,
    disparity_to_depth,
    evaluate_depth,
    format_depth_table,
    garg_crop_mask,
    relative_error_map,
    resize_disparity_to_gt,
)

# A 2x3 pair, crop=None, no scaling. The pixel with gt = 0 is invalid; the 5 valid pixels are
#   gt  pred  |g-p|/g   (g-p)^2/g  (g-p)^2  max(g/p, p/g)
#   1   1     0         0          0        1
#   2   3     0.5       0.5        1        1.5
#   4   2     0.5       1          4        2
#   8   8     0         0          0        1
#   10  18    0.8       6.4        64       1.8
# abs_rel = 1.8/5 = 0.36, sq_rel = 7.9/5 = 1.58, rmse = sqrt(69/5),
# rmse_log = sqrt((ln(2/3)^2 + ln(2)^2 + ln(10/18)^2)/5),
# a1: ratio < 1.25 -> {1, 1} -> 2/5; a2: < 1.5625 adds 1.5 -> 3/5; a3: < 1.953125 adds 1.8 -> 4/5.
HAND_GT = np.array([[1.0, 2.0, 4.0], [8.0, 10.0, 0.0]], np.float32)
HAND_PRED = np.array([[1.0, 3.0, 2.0], [8.0, 18.0, 5.0]], np.float32)
HAND_EXPECTED = {
    "abs_rel": 0.36,
    "sq_rel": 1.58,
    "rmse": math.sqrt(69 / 5),
    "rmse_log": math.sqrt((math.log(2 / 3) ** 2 + math.log(2) ** 2 + math.log(10 / 18) ** 2) / 5),
    "a1": 0.4,
    "a2": 0.6,
    "a3": 0.8,
}


def _random_pair(seed, shape=(6, 8)):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(2.0, 60.0, shape).astype(np.float32)
    pred = rng.uniform(2.0, 60.0, shape).astype(np.float32)
    return gt, pred


def test_hand_worked_metrics():
    m = depth_metrics(HAND_GT, HAND_PRED, median_scaling=False, crop=None)
    for key, value in HAND_EXPECTED.items():
        assert m[key] == pytest.approx(value, rel=1e-6), key
    assert m["ratio"] == 1.0
    assert m["num_valid"] == 5


def test_identity_gives_perfect_scores():
    gt, _ = _random_pair(0)
    m = depth_metrics(gt, gt.copy(), crop=None)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-7)
    assert m["rmse"] == pytest.approx(0.0, abs=1e-5)
    assert m["a1"] == 1.0
    assert m["ratio"] == pytest.approx(1.0)


def test_median_scaling_recovers_factor_two():
    gt, _ = _random_pair(1)
    m = depth_metrics(gt, gt / 2, median_scaling=True, crop=None)
    assert m["ratio"] == pytest.approx(2.0, rel=1e-7)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert m["a1"] == 1.0
    # Without scaling every prediction is half the truth: abs_rel = 0.5 exactly, δ = 2 fails all.
    unscaled = depth_metrics(gt, gt / 2, median_scaling=False, crop=None)
    assert unscaled["abs_rel"] == pytest.approx(0.5, rel=1e-6)
    assert unscaled["a3"] == 0.0


def test_median_ratio_matches_numpy_median_on_valid_pixels():
    gt, pred = _random_pair(2)
    gt[0, :3] = 0.0  # invalid pixels must not enter the medians
    pred[0, :3] = 1e4
    valid = gt > 0
    expected_ratio = np.median(gt[valid]) / np.median(pred[valid])
    m = depth_metrics(gt, pred, crop=None)
    assert m["ratio"] == pytest.approx(float(expected_ratio), rel=1e-6)


def test_fixed_scale_overrides_median_scaling():
    gt, _ = _random_pair(3)
    pred = gt / 36.0 * 1.1  # stereo-scale prediction 10 % too far
    m = depth_metrics(gt, pred, scale=36.0, crop=None)
    assert m["ratio"] == 36.0
    # |g - 1.1 g| / g = 0.1 at every pixel.
    assert m["abs_rel"] == pytest.approx(0.1, rel=1e-5)
    median = depth_metrics(gt, pred, crop=None)
    assert median["abs_rel"] == pytest.approx(0.0, abs=1e-6)


def test_predictions_are_clamped_after_scaling():
    gt = np.array([[40.0, 1.0]], np.float32)
    pred = np.array([[1000.0, 1e-6]], np.float32)
    m = depth_metrics(gt, pred, median_scaling=False, crop=None)
    # Clamped to 80 and 1e-3: |40-80|/40 = 1, |1-0.001|/1 = 0.999 -> mean 0.9995.
    assert m["abs_rel"] == pytest.approx((1.0 + 0.999) / 2, rel=1e-6)
    # rmse: sqrt((40^2 + 0.999^2) / 2)
    assert m["rmse"] == pytest.approx(math.sqrt((40.0**2 + 0.999**2) / 2), rel=1e-6)
    custom = depth_metrics(gt, pred, median_scaling=False, crop=None, max_depth=50.0)
    assert custom["abs_rel"] == pytest.approx((10.0 / 40.0 + 0.999) / 2, rel=1e-6)


def test_min_max_depth_filtering_is_strict():
    # Valid pixels: pred == gt. Invalid ones (0, 1e-3 itself, 80 itself, 95) carry wild predictions.
    gt = np.array([[5.0, 0.0, 1e-3], [80.0, 95.0, 30.0]], np.float64)
    pred = np.array([[5.0, 70.0, 70.0], [0.5, 0.5, 30.0]], np.float64)
    m = depth_metrics(gt, pred, median_scaling=False, crop=None)
    assert m["num_valid"] == 2
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert m["a1"] == 1.0
    narrow = depth_metrics(
        gt, pred, median_scaling=False, crop=None, min_depth=10.0, max_depth=50.0
    )
    assert narrow["num_valid"] == 1


def test_garg_crop_boundaries_at_kitti_size():
    mask = garg_crop_mask(375, 1242)
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    assert (rows[0], rows[-1] + 1) == (153, 371)
    assert (cols[0], cols[-1] + 1) == (44, 1197)
    assert mask.sum() == (371 - 153) * (1197 - 44)  # a full rectangle


def test_garg_crop_excludes_outside_pixels():
    height, width = 40, 100  # crop rows 16:39, columns 3:96
    gt = np.full((height, width), 10.0, np.float32)
    pred = np.full((height, width), 10.0, np.float32)
    pred[:16] = 70.0
    pred[39:] = 70.0
    pred[:, :3] = 70.0
    pred[:, 96:] = 70.0
    m = depth_metrics(gt, pred, median_scaling=False, crop="garg")
    assert m["num_valid"] == (39 - 16) * (96 - 3)
    assert m["abs_rel"] == 0.0
    uncropped = depth_metrics(gt, pred, median_scaling=False, crop=None)
    assert uncropped["abs_rel"] > 1.0


def test_relative_error_map_by_hand():
    # The hand-worked pair: |g-p|/g at the five valid pixels, NaN at the invalid one.
    errors = relative_error_map(HAND_GT, HAND_PRED, median_scaling=False, crop=None)
    expected = np.array([[0.0, 0.5, 0.5], [0.0, 0.8, np.nan]], np.float32)
    np.testing.assert_allclose(errors, expected, atol=1e-7)
    # Median scaling: gt 10 everywhere, pred 5 with one pixel at 20 -> ratio 2, that pixel 40 -> 3.
    pred = np.full((3, 3), 5.0, np.float32)
    pred[1, 1] = 20.0
    errors = relative_error_map(np.full((3, 3), 10.0, np.float32), pred, crop=None)
    assert errors[1, 1] == pytest.approx(3.0) and np.count_nonzero(errors) == 1


def test_relative_error_map_averages_to_the_images_abs_rel_with_its_crop():
    rng = np.random.default_rng(4)
    gt = np.where(rng.random((375, 1242)) < 0.1, rng.uniform(1, 90, (375, 1242)), 0.0)
    pred = rng.uniform(0.5, 40, (375, 1242)).astype(np.float32)
    errors = relative_error_map(gt, pred)
    assert np.nanmean(errors) == pytest.approx(depth_metrics(gt, pred)["abs_rel"], rel=1e-6)
    scored = np.isfinite(errors)
    assert not scored[~garg_crop_mask(375, 1242)].any() and not scored[gt >= 80].any()
    with pytest.raises(ValueError, match=r"relative_error_map needs gt and pred .*\(2, 3\)"):
        relative_error_map(HAND_GT, pred)


def test_shape_mismatch_names_both_shapes():
    with pytest.raises(ValueError, match=r"\(4, 5\).*\(8, 10\)"):
        depth_metrics(np.ones((4, 5)), np.ones((8, 10)))


def test_no_valid_pixels_is_an_error():
    with pytest.raises(ValueError, match="no valid ground-truth pixels"):
        depth_metrics(np.zeros((3, 3)), np.ones((3, 3)), crop=None)


def test_unknown_crop_is_an_error():
    with pytest.raises(ValueError, match="unknown crop"):
        depth_metrics(np.ones((3, 3)), np.ones((3, 3)), crop="eigen")


def test_resize_disparity_bilinear_and_inverse():
    # OpenCV bilinear with pixel-centre alignment, 2x up-sampling of [a, b]: output centre x_out maps
    # to x_in = (x_out + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25 -> a, 0.75a+0.25b, 0.25a+0.75b, b
    # (border replicated). The same holds along rows.
    disp = np.array([[0.1, 0.5], [0.3, 0.7]], np.float32)
    up = resize_disparity_to_gt(disp, (4, 4))
    weights = np.array([[1.0, 0.0], [0.75, 0.25], [0.25, 0.75], [0.0, 1.0]])
    expected = weights @ disp @ weights.T
    np.testing.assert_allclose(up, expected, rtol=1e-5)
    np.testing.assert_allclose(resize_disparity_to_gt(disp[..., None], (4, 4)), expected, rtol=1e-5)
    np.testing.assert_allclose(disparity_to_depth(up), 1.0 / expected, rtol=1e-5)
    with pytest.raises(ValueError, match="non-positive"):
        disparity_to_depth(np.array([0.5, 0.0]))


def test_evaluate_depth_averages_and_ratio_spread():
    gt_a, _ = _random_pair(4)
    gt_b, _ = _random_pair(5, shape=(5, 7))  # images may differ in size
    preds = [gt_a / 2, gt_b / 4 * 1.2]
    results = evaluate_depth([gt_a, gt_b], preds, crop=None)
    rows = [depth_metrics(g, p, crop=None) for g, p in zip([gt_a, gt_b], preds)]
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
        assert results[key] == pytest.approx((rows[0][key] + rows[1][key]) / 2, rel=1e-9)
    # Ratios 2 and 4/1.2 = 10/3: median 8/3, std of [2, 10/3] / (8/3) = [0.75, 1.25] -> 0.25.
    assert results["ratio_median"] == pytest.approx(8 / 3, rel=1e-6)
    assert results["ratio_std"] == pytest.approx(0.25, rel=1e-5)
    assert results["num_images"] == 2


def test_evaluate_depth_from_disparities():
    gt = np.full((8, 12), 20.0, np.float32)
    disp = np.full((4, 6), 1.0 / 10.0, np.float32)  # depth 10 everywhere after resize and inversion
    results = evaluate_depth([gt], [disp], preds_are_disparities=True, crop=None)
    assert results["ratio_median"] == pytest.approx(2.0, rel=1e-6)
    assert results["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="image 0"):
        evaluate_depth([np.zeros((4, 4))], [np.ones((4, 4))], crop=None)


def test_format_depth_table_layout():
    table = format_depth_table(
        {
            "FeatDepth M": {
                "abs_rel": 0.104,
                "sq_rel": 0.729,
                "rmse": 4.481,
                "rmse_log": 0.179,
                "a1": 0.893,
                "a2": 0.965,
                "a3": 0.984,
            },
            "ours": HAND_EXPECTED,
        }
    )
    lines = table.splitlines()
    assert lines[0] == "| setting | abs_rel | sq_rel | rmse | rmse_log | δ1 | δ2 | δ3 |"
    assert lines[1] == "|---|---|---|---|---|---|---|---|"
    assert lines[2] == "| FeatDepth M | 0.104 | 0.729 | 4.481 | 0.179 | 0.893 | 0.965 | 0.984 |"
    # rmse = sqrt(13.8) = 3.7148; rmse_log = sqrt((0.1644 + 0.4805 + 0.3455) / 5) = sqrt(0.1981) = 0.4451.
    assert lines[3] == "| ours | 0.360 | 1.580 | 3.715 | 0.445 | 0.400 | 0.600 | 0.800 |"
    with pytest.raises(KeyError, match="a3"):
        format_depth_table({"broken": {"abs_rel": 0.1}})


def test_comparison_sentence_states_the_ratios_and_the_verdict():
    row = lambda a, d: {"abs_rel": a, "a1": d}
    settings = {
        "model (median scaling)": row(0.13, 0.82),
        "constant depth (median scaling)": row(0.52, 0.33),
        "layout prior (median scaling)": row(0.20, 0.74),
    }
    s = depth.comparison_sentence(settings)
    # 0.13 / 0.52 = 0.25, 0.13 / 0.20 = 0.65
    assert s == (
        "abs_rel 0.130: 0.25x the constant map's, 0.65x the layout prior's; δ1 0.820 against "
        "0.740 for the layout prior: better than both in abs_rel and δ1."
    )
    settings["model (median scaling)"] = row(0.18, 0.70)  # better abs_rel than the prior, worse δ1
    assert depth.comparison_sentence(settings).endswith(
        "better than the constant map in abs_rel and δ1."
    )
    assert depth.comparison_sentence({"other": row(1, 1)}) is None
    settings["model, textureless pixels"] = row(0.171, 0.72)
    assert depth.comparison_sentence(settings).endswith(
        "better than the constant map in abs_rel and δ1."
    )
    settings["layout prior, textureless pixels"] = row(0.2049, 0.70)
    assert depth.comparison_sentence(settings).endswith(
        "in abs_rel and δ1; textureless pixels: abs_rel 0.171 against 0.205 for the layout prior."
    )
    del settings["model, textureless pixels"]  # the prior's row alone adds nothing
    assert depth.comparison_sentence(settings).endswith(
        "better than the constant map in abs_rel and δ1."
    )
