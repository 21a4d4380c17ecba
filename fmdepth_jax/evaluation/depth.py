"""Depth evaluation on the KITTI Eigen split (docs/method.md §8.1), host-side numpy.

The pipeline for one test image is:

    disp  = resize_disparity_to_gt(pred_disp, gt.shape)   # bilinear, OpenCV
    depth = disparity_to_depth(disp)                      # 1 / disp
    row   = depth_metrics(gt, depth, ...)                 # Garg crop, scaling, clamping, metrics

and `evaluate_depth` averages the per-image rows over the split. Everything here is plain numpy
(no jax import), so evaluating 697 images is a matter of seconds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

# Fractions of the image height / width that bound the crop of Garg et al. (ECCV 2016), as used by
# Monodepth2 and FeatDepth: the sky rows and the lidar-less borders are dropped.
GARG_CROP_FRACTIONS = (0.40810811, 0.99189189, 0.03594771, 0.96405229)

# Order of the metric columns in tables and in `evaluate_depth` outputs.
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Table headings of the paper's tables (docs/method.md §10) for each metric.
_TABLE_HEADINGS = {
    "abs_rel": "abs_rel",
    "sq_rel": "sq_rel",
    "rmse": "rmse",
    "rmse_log": "rmse_log",
    "a1": "δ1",
    "a2": "δ2",
    "a3": "δ3",
}


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """Boolean mask [height, width], True inside the Garg crop.

    Rows int(0.40810811*H) : int(0.99189189*H), columns int(0.03594771*W) : int(0.96405229*W)
    (half-open, truncation as in the reference). At 375x1242: rows 153:371, columns 44:1197.
    """
    if height <= 0 or width <= 0:
        raise ValueError(
            f"garg_crop_mask needs a positive image size, got height={height}, width={width}"
        )
    top, bottom, left, right = GARG_CROP_FRACTIONS
    mask = np.zeros((height, width), dtype=bool)
    mask[int(top * height) : int(bottom * height), int(left * width) : int(right * width)] = True
    return mask


def _crop_mask(crop: str | None, shape: tuple[int, int]) -> np.ndarray:
    if crop is None:
        return np.ones(shape, dtype=bool)
    if crop == "garg":
        return garg_crop_mask(*shape)
    raise ValueError(f"unknown crop {crop!r}: use 'garg' (Eigen split) or None (no crop)")


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """The seven standard metrics on matched 1-D arrays of positive depths (metres), no masking.

    abs_rel = mean(|gt-pred|/gt), sq_rel = mean((gt-pred)^2/gt), rmse = sqrt(mean((gt-pred)^2)),
    rmse_log = sqrt(mean((log gt - log pred)^2)), a_k = fraction with max(gt/pred, pred/gt) < 1.25^k.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    ratio = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


def _scaled_valid_depths(
    gt: np.ndarray,
    pred: np.ndarray,
    median_scaling: bool,
    scale: float | None,
    crop: str | None,
    min_depth: float,
    max_depth: float,
    caller: str = "depth_metrics",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The protocol of `depth_metrics` up to the errors: (valid [H,W] bool, gt [V] and the scaled,
    clamped pred [V] float64 at the valid pixels, the ratio applied)."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise ValueError(
            f"{caller} needs gt and pred of the same [H,W] shape, got gt {gt.shape} and pred "
            f"{pred.shape}; resize the predicted disparity to the ground-truth size first "
            "(resize_disparity_to_gt) and pass single images, not batches"
        )
    if not min_depth < max_depth:
        raise ValueError(f"min_depth ({min_depth}) must be below max_depth ({max_depth})")

    valid = (gt > min_depth) & (gt < max_depth) & _crop_mask(crop, gt.shape)
    if not valid.any():
        raise ValueError(
            f"no valid ground-truth pixels in this image of shape {gt.shape}: none has "
            f"{min_depth} < gt < {max_depth} inside crop={crop!r}; check that gt is in metres with "
            "0 for missing returns, and that it is not an empty lidar map"
        )
    gt_valid = gt[valid].astype(np.float64)
    pred_valid = pred[valid].astype(np.float64)
    if not np.all(np.isfinite(pred_valid)):
        raise ValueError(
            f"pred contains {int(np.sum(~np.isfinite(pred_valid)))} non-finite values on "
            "valid ground-truth pixels; check the disparity -> depth conversion"
        )

    if scale is not None:
        ratio = float(scale)
    elif median_scaling:
        median_pred = float(np.median(pred_valid))
        if median_pred <= 0:
            raise ValueError(
                f"median of pred over the valid pixels is {median_pred}; median scaling "
                "needs positive predicted depths"
            )
        ratio = float(np.median(gt_valid)) / median_pred
    else:
        ratio = 1.0
    # Scale first, then clamp (the order of the reference evaluation).
    pred_valid = np.clip(pred_valid * ratio, min_depth, max_depth)

    return valid, gt_valid, pred_valid, ratio


