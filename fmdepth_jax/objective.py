"""The training objectives of the feature-metric method, assembled from ``losses`` and ``geometry``.

``featdepth_objective`` is the DepthNet/PoseNet loss of docs/method.md §4,

    L = sum_s [ L_ph(s) / n + w_sm * L_sm(s) / (2^s * n) ] + w_fm * L_fm,      n = num_scales,

and ``autoencoder_objective`` the FeatureNet loss L_rec + L_dis + L_cvt. Both are pure functions of
arrays with the configuration as a static (hashable) argument:

    loss_fn = jax.jit(featdepth_objective, static_argnames="config")

(or ``fmdepth_jax.runtime.compiler.jit``, the same with the XLA options the library compiles with).

Averaging: every map is averaged over *all* pixels, as the authors do. Warps that leave the source
image are not masked out (docs/method.md §2.2: sampling clamps at the border, and the authors never
apply a validity mask); the fraction of valid warps is reported as the diagnostic
``valid_fraction`` instead.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from fmdepth_jax import geometry, losses

_SMOOTHNESS_VARIANTS = ("featdepth", "monodepth2", "none")


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Weights and ablation switches of the objectives (defaults: FeatDepth, docs/method.md §4.5).

    Attributes:
      num_scales: number of disparity scales (the decoder's outputs, finest first).
      ssim_weight: weight of the SSIM part of the photometric error (0.85).
      use_robust_l1: robust L1 (FeatDepth) or plain L1 (Monodepth2) in the photometric error.
      stereo: training includes the stereo partner (MS mode); drives the two ``None`` defaults below.
      automask: auto-masking by identity errors; None = on for M, off for MS (docs/method.md §4.2).
      use_photometric: include the photometric term.
      smoothness: "featdepth" (1st + 2nd order, edge coefficient 0.5), "monodepth2" (1st order,
        coefficient 1, always mean-normalised) or "none".
      smooth_orders: orders of the FeatDepth smoothness, a non-empty subset of (1, 2); None = (1, 2)
        for "featdepth" and (1,) for "monodepth2" (which allows nothing else).
      smooth_weight: w_sm (1e-3); scale s is further divided by 2^s and by num_scales.
      normalize_disp: mean-normalise the disparity before the smoothness; None = FeatDepth's rule
        (only when not stereo). "monodepth2" always normalises.
      use_feature_metric: include the feature-metric term (needs phi_target / phi_sources).
      fm_weight: w_fm (1e-3).
      min_depth, max_depth: the disparity -> depth mapping of docs/method.md §2.4.
      alpha: weight of L_dis in the FeatureNet loss (1e-3).
      beta: weight of L_cvt in the FeatureNet loss (1e-3).
      rec_weight: weight of L_rec in the FeatureNet loss (1).
      rec_targets: "cascade" (each reconstruction target resized from the previous scale's, the
        authors' FeatureNet pre-training) or "direct" (each from the full image, their joint model).
    """

    num_scales: int = 4
    ssim_weight: float = 0.85
    use_robust_l1: bool = True
    stereo: bool = False
    automask: bool | None = None
    use_photometric: bool = True
    smoothness: str = "featdepth"
    smooth_orders: tuple[int, ...] | None = None
    smooth_weight: float = 1e-3
    normalize_disp: bool | None = None
    use_feature_metric: bool = True
    fm_weight: float = 1e-3
    min_depth: float = 0.1
    max_depth: float = 100.0
    alpha: float = 1e-3
    beta: float = 1e-3
    rec_weight: float = 1.0
    rec_targets: str = "cascade"

    def __post_init__(self):
        if self.smoothness not in _SMOOTHNESS_VARIANTS:
            raise ValueError(
                f"ObjectiveConfig.smoothness must be one of {_SMOOTHNESS_VARIANTS}, got {self.smoothness!r}"
            )
        if self.rec_targets not in ("cascade", "direct"):
            raise ValueError(
                f"ObjectiveConfig.rec_targets must be 'cascade' or 'direct', got {self.rec_targets!r}"
            )
        if self.num_scales < 1:
            raise ValueError(f"ObjectiveConfig.num_scales must be >= 1, got {self.num_scales}")
        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ValueError(
                f"ObjectiveConfig.ssim_weight must lie in [0, 1], got {self.ssim_weight}"
            )
        if not 0.0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"ObjectiveConfig needs 0 < min_depth < max_depth, got {self.min_depth} and {self.max_depth}"
            )
        if self.smooth_orders is not None:
            orders = tuple(sorted(set(self.smooth_orders)))
            if not orders or any(o not in (1, 2) for o in orders):
                raise ValueError(
                    f"ObjectiveConfig.smooth_orders must be a non-empty subset of (1, 2), got {self.smooth_orders!r}"
                )
            # A list would make the config unhashable (it is a static jit argument): store a tuple.
            object.__setattr__(self, "smooth_orders", orders)
        if self.smoothness == "monodepth2":
            if self.smooth_orders not in (None, (1,)):
                raise ValueError(
                    f"ObjectiveConfig: smoothness='monodepth2' is first order only, got smooth_orders="
                    f"{self.smooth_orders!r}; use smoothness='featdepth' to choose orders"
                )
            if self.normalize_disp is False:
                raise ValueError(
                    "ObjectiveConfig: smoothness='monodepth2' always mean-normalises the disparity; "
                    "use smoothness='featdepth' with normalize_disp=False instead"
                )

    @property
    def use_automask(self) -> bool:
        """Resolved auto-masking switch (mono on, stereo off unless set)."""
        return (not self.stereo) if self.automask is None else self.automask

    @property
    def orders(self) -> tuple[int, ...]:
        """Resolved smoothness orders of the chosen variant."""
        if self.smooth_orders is not None:
            return self.smooth_orders
        return (1,) if self.smoothness == "monodepth2" else (1, 2)

    @property
    def normalize(self) -> bool:
        """Resolved disparity mean-normalisation for the smoothness term."""
        if self.smoothness == "monodepth2":
            return True
        return (not self.stereo) if self.normalize_disp is None else self.normalize_disp


