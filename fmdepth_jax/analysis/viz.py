"""Pictures: disparity colour maps, PCA maps of learned features, trajectories and loss landscapes.

Figures are drawn with matplotlib's object API (``matplotlib.figure.Figure``, rendered by the Agg
canvas) rather than ``pyplot``, so nothing here touches global backend state or needs a display,
and every figure is freed when the function returns. Saved PNGs have a fixed pixel size
(``figsize * dpi``, no tight bounding box), which is what the tests check.
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

# matplotlib is imported inside the functions that draw: it takes about a second to import (its
# figure module most of it), which every importer of this module (the trainer and the evaluation,
# through their pictures) would otherwise pay at start-up, run or not.


def colorize_disparity(
    disp: np.ndarray,
    *,
    vmax_percentile: float = 95.0,
    cmap: str = "magma",
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """Colour-maps a disparity map [H,W] to RGB float [H,W,3] in [0,1] (magma, as the field does).

    Normalised to [vmin, vmax] when given (several maps on one scale), else from the map's smallest
    positive value to its ``vmax_percentile`` percentile, so that a few near pixels do not wash out
    the rest; zeros (no data) stay dark.
    """
    from matplotlib import colormaps

    disp = np.asarray(disp, np.float32)
    if disp.ndim != 2:
        raise ValueError(f"colorize_disparity expects a [H,W] map, got shape {disp.shape}")
    finite = disp[np.isfinite(disp) & (disp > 0)]
    if vmax is None:
        vmax = float(np.percentile(finite, vmax_percentile)) if finite.size else 1.0
    if vmin is None:
        vmin = float(finite.min()) if finite.size else 0.0
    scaled = np.clip((disp - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    scaled = np.where(np.isfinite(disp), scaled, 0.0)
    return colormaps[cmap](scaled)[..., :3].astype(np.float32)


def splat_points(values: np.ndarray, shape: tuple[int, int], radius: int = 1) -> np.ndarray:
    """Sparse map [H,W] (0 = no data) onto a grid of ``shape`` (h, w): each value lands on the pixel
    its position maps to, the largest winning (the nearest point, for disparity), then grown by
    ``radius`` pixels so that points stay visible. -> [h,w] float32, 0 where no point fell."""
    values = np.asarray(values, np.float32)
    height, width = values.shape
    v, u = np.nonzero(values > 0)
    out = np.zeros(shape, np.float32)
    rows = np.minimum((v * shape[0]) // height, shape[0] - 1)
    cols = np.minimum((u * shape[1]) // width, shape[1] - 1)
    np.maximum.at(out, (rows, cols), values[v, u])
    if radius > 0:
        out = cv2.dilate(out, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return out


# ----------------------------------------------------------------------------------------------
# Feature maps
# ----------------------------------------------------------------------------------------------
def feature_pca_map(phi: np.ndarray) -> np.ndarray:
    """Projection of every pixel's feature onto the first principal component: [H,W,C] -> [H,W].

    The features of all H*W pixels are centred (mean over pixels) and the first right-singular
    vector v of the centred [H*W, C] matrix is the principal direction; the map is (phi - mean) . v
    (float32, zero mean, not rescaled). A singular vector is defined up to sign, so the sign is
    fixed deterministically: the entry of v with the largest magnitude is made positive (ties go to
    the lowest channel index). Constant features give an all-zero map.
    """
    phi = np.asarray(phi, np.float64)
    if phi.ndim != 3 or phi.shape[-1] < 1:
        raise ValueError(
            f"feature_pca_map expects features [H,W,C], got shape {phi.shape}; pass one "
            "image's map (e.g. phi[0] of FeatureNet.features) with channels last."
        )
    h, w, c = phi.shape
    x = phi.reshape(h * w, c)
    x = x - x.mean(axis=0, keepdims=True)
    if not np.any(x):
        return np.zeros((h, w), np.float32)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    v = vt[0]
    if v[np.argmax(np.abs(v))] < 0:
        v = -v
    return (x @ v).reshape(h, w).astype(np.float32)


def _normalise(values: np.ndarray) -> np.ndarray:
    """Min-max scaling to [0,1] (a constant map becomes 0)."""
    lo, hi = float(np.min(values)), float(np.max(values))
    return np.zeros_like(values) if hi <= lo else (values - lo) / (hi - lo)


def _resize(array: np.ndarray, height: int, width: int) -> np.ndarray:
    if array.shape[:2] == (height, width):
        return array
    return cv2.resize(
        np.asarray(array, np.float32), (width, height), interpolation=cv2.INTER_LINEAR
    )


def _check_crops(
    crops: Sequence[Sequence[int]], height: int, width: int
) -> list[tuple[int, int, int, int]]:
    out = []
    for i, crop in enumerate(crops):
        if len(crop) != 4:
            raise ValueError(f"crops[{i}] = {crop!r}: expected (y0, x0, h, w) in image pixels")
        y0, x0, ch, cw = (int(v) for v in crop)
        if ch < 1 or cw < 1 or y0 < 0 or x0 < 0 or y0 + ch > height or x0 + cw > width:
            raise ValueError(
                f"crops[{i}] = {crop!r} does not lie inside the {height}x{width} image; "
                "crops are (y0, x0, h, w) with y0 + h <= H and x0 + w <= W"
            )
        out.append((y0, x0, ch, cw))
    return out


def _save(fig, path: str | pathlib.Path, dpi: int) -> pathlib.Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def feature_pca_figure(
    image: np.ndarray,
    phi: np.ndarray,
    crops: Sequence[Sequence[int]],
    path: str | pathlib.Path,
    *,
    cmap: str = "jet",
    figsize: tuple[float, float] = (8.0, 6.0),
    dpi: int = 100,
    title: str | None = None,
) -> pathlib.Path:
    """The paper's feature visualisation: image, PCA heat map of phi, and zoomed crops of both.

    Args:
      image: [H,W,3] RGB in [0,1] (or uint8).
      phi: [h,w,C] features of that image (e.g. FeatureNet's H/2 map); the PCA map is resized
        bilinearly to H,W.
      crops: regions (y0, x0, h, w) in image pixels, outlined on the full views and shown enlarged
        below them (image crop above heat-map crop).
      path: PNG to write; its size is ``figsize * dpi`` pixels (default 800x600).
    Returns:
      The path written.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"feature_pca_figure: image must be [H,W,3], got shape {image.shape}")
    image = (
        image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
    )
    height, width = image.shape[:2]
    boxes = _check_crops(crops, height, width)
    heat = _normalise(_resize(feature_pca_map(phi), height, width))

    fig = Figure(figsize=figsize)
    columns = max(len(boxes), 1)
    grid = fig.add_gridspec(3 if boxes else 1, 2 * columns)
    colours = ["#00e5ff", "#ffea00", "#ff1744", "#76ff03", "#ffffff", "#d500f9"]
    views = [(image, None, "image"), (heat, cmap, "feature PCA (1st component)")]
    for col, (data, colormap, label) in enumerate(views):
        ax = fig.add_subplot(grid[0, col * columns : (col + 1) * columns])
        ax.imshow(
            np.clip(data, 0.0, 1.0), cmap=colormap, vmin=0.0, vmax=1.0, interpolation="nearest"
        )
        for k, (y0, x0, ch, cw) in enumerate(boxes):
            ax.add_patch(
                Rectangle(
                    (x0 - 0.5, y0 - 0.5),
                    cw,
                    ch,
                    fill=False,
                    linewidth=1.5,
                    edgecolor=colours[k % len(colours)],
                )
            )
        ax.set_title(label, fontsize=9)
        ax.set_axis_off()
    for k, (y0, x0, ch, cw) in enumerate(boxes):
        for row, (data, colormap) in enumerate([(image, None), (heat, cmap)], start=1):
            ax = fig.add_subplot(grid[row, 2 * k : 2 * k + 2])
            ax.imshow(
                np.clip(data[y0 : y0 + ch, x0 : x0 + cw], 0.0, 1.0),
                cmap=colormap,
                vmin=0.0,
                vmax=1.0,
                interpolation="nearest",
            )
            for spine in ax.spines.values():
                spine.set_edgecolor(colours[k % len(colours)])
                spine.set_linewidth(2.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 1:
                ax.set_title(f"crop {k + 1}", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path, dpi)


# ----------------------------------------------------------------------------------------------
# Odometry and loss landscapes
# ----------------------------------------------------------------------------------------------
def _positions(poses_or_xyz: np.ndarray, name: str) -> np.ndarray:
    """[N,3] positions, or the translation column of [N,4,4] / [N,3,4] poses."""
    a = np.asarray(poses_or_xyz, np.float64)
    if a.ndim == 3 and a.shape[1:] in ((4, 4), (3, 4)):
        return a[:, :3, 3]
    if a.ndim == 2 and a.shape[1] == 3:
        return a
    raise ValueError(
        f"{name} must be positions [N,3] or poses [N,4,4]/[N,3,4], got shape {a.shape}"
    )


def _finish_line_plot(
    fig, ax, title: str, path, dpi: int, *, bottom: float, top: float
) -> pathlib.Path:
    """Grid, legend, optional title and margins of a single-axes line plot, then the PNG."""
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.subplots_adjust(left=0.14, right=0.96, bottom=bottom, top=top)
    return _save(fig, path, dpi)


def trajectory_plot(
    pred_xyz: np.ndarray,
    gt_xyz: np.ndarray,
    path: str | pathlib.Path,
    title: str = "",
    *,
    figsize: tuple[float, float] = (6.0, 6.0),
    dpi: int = 100,
) -> pathlib.Path:
    """Bird's-eye x-z plot (camera x right, z forward) of predicted against ground-truth positions.

    Args:
      pred_xyz, gt_xyz: [N,3] camera positions (or [N,4,4]/[N,3,4] absolute poses, whose translation
        columns are used), e.g. the scale-aligned prediction and the KITTI ground truth.
      path: PNG to write, ``figsize * dpi`` pixels. Axes have equal scale, so shapes are not distorted.
    """
    from matplotlib.figure import Figure

    pred = _positions(pred_xyz, "pred_xyz")
    gt = _positions(gt_xyz, "gt_xyz")
    fig = Figure(figsize=figsize)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt[:, 0], gt[:, 2], color="black", linewidth=1.5, label="ground truth")
    ax.plot(
        pred[:, 0], pred[:, 2], color="tab:red", linewidth=1.2, linestyle="--", label="prediction"
    )
    ax.plot([gt[0, 0]], [gt[0, 2]], marker="o", color="tab:blue", linestyle="none", label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    return _finish_line_plot(fig, ax, title, path, dpi, bottom=0.1, top=0.92)


def landscape_plot(
    xs: np.ndarray,
    curves: Mapping[str, np.ndarray],
    path: str | pathlib.Path,
    xlabel: str = "",
    title: str = "",
    *,
    ylabel: str = "loss",
    normalise: bool = False,
    figsize: tuple[float, float] = (6.0, 4.0),
    dpi: int = 100,
) -> pathlib.Path:
    """Loss landscapes: one line per named curve over the same abscissa (e.g. a depth offset).

    Args:
      xs: [N] abscissa.
      curves: name -> [N] values (e.g. {"photometric": ..., "feature-metric": ...}).
      normalise: min-max scale each curve to [0,1], so that losses of different magnitude can be
        compared by shape (where the minimum is, how wide the basin is).
      path: PNG to write, ``figsize * dpi`` pixels. The minimum of each curve is marked.
    """
    from matplotlib.figure import Figure

    xs = np.asarray(xs, np.float64)
    if xs.ndim != 1:
        raise ValueError(f"landscape_plot: xs must be [N], got shape {xs.shape}")
    if not curves:
        raise ValueError("landscape_plot: curves is empty; pass {name: values [N]}")
    fig = Figure(figsize=figsize)
    ax = fig.add_subplot(1, 1, 1)
    for name, ys in curves.items():
        ys = np.asarray(ys, np.float64)
        if ys.shape != xs.shape:
            raise ValueError(
                f"landscape_plot: curve {name!r} has shape {ys.shape}, xs has {xs.shape}"
            )
        if normalise:
            ys = _normalise(ys)
        (line,) = ax.plot(xs, ys, linewidth=1.5, label=name)
        best = int(np.nanargmin(ys))
        ax.plot([xs[best]], [ys[best]], marker="v", color=line.get_color(), linestyle="none")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"{ylabel} (normalised)" if normalise else ylabel)
    return _finish_line_plot(fig, ax, title, path, dpi, bottom=0.14, top=0.9)