def depth_metrics(
    gt: np.ndarray,
    pred: np.ndarray,
    *,
    median_scaling: bool = True,
    scale: float | None = None,
    crop: str | None = "garg",
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> dict[str, float]:
    """Eigen-split metrics of a predicted depth map against its ground truth (docs/method.md §8.1).

    Args:
      gt: [H,W] ground-truth depth in metres, 0 (or anything outside (min_depth, max_depth)) = invalid.
      pred: [H,W] predicted depth at the SAME size as gt; resizing is the caller's job
        (`resize_disparity_to_gt` + `disparity_to_depth`).
      median_scaling: monocular protocol, multiply pred by median(gt)/median(pred) over the valid
        pixels. Ignored when `scale` is given.
      scale: fixed factor instead of median scaling (36 for stereo-trained MS models on KITTI,
        the config's `eval.stereo_scale`). Takes precedence over `median_scaling`.
      crop: "garg" (Eigen protocol) or None.
      min_depth, max_depth: valid pixels satisfy min_depth < gt < max_depth (strict); the scaled
        prediction is clamped to [min_depth, max_depth].

    Returns:
      dict with abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3 and `ratio`, the factor that was applied
      to pred (median ratio, fixed scale, or 1.0), plus `num_valid` pixels.
    """
    valid, gt_valid, pred_valid, ratio = _scaled_valid_depths(
        gt, pred, median_scaling, scale, crop, min_depth, max_depth
    )
    metrics = compute_depth_errors(gt_valid, pred_valid)
    metrics["ratio"] = ratio
    metrics["num_valid"] = int(valid.sum())
    return metrics


def relative_error_map(
    gt: np.ndarray,
    pred: np.ndarray,
    *,
    median_scaling: bool = True,
    scale: float | None = None,
    crop: str | None = "garg",
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> np.ndarray:
    """|pred - gt| / gt at each pixel that `depth_metrics` scores, NaN elsewhere: float32 [H,W].

    The same validity, crop, scaling and clamping as `depth_metrics` (arguments as there), so the
    map's nanmean is that image's abs_rel; for pictures of where a prediction errs.
    """
    valid, gt_valid, pred_valid, _ = _scaled_valid_depths(
        gt, pred, median_scaling, scale, crop, min_depth, max_depth, "relative_error_map"
    )
    errors = np.full(valid.shape, np.nan, np.float32)
    errors[valid] = np.abs(pred_valid - gt_valid) / gt_valid
    return errors


def resize_disparity_to_gt(disp: np.ndarray, gt_shape: Sequence[int]) -> np.ndarray:
    """Bilinearly resize a predicted disparity [h,w] (or [h,w,1]) to gt_shape (H, W) with OpenCV.

    Disparity, not depth, is resized (as the reference does): interpolating 1/depth behaves better at
    occlusion edges. Pass the scaled disparity (`disp_to_depth`'s first output), not the sigmoid.
    Returns float32 [H,W].
    """
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim == 3 and disp.shape[-1] == 1:
        disp = disp[..., 0]
    if disp.ndim != 2:
        raise ValueError(
            f"resize_disparity_to_gt expects one disparity map [h,w] or [h,w,1], got shape "
            f"{disp.shape}"
        )
    if len(gt_shape) != 2:
        raise ValueError(f"gt_shape must be (H, W), got {tuple(gt_shape)}")
    height, width = int(gt_shape[0]), int(gt_shape[1])
    # cv2.resize takes (width, height); INTER_LINEAR uses pixel-centre alignment.
    return cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR)


def disparity_to_depth(disp: np.ndarray) -> np.ndarray:
    """depth = 1 / disp for a positive disparity map (any shape); raises on non-positive values."""
    disp = np.asarray(disp)
    bad = ~(disp > 0)
    if bad.any():
        raise ValueError(
            f"disparity of shape {disp.shape} has {int(bad.sum())} non-positive or NaN "
            "values; depth = 1/disp needs disp > 0 (use disp_to_depth's scaled output)"
        )
    return 1.0 / disp


def evaluate_depth(
    gts: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    *,
    preds_are_disparities: bool = False,
    median_scaling: bool = True,
    scale: float | None = None,
    crop: str | None = "garg",
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> dict[str, float]:
    """Average the per-image `depth_metrics` over a split.

    Args:
      gts: sequence of [H_i,W_i] ground-truth maps (sizes may differ between images).
      preds: sequence of predicted depth maps of the same sizes, or, with
        `preds_are_disparities=True`, disparity maps of any size (resized to each gt, then inverted).
      other keyword arguments: as in `depth_metrics`.

    Returns:
      dict with the mean of each metric (METRIC_NAMES), `num_images`, and the spread of the applied
      scaling ratios: `ratio_median` = median(ratios) and `ratio_std` = std(ratios / ratio_median)
      (what the Monodepth2 evaluation prints as "Scaling ratios | med | std"; 0 for a fixed scale).
    """
    if len(gts) != len(preds):
        raise ValueError(
            f"evaluate_depth got {len(gts)} ground-truth maps but {len(preds)} predictions"
        )
    if len(gts) == 0:
        raise ValueError("evaluate_depth got no images")
    rows, ratios = [], []
    for index, (gt, pred) in enumerate(zip(gts, preds)):
        gt = np.asarray(gt)
        if preds_are_disparities:
            pred = disparity_to_depth(resize_disparity_to_gt(pred, gt.shape))
        try:
            row = depth_metrics(
                gt,
                pred,
                median_scaling=median_scaling,
                scale=scale,
                crop=crop,
                min_depth=min_depth,
                max_depth=max_depth,
            )
        except ValueError as error:
            raise ValueError(f"image {index}: {error}") from error
        rows.append(row)
        ratios.append(row["ratio"])
    results = {name: float(np.mean([row[name] for row in rows])) for name in METRIC_NAMES}
    ratios = np.asarray(ratios, dtype=np.float64)
    ratio_median = float(np.median(ratios))
    results["ratio_median"] = ratio_median
    results["ratio_std"] = float(np.std(ratios / ratio_median))
    results["num_images"] = len(rows)
    return results


def post_process_disparity(disp: np.ndarray, disp_of_flipped: np.ndarray) -> np.ndarray:
    """Monodepth2's flip post-processing: [N,H,W] disparity of the images and of their mirror
    images -> [N,H,W] blended disparity.

    ``disp_of_flipped`` is the prediction for the mirrored image, mirrored back. Each border
    strip takes the prediction that saw it away from the image edge: the left 5 % of columns the
    mirrored one's, the right 5 % the plain one's, with linear ramps over the next 5 %; in between
    the two are averaged. With u = column / (W-1): weight of the mirrored prediction
    ``clip(1 - 20 (u - 0.05), 0, 1)``, of the plain one the same mirrored, of the mean the rest.
    """
    disp = np.asarray(disp, np.float32)
    other = np.asarray(disp_of_flipped, np.float32)
    width = disp.shape[-1]
    u = np.linspace(0.0, 1.0, width, dtype=np.float32)
    left = np.clip(1.0 - 20.0 * (u - 0.05), 0.0, 1.0)  # where the mirrored prediction is trusted
    right = left[::-1]
    return right * disp + left * other + (1.0 - left - right) * 0.5 * (disp + other)


def format_depth_table(
    results_by_setting: Mapping[str, Mapping[str, float]], digits: int = 3
) -> str:
    """Markdown table laid out as the paper's (docs/method.md §10), one row per setting, in order.

    | setting | abs_rel | sq_rel | rmse | rmse_log | δ1 | δ2 | δ3 |
    |---|---|---|---|---|---|---|---|
    | FeatDepth M | 0.104 | 0.729 | 4.481 | 0.179 | 0.893 | 0.965 | 0.984 |
    """
    lines = [
        "| setting | " + " | ".join(_TABLE_HEADINGS[name] for name in METRIC_NAMES) + " |",
        "|" + "---|" * (len(METRIC_NAMES) + 1),
    ]
    for setting, results in results_by_setting.items():
        missing = [name for name in METRIC_NAMES if name not in results]
        if missing:
            raise KeyError(
                f"results for setting {setting!r} lack the metrics {missing}; "
                f"expected keys {list(METRIC_NAMES)} (from depth_metrics / evaluate_depth)"
            )
        cells = [f"{float(results[name]):.{digits}f}" for name in METRIC_NAMES]
        lines.append(f"| {setting} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def row_prior(
    gts: np.ndarray | Sequence[np.ndarray], *, min_depth: float = 1e-3, max_depth: float = 80.0
) -> np.ndarray:
    """Each image row's median ground-truth depth over all the given frames, as a map [H,W].

    gts: [N,H,W] metres, invalid outside (min_depth, max_depth). A row without any valid depth
    takes the nearest row that has some. Scored on the same frames it is an optimistic baseline: it
    knows the road's layout (near at the bottom, far towards the horizon) of those very frames.
    """
    gts = np.stack([np.asarray(g, np.float64) for g in gts])
    if gts.ndim != 3:
        raise ValueError(f"row_prior needs ground truth [N,H,W], got shape {gts.shape}")
    valid = (gts > min_depth) & (gts < max_depth)
    rows = np.full(gts.shape[1], np.nan)
    for r in range(gts.shape[1]):
        values = gts[:, r][valid[:, r]]
        if values.size:
            rows[r] = np.median(values)
    have = np.flatnonzero(~np.isnan(rows))
    if not have.size:
        raise ValueError("row_prior: no valid ground-truth depth in any frame")
    nearest = have[np.abs(np.arange(rows.size)[:, None] - have[None, :]).argmin(axis=1)]
    return np.repeat(rows[nearest][:, None], gts.shape[2], axis=1).astype(np.float32)


# Low-texture pixels of a real image: the mean Sobel gradient magnitude (intensity in [0, 1] per
# pixel) over a window at the network's input size. At 96x320 on a KITTI city drive 0.01 over 9x9
# selects the road surface, walls and sky: about an eighth of the pixels and of the lidar points.
LOW_TEXTURE_WINDOW = 9
LOW_TEXTURE_THRESHOLD = 0.01


def low_texture_mask(
    images: np.ndarray,
    out_shape: tuple[int, int] | None = None,
    *,
    window: int = LOW_TEXTURE_WINDOW,
    threshold: float = LOW_TEXTURE_THRESHOLD,
) -> np.ndarray:
    """Where an image has little texture: bool [N,H,W] (or [N,*out_shape], nearest-resized).

    images: [N,H,W,3] in [0, 1]. A pixel is low-texture when the gradient magnitude of the grey
    image (Sobel, divided by 8 so that a ramp of slope g per pixel reads g), averaged over a
    ``window`` x ``window`` box, is below ``threshold``: the textureless pixels of real footage,
    defined from the image alone, where the photometric loss has the least to go on.
    """
    images = np.asarray(images, np.float32)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"low_texture_mask needs images [N,H,W,3], got shape {images.shape}")
    masks = []
    for image in images:
        grey = image.mean(axis=-1)
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8
        energy = cv2.blur(np.sqrt(gx**2 + gy**2), (window, window), borderType=cv2.BORDER_REPLICATE)
        mask = energy < threshold
        if out_shape is not None:
            h, w = out_shape
            mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        masks.append(mask)
    return np.stack(masks)


def comparison_sentence(
    results_by_setting: Mapping[str, Mapping[str, float]],
    model: str = "model (median scaling)",
    baselines: Sequence[tuple[str, str]] = (
        ("constant depth (median scaling)", "the constant map"),
        ("layout prior (median scaling)", "the layout prior"),
        ("row prior (median scaling)", "the row prior"),
    ),
    textureless: tuple[str, str] = (
        "model, textureless pixels",
        "layout prior, textureless pixels",
    ),
) -> str | None:
    """One plain sentence comparing the model's abs_rel and δ1 with the trivial baselines present, e.g.
    "abs_rel 0.138: 0.28x the constant map's, 0.72x the layout prior's; δ1 0.815 against 0.741
    for the layout prior: better than both in abs_rel and δ1." When a baseline row and both
    ``textureless`` rows (the model's, then the layout prior's) are present, a clause on those
    pixels ends it: "...; textureless pixels: abs_rel 0.150 against 0.201 for the layout prior".
    None when the model's row is missing."""
    if model not in results_by_setting:
        return None
    mine = results_by_setting[model]
    present = [(key, name) for key, name in baselines if key in results_by_setting]
    if not present:
        return f"abs_rel {mine['abs_rel']:.3f}, δ1 {mine['a1']:.3f} (no baseline rows to compare with)."
    ratios = ", ".join(
        f"{mine['abs_rel'] / results_by_setting[key]['abs_rel']:.2f}x {name}'s"
        for key, name in present
    )
    strongest_key, strongest = present[-1]
    other = results_by_setting[strongest_key]
    beats = [
        name
        for key, name in present
        if mine["abs_rel"] < results_by_setting[key]["abs_rel"]
        and mine["a1"] > results_by_setting[key]["a1"]
    ]
    verdict = (
        "better than both in abs_rel and δ1"
        if len(beats) == len(present) == 2
        else f"better than {' and '.join(beats)} in abs_rel and δ1"
        if beats
        else "not better than any baseline in both abs_rel and δ1"
    )
    clause = ""
    if all(key in results_by_setting for key in textureless):
        mine_t, prior_t = (results_by_setting[key] for key in textureless)
        clause = (
            f"; textureless pixels: abs_rel {mine_t['abs_rel']:.3f} against {prior_t['abs_rel']:.3f} "
            f"for the layout prior"
        )
    return (
        f"abs_rel {mine['abs_rel']:.3f}: {ratios}; δ1 {mine['a1']:.3f} against "
        f"{other['a1']:.3f} for {strongest}: {verdict}{clause}."
    )