# ----------------------------------------------------------------------------------------------
# input checks (shapes are static, so these run once at trace time)
# ----------------------------------------------------------------------------------------------
def _check_inputs(disparities, target, sources, source_T, K, phi_target, phi_sources, config):
    if not isinstance(disparities, (tuple, list)) or len(disparities) != config.num_scales:
        n = (
            len(disparities)
            if isinstance(disparities, (tuple, list))
            else type(disparities).__name__
        )
        raise ValueError(
            f"featdepth_objective: `disparities` must be a tuple of config.num_scales={config.num_scales} "
            f"maps [B,h,w,1] (finest first), got {n}"
        )
    if target.ndim != 4 or target.shape[-1] != 3:
        raise ValueError(
            f"featdepth_objective: `target` must be [B,H,W,3], got shape {target.shape}"
        )
    b, h, w, _ = target.shape
    for s, d in enumerate(disparities):
        if d.ndim != 4 or d.shape[0] != b or d.shape[-1] != 1:
            raise ValueError(
                f"featdepth_objective: disparities[{s}] must be [B={b},h,w,1], got shape {d.shape}"
            )
    if sources.ndim != 5 or sources.shape[0] != b or sources.shape[2:] != target.shape[1:]:
        raise ValueError(
            f"featdepth_objective: `sources` must be [B,S,H,W,3] = [{b},S,{h},{w},3] like `target`, "
            f"got shape {sources.shape}"
        )
    s_count = sources.shape[1]
    if source_T.shape != (b, s_count, 4, 4):
        raise ValueError(
            f"featdepth_objective: `source_T` must be [B,S,4,4] = {(b, s_count, 4, 4)} (one target->source "
            f"transform per source), got shape {source_T.shape}"
        )
    if K.shape != (b, 3, 3):
        raise ValueError(
            f"featdepth_objective: `K` must be [B,3,3] = {(b, 3, 3)}, got shape {K.shape}"
        )
    if config.use_feature_metric:
        if phi_target is None or phi_sources is None:
            raise ValueError(
                "featdepth_objective: config.use_feature_metric is on but `phi_target`/`phi_sources` is None; "
                "pass FeatureNet features or set ObjectiveConfig(use_feature_metric=False)"
            )
        if phi_target.ndim != 4 or phi_target.shape[:3] != (b, h // 2, w // 2):
            raise ValueError(
                f"featdepth_objective: `phi_target` must be [B,H/2,W/2,C] = [{b},{h // 2},{w // 2},C], "
                f"got shape {phi_target.shape}"
            )
        want = (b, s_count) + phi_target.shape[1:]
        if phi_sources.shape != want:
            raise ValueError(
                f"featdepth_objective: `phi_sources` must be [B,S,H/2,W/2,C] = {want}, got shape {phi_sources.shape}"
            )


def _warp_sources(sources: jax.Array, depth: jax.Array, K: jax.Array, source_T: jax.Array):
    """Warp every source with every depth map of its target, in one batched warp.

    Args:
      sources: [B,S,h,w,C]; depth: [B,n,h,w] (n depth hypotheses, e.g. one per scale);
      K: [B,3,3] at h,w; source_T: [B,S,4,4].
    Returns:
      (warped [B,n,S,h,w,C], valid [B,n,S,h,w]).
    """
    b, s = sources.shape[:2]
    n, h, w = depth.shape[1:]
    c = sources.shape[-1]
    flat = lambda x, tail: jnp.broadcast_to(x, (b, n, s) + tail).reshape((b * n * s,) + tail)  # noqa: E731
    warped, valid = geometry.warp(
        flat(sources[:, None], (h, w, c)),
        flat(depth[:, :, None], (h, w)),
        flat(K[:, None, None], (3, 3)),
        flat(source_T[:, None], (4, 4)),
    )
    return warped.reshape(b, n, s, h, w, c), valid.reshape(b, n, s, h, w)


def _smoothness(disp: jax.Array, target: jax.Array, config: ObjectiveConfig) -> jax.Array:
    """L_sm of one scale: disp [B,h,w,1] native resolution, target [B,H,W,3] -> []."""
    if config.smoothness == "monodepth2":
        return losses.monodepth2_smoothness(disp, target)
    return losses.featdepth_smoothness(
        disp, target, normalize=config.normalize, orders=config.orders, edge_coef=0.5
    )


# ----------------------------------------------------------------------------------------------
# objectives
# ----------------------------------------------------------------------------------------------
def featdepth_objective(
    disparities: Sequence[jax.Array],
    target: jax.Array,
    sources: jax.Array,
    source_T: jax.Array,
    K: jax.Array,
    phi_target: jax.Array | None = None,
    phi_sources: jax.Array | None = None,
    *,
    config: ObjectiveConfig,
    rng: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """DepthNet/PoseNet training loss (docs/method.md §4).

    Per scale s: the disparity is upsampled bilinearly (half-pixel) to H,W, turned into depth, every
    source is warped at full resolution and compared with the full-resolution target; the per-pixel
    minimum over sources (and, with auto-masking, over the identity errors plus 1e-5 noise, stacked
    first) is averaged. The smoothness of scale s uses the native-resolution disparity against the
    target area-downsampled to it. The feature-metric term is computed once, from the scale-0
    disparity resized to H/2,W/2 with half-resolution intrinsics (no identity terms).

    Args:
      disparities: config.num_scales sigmoid maps [B,h_s,w_s,1], finest first (FeatDepth decoder:
        H/2..H/16; Monodepth2 decoder: H..H/8).
      target: [B,H,W,3] un-augmented target image in [0,1].
      sources: [B,S,H,W,3] un-augmented sources (temporal neighbours, then the stereo partner).
      source_T: [B,S,4,4] target -> source transforms.
      K: [B,3,3] pixel intrinsics at H,W.
      phi_target: [B,H/2,W/2,C] FeatureNet features of the target, or None without the FM term.
      phi_sources: [B,S,H/2,W/2,C] features of the sources, or None.
      config: ObjectiveConfig (static under jit).
      rng: PRNG key for the auto-masking noise (independent draws per scale and pixel); None = no
        noise (ties then resolve to the identity).
    Returns:
      (total [], terms) where terms holds the contributions that sum to ``total``:
      ``photometric`` (sum_s L_ph(s)/n), ``smoothness`` (sum_s w_sm L_sm(s)/(2^s n)),
      ``feature_metric`` (w_fm L_fm), plus raw diagnostics ``photometric_s{s}`` (L_ph(s)),
      ``smoothness_s{s}`` (L_sm(s)), ``feature_metric_raw`` (L_fm), ``valid_fraction`` (share of
      scale-0 warps landing inside a source, in front of it) and, with auto-masking,
      ``automask_fraction`` (share of pixels choosing a warp over an identity, averaged over scales).
      Disabled terms are exact zeros.
    """
    _check_inputs(disparities, target, sources, source_T, K, phi_target, phi_sources, config)
    b, h, w, _ = target.shape
    num_sources = sources.shape[1]
    n = config.num_scales
    zero = jnp.zeros((), target.dtype)
    terms: dict[str, jax.Array] = {}

    # ---- photometric term: every source warped at full resolution for every scale. All the scales'
    # depths are [B,H,W] once upsampled, so they are warped together as one batch of n*B*S images:
    # the warp, SSIM and minimum are traced once (a fraction of the compile time, the same
    # arithmetic), and each target's SSIM statistics are filtered once for its n*S candidates.
    photometric = zero
    if config.use_photometric:
        depth = jnp.stack(
            [
                geometry.disp_to_depth(
                    losses.bilinear_resize(d, h, w)[..., 0], config.min_depth, config.max_depth
                )[1]
                for d in disparities
            ],
            axis=1,
        )  # [B,n,H,W]
        warped, valid = _warp_sources(sources, depth, K, source_T)  # [B,n,S,H,W,3]

        def pe(candidates):  # [B,N,H,W,3] against the target -> [B,N,H,W]
            return losses.photometric_error_many(
                candidates, target, config.ssim_weight, config.use_robust_l1
            )

        def by_scale(x):  # [B,n*S,H,W] -> [n*B,S,H,W]: the minimum runs over each scale's sources
            return jnp.swapaxes(x.reshape(b, n, num_sources, h, w), 0, 1).reshape(
                n * b, num_sources, h, w
            )

        reprojection = pe(warped.reshape((b, n * num_sources) + warped.shape[3:]))
        identity = None
        if config.use_automask:
            # The identity errors do not depend on the depth: computed once, shared by the scales
            # (each scale still draws its own tie-breaking noise).
            identity = by_scale(jnp.tile(pe(sources), (1, n, 1, 1)))
        per_pixel, automask = losses.min_reprojection(by_scale(reprojection), identity, rng)
        per_scale = per_pixel.reshape(n, b, h, w).mean(axis=(1, 2, 3))
        for s in range(n):
            terms[f"photometric_s{s}"] = per_scale[s]
        photometric = per_scale.sum() / n
        terms["valid_fraction"] = valid[:, 0].mean(dtype=target.dtype)
        if identity is not None:
            terms["automask_fraction"] = automask.mean(dtype=target.dtype)
    else:
        for s in range(n):
            terms[f"photometric_s{s}"] = zero

    # ---- smoothness on the native-resolution disparity of each scale
    smoothness = zero
    for s in range(n):
        l_sm = zero if config.smoothness == "none" else _smoothness(disparities[s], target, config)
        terms[f"smoothness_s{s}"] = l_sm
        smoothness = smoothness + config.smooth_weight * l_sm / (2**s * n)

    # ---- feature-metric term, once, at half resolution
    feature_metric_raw = zero
    if config.use_feature_metric:
        h2, w2 = phi_target.shape[1:3]
        disp_half = losses.bilinear_resize(disparities[0], h2, w2)[..., 0]
        _, depth_half = geometry.disp_to_depth(disp_half, config.min_depth, config.max_depth)
        K_half = geometry.half_resolution_intrinsics(K)
        warped_phi, _ = _warp_sources(
            phi_sources, depth_half[:, None], K_half, source_T
        )  # [B,1,S,h2,w2,C]
        fm_maps = losses.feature_metric_error(phi_target[:, None], warped_phi[:, 0])  # [B,S,h2,w2]
        fm_min, _ = losses.min_reprojection(fm_maps, None)
        feature_metric_raw = fm_min.mean()
    feature_metric = config.fm_weight * feature_metric_raw

    total = photometric + smoothness + feature_metric
    terms.update(
        total=total,
        photometric=photometric,
        smoothness=smoothness,
        feature_metric=feature_metric,
        feature_metric_raw=feature_metric_raw,
    )
    return total, terms


def autoencoder_objective(
    reconstructions: Sequence[jax.Array],
    image: jax.Array,
    features: Sequence[jax.Array],
    *,
    config: ObjectiveConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """FeatureNet training loss (docs/method.md §5.1): w_rec L_rec + L_dis + L_cvt.

    L_rec = sum_s mean(pe(I_rec_s, I_s)) / 4 with bilinearly downsampled targets (resized scale by
    scale or each from the image: ``config.rec_targets``); over the
    encoder features f_i (i = 0..4): (-alpha D1(f_i) + beta D2(f_i)) / (2^i * 5), with edge weights
    exp(-mean_c |d I|) from the image area-downsampled to each feature's size (the reference's
    ``F.interpolate(mode="area")``).

    Args:
      reconstructions: 4 maps [B,h,w,3] finest first (H, H/2, H/4, H/8).
      image: [B,H,W,3] un-augmented input image in [0,1].
      features: 5 encoder maps [B,h_i,w_i,C_i], finest first.
      config: ObjectiveConfig (uses ssim_weight, use_robust_l1, alpha, beta, rec_weight, rec_targets).
    Returns:
      (total [], terms) with contributions ``rec`` (w_rec L_rec), ``dis`` (<= 0) and ``cvt`` (>= 0)
      that sum to ``total``.
    """
    if image.ndim != 4 or image.shape[-1] != 3:
        raise ValueError(
            f"autoencoder_objective: `image` must be [B,H,W,3], got shape {image.shape}"
        )
    if not reconstructions or not features:
        raise ValueError(
            f"autoencoder_objective: needs reconstructions and features, got {len(reconstructions)} and {len(features)}"
        )
    for i, f in enumerate(features):
        if f.ndim != 4 or f.shape[0] != image.shape[0]:
            raise ValueError(
                f"autoencoder_objective: features[{i}] must be [B={image.shape[0]},h,w,C], got shape {f.shape}"
            )
    rec = config.rec_weight * losses.reconstruction_loss(
        reconstructions,
        image,
        ssim_weight=config.ssim_weight,
        use_robust_l1=config.use_robust_l1,
        cascade=config.rec_targets == "cascade",
    )
    dis, cvt = losses.feature_regularization(features, image, alpha=config.alpha, beta=config.beta)
    total = rec + dis + cvt
    return total, {"total": total, "rec": rec, "dis": dis, "cvt": cvt}