# ----------------------------------------------------------------------------------------------
# Depth errors at sparse ground truth
# ----------------------------------------------------------------------------------------------
def point_error_figure(
    images: np.ndarray,
    masks: np.ndarray,
    errors: Mapping[str, np.ndarray],
    path: str | pathlib.Path,
    *,
    row_titles: Sequence[str] = (),
    vmax: float = 0.5,
    cell_width: float = 4.0,
    dpi: int = 100,
) -> pathlib.Path:
    """Where predictions err: one row per frame, the image with its masked pixels tinted, then for
    each named prediction its error at every ground-truth point, drawn over the greyed image.

    Args:
      images: [N,h,w,3] in [0,1] (any resolution: drawn stretched over the error maps' extent).
      masks: [N,H,W] bool at the error maps' resolution (e.g. the low-texture pixels), tinted cyan
        in the first column and outlined in the others.
      errors: column title -> [N,H,W] per-pixel error (e.g. `relative_error_map`), NaN where there
        is no point; coloured from 0 to ``vmax`` (larger errors take the end colour).
      path: PNG to write; ``cell_width`` inches per column, rows at the maps' aspect ratio.
    """
    from matplotlib.figure import Figure

    images = np.asarray(images, np.float32)
    masks = np.asarray(masks, bool)
    if images.ndim != 4 or images.shape[-1] != 3 or not images.shape[0]:
        raise ValueError(
            f"point_error_figure: images must be [N,h,w,3] with N >= 1, got {images.shape}"
        )
    if not errors:
        raise ValueError("point_error_figure: errors is empty; pass {title: [N,H,W] errors}")
    n = images.shape[0]
    if masks.ndim != 3 or masks.shape[0] != n:
        raise ValueError(
            f"point_error_figure: masks must be [N,H,W] with N = {n} images, got {masks.shape}"
        )
    for title, maps in errors.items():
        if np.shape(maps) != masks.shape:
            raise ValueError(
                f"point_error_figure: errors[{title!r}] has shape {np.shape(maps)}; the masks "
                f"have {masks.shape} (one [H,W] map per image, at the masks' resolution)"
            )
    if row_titles and len(row_titles) != n:
        raise ValueError(f"point_error_figure: {len(row_titles)} row titles for {n} images")
    height, width = masks.shape[1:]
    extent = (0, width, height, 0)
    columns = 1 + len(errors)
    cell_height = cell_width * height / width
    fig = Figure(figsize=(cell_width * columns, (cell_height + 0.35) * n + 0.6))
    axes = fig.subplots(n, columns, squeeze=False)
    tint = np.zeros((height, width, 4), np.float32)
    points = None
    for row in range(n):
        tint[..., :] = 0.0
        tint[masks[row]] = (0.0, 0.9, 0.9, 0.55)
        grey = np.repeat(images[row].mean(axis=-1, keepdims=True), 3, axis=-1) * 0.6
        axes[row, 0].imshow(images[row], extent=extent)
        axes[row, 0].imshow(tint, extent=extent)
        for col, (title, maps) in enumerate(errors.items(), start=1):
            ax = axes[row, col]
            ax.imshow(grey, extent=extent)
            ax.contour(masks[row].astype(np.float32), levels=[0.5], colors="cyan", linewidths=0.6)
            v, u = np.nonzero(np.isfinite(maps[row]))
            points = ax.scatter(
                u + 0.5, v + 0.5, c=maps[row][v, u], s=1.5, cmap="inferno", vmin=0.0,
                vmax=vmax, linewidths=0,
            )  # fmt: skip
            mean = float(np.nanmean(maps[row])) if v.size else float("nan")
            ax.set_title(f"{title}: {mean:.3f}" if row else f"{title}\nframe mean {mean:.3f}",
                         fontsize=8)  # fmt: skip
        if row_titles:
            axes[row, 0].set_title(row_titles[row], fontsize=8)
        for ax in axes[row]:
            ax.set_xlim(0, width)
            ax.set_ylim(height, 0)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.subplots_adjust(left=0.01, right=0.93, top=1 - 0.45 / fig.get_figheight(), bottom=0.01,
                        wspace=0.02, hspace=0.25)  # fmt: skip
    bar = fig.add_axes((0.945, 0.1, 0.012, 0.8))
    fig.colorbar(points, cax=bar, label=f"error (0 to {vmax:g}+)")
    return _save(fig, path, dpi)
