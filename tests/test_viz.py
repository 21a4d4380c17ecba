"""Pictures: PCA map against an independent eigen-decomposition, figures written at the stated size."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fmdepth_jax.analysis import viz


def _reference_pca(phi: np.ndarray) -> np.ndarray:
    """First principal component by the covariance route (eigh of X^T X), not an SVD of X."""
    h, w, c = phi.shape
    x = phi.reshape(-1, c).astype(np.float64)
    x = x - x.mean(axis=0)
    eigenvalues, eigenvectors = np.linalg.eigh(x.T @ x)
    v = eigenvectors[:, np.argmax(eigenvalues)]
    v = v if v[np.argmax(np.abs(v))] > 0 else -v  # the documented sign rule
    return (x @ v).reshape(h, w)


def _read_png(path) -> np.ndarray:
    with open(path, "rb") as handle:
        assert handle.read(8) == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def test_pca_map_matches_eigendecomposition():
    rng = np.random.default_rng(0)
    # Anisotropic random features so that the first component is well separated.
    phi = rng.normal(size=(12, 20, 6)) * np.array([3.0, 1.0, 0.5, 0.3, 0.2, 0.1])
    phi = phi @ np.linalg.qr(rng.normal(size=(6, 6)))[0]  # mix channels
    got = viz.feature_pca_map(phi)
    assert got.shape == (12, 20) and got.dtype == np.float32
    np.testing.assert_allclose(got, _reference_pca(phi), rtol=1e-4, atol=1e-4)


def test_pca_map_recovers_a_planted_component_with_fixed_sign():
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:16, 0:24]
    signal = np.sin(xx / 4.0) + 0.5 * yy / 16.0
    u = np.array([0.2, -0.9, 0.3, 0.1])  # largest-magnitude entry negative
    u = u / np.linalg.norm(u)
    phi = signal[..., None] * u + 0.01 * rng.normal(size=(16, 24, 4))
    got = viz.feature_pca_map(phi)
    centred = signal - signal.mean()
    # The sign rule makes the direction's largest entry positive, i.e. v ~ -u, so the map is -signal.
    corr = np.corrcoef(got.ravel(), centred.ravel())[0, 1]
    assert corr < -0.999
    np.testing.assert_allclose(got, -centred, atol=0.05)
    # Negating the features negates the map (the direction keeps its sign).
    np.testing.assert_allclose(viz.feature_pca_map(-phi), -got, atol=1e-5)
    assert not np.any(viz.feature_pca_map(np.ones((4, 5, 3))))


def test_pca_map_rejects_wrong_rank():
    with pytest.raises(ValueError, match=r"\[H,W,C\]"):
        viz.feature_pca_map(np.zeros((1, 4, 5, 3)))


def test_feature_pca_figure_is_written_at_the_stated_size(tmp_path):
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:32, 0:96]
    image = np.stack([xx / 96.0, yy / 32.0, 0.5 + 0.0 * xx], axis=-1)
    phi = rng.normal(size=(16, 48, 8)) + (xx[::2, ::2] / 48.0)[..., None]
    path = viz.feature_pca_figure(
        image,
        phi,
        [(4, 10, 12, 20), (10, 60, 16, 30)],
        tmp_path / "pca.png",
        figsize=(8.0, 6.0),
        dpi=100,
        title="test",
    )
    png = _read_png(path)
    assert png.shape == (600, 800, 3)
    assert png.std() > 10  # something was drawn, not a blank canvas
    with pytest.raises(ValueError, match="crops"):
        viz.feature_pca_figure(image, phi, [(20, 0, 20, 10)], tmp_path / "bad.png")


def test_trajectory_and_landscape_plots(tmp_path):
    t = np.linspace(0, np.pi, 50)
    gt = np.stack([10 * np.sin(t), np.zeros_like(t), 10 * (1 - np.cos(t))], axis=1)
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, 3] = gt * 1.05
    path = viz.trajectory_plot(
        poses, gt, tmp_path / "traj.png", "synthetic", figsize=(5, 4), dpi=80
    )
    png = _read_png(path)
    assert png.shape == (320, 400, 3) and png.std() > 10

    xs = np.linspace(-1, 1, 21)
    path = viz.landscape_plot(
        xs,
        {"photometric": xs**2, "feature-metric": np.abs(xs) + 3},
        tmp_path / "land.png",
        "depth offset",
        "landscape",
        normalise=True,
    )
    png = _read_png(path)
    assert png.shape == (400, 600, 3) and png.std() > 10
    with pytest.raises(ValueError, match="curve 'bad'"):
        viz.landscape_plot(xs, {"bad": xs[:3]}, tmp_path / "x.png")


def test_point_error_figure_is_written_at_the_stated_size_and_names_bad_inputs(tmp_path):
    images = np.random.default_rng(3).random((2, 24, 80, 3)).astype(np.float32)
    masks = np.zeros((2, 75, 250), bool)
    masks[:, 40:60, 100:150] = True
    errors = np.full((2, 75, 250), np.nan, np.float32)
    errors[:, 50:70:2, ::3] = np.linspace(0, 1, 84)
    path = viz.point_error_figure(
        images, masks, {"a": errors, "b": errors / 2}, tmp_path / "e.png", row_titles=["x", "y"],
        cell_width=2.5, dpi=80,
    )  # fmt: skip
    png = _read_png(path)
    # 3 columns of 2.5 in; 2 rows of 2.5 * 75/250 + 0.35 in, 0.6 in for the titles: at 80 dpi.
    assert png.shape == (round((2 * (0.75 + 0.35) + 0.6) * 80), 600, 3) and png.std() > 10
    with pytest.raises(ValueError, match=r"errors\['b'\] has shape \(2, 75, 249\)"):
        viz.point_error_figure(images, masks, {"b": errors[..., 1:]}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="masks must be"):
        viz.point_error_figure(images, masks[:1], {"a": errors}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="3 row titles for 2"):
        viz.point_error_figure(images, masks, {"a": errors}, tmp_path / "x.png", row_titles="xyz")


# Entries 0, 128 and 255 of the 256 of the published magma colour map (matplotlib's table).
MAGMA_0 = (0.001462, 0.000466, 0.013866)
MAGMA_128 = (0.716387, 0.214982, 0.475290)
MAGMA_255 = (0.987053, 0.991438, 0.749504)


def test_colorize_disparity_on_a_given_scale_is_magma():
    """vmin maps to magma's first colour, vmax to its last, half way to its middle entry; values
    outside the scale take the end colours."""
    out = viz.colorize_disparity(np.array([[2.0, 4.0, 6.0, 8.0, 9.0]]), vmin=4.0, vmax=8.0)
    assert out.shape == (1, 5, 3) and out.dtype == np.float32
    expected = [MAGMA_0, MAGMA_0, MAGMA_128, MAGMA_255, MAGMA_255]
    np.testing.assert_allclose(out[0], expected, atol=1e-6)


def test_colorize_disparity_scales_from_the_smallest_positive_to_the_95th_percentile():
    """Without a scale: the smallest positive value (1) is the first colour and the 95th
    percentile of the positive values (1 + 0.95 x 20 = 20 for 1..21) the last, so the nearest
    pixel (21) does not stretch the scale; no data (0) and non-finite values are the first colour."""
    disp = np.array([[np.nan, 0.0, *range(1, 22)]], np.float32)
    out = viz.colorize_disparity(disp)[0]
    np.testing.assert_allclose(out[[0, 1, 2]], [MAGMA_0] * 3, atol=1e-6)  # nan, 0, 1
    np.testing.assert_allclose(out[[21, 22]], [MAGMA_255] * 2, atol=1e-6)  # 20, 21
    assert not np.allclose(out[20], MAGMA_255, atol=1e-3)  # 19 lies inside the scale
