"""The switches of docs/fidelity.md that restore the authors' behaviour, on the tiny networks.

(The numbers against the authors' own code are in tests/test_reference_parity.py.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import config_base, system
from fmdepth_jax.train import training
from tiny import tiny_config


def _batch(config, seed=0):
    rng = np.random.default_rng(seed)
    d = config.data
    f, b = len(d.frame_ids), 2
    images = rng.uniform(0.1, 0.9, (b, f, d.height, d.width, 3)).astype(np.float32)
    K = np.array(
        [[0.58 * d.width, 0, 0.5 * d.width], [0, 1.92 * d.height, 0.5 * d.height], [0, 0, 1]],
        np.float32,
    )
    stereo_T = np.repeat(np.eye(4, dtype=np.float32)[None], b, 0)
    stereo_T[:, 0, 3] = -0.015
    return {
        "images": jnp.asarray(images),
        "images_aug": jnp.asarray(np.clip(images * 1.2, 0, 1)),
        "pose_images_aug": jnp.asarray(images),
        "K": jnp.asarray(np.repeat(K[None], b, 0)),
        "stereo_T": jnp.asarray(stereo_T),
    }


def _variables(config):
    nets = system.build_networks(config)
    # As train() starts (seed 0), jitted: one program, which the other tests and train.py runs share
    # through the persistent cache, instead of a few hundred compiled operations.
    params, stats = training.initial_variables(config, nets)
    return nets, params, stats


@pytest.mark.slow  # two compiles of the gradient of the joint objective
def test_fm_gradient_reaches_featurenet_only_when_asked():
    """loss.fm_trains_featurenet (the authors' mono_fm_joint): the feature-metric term's gradient
    with respect to FeatureNet is exactly zero by default and not zero with the switch."""
    grads = {}
    for on in (False, True):
        config = tiny_config(**{"train.feature_mode": "joint", "loss.fm_trains_featurenet": on})
        nets, params, stats = _variables(config)
        batch = _batch(config)

        def fm_term(feature_params):
            full = dict(params, feature=feature_params)
            _, (terms, _) = system.batch_objective(
                nets, full, stats, batch, jax.random.key(1), train=True
            )
            return terms["feature_metric"]

        grads[on] = jax.jit(jax.grad(fm_term))(params["feature"])
    off = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads[False])])
    on = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads[True])])
    assert np.all(off == 0)
    assert np.abs(on).max() > 0


def test_fm_trains_featurenet_needs_the_joint_mode():
    config = tiny_config(**{"train.feature_mode": "frozen", "loss.fm_trains_featurenet": True})
    problems = config_base.config_problems(config)
    assert any("loss.fm_trains_featurenet" in p and "'frozen'" in p for p in problems), problems


def test_featurenet_pretraining_reconstructs_the_unjittered_frames():
    """As the authors' autoencoder (its input and target are ("color", 0, 0)): the jittered network
    inputs play no part in FeatureNet pre-training."""
    config = tiny_config(**{"train.feature_mode": "autoencoder"})
    nets, params, stats = _variables(config)
    assert nets.objective_config.rec_targets == "cascade"
    batch = _batch(config)
    loss = jax.jit(
        lambda b: system.batch_objective(nets, params, stats, b, jax.random.key(0), train=False)[0]
    )
    other_jitter = dict(batch, images_aug=jnp.clip(batch["images_aug"] * 0.5, 0, 1))
    assert float(loss(other_jitter)) == float(loss(batch))
    other_images = dict(batch, images=jnp.clip(batch["images"] * 0.5, 0, 1))
    assert float(loss(other_images)) != pytest.approx(float(loss(batch)), rel=1e-3)


def test_pose_pairs_separate_changes_only_the_training_statistics():
    """model.pose_pairs='separate' (the authors' predict_poses): the same poses in inference; in
    training each pair normalised with its own batch statistics, running statistics updated twice."""
    results = {}
    for mode in ("stacked", "separate"):
        config = tiny_config(**{"model.pose_pairs": mode})
        nets, params, stats = _variables(config)
        batch = _batch(config)
        fn = jax.jit(
            lambda train: system.predict_poses(
                nets, params, stats, batch["pose_images_aug"], train=train
            ),
            static_argnums=0,
        )
        results[mode] = (fn(False), fn(True))
    (eval_a, _), (train_a, stats_a) = results["stacked"]
    (eval_b, _), (train_b, stats_b) = results["separate"]
    np.testing.assert_allclose(eval_a, eval_b, rtol=1e-6, atol=1e-7)
    assert not np.allclose(train_a, train_b, rtol=1e-4, atol=1e-6)

    # The running mean of the encoder's first BatchNorm (bn1) from the batch means of its input,
    # conv1 of each normalised pair (the earlier frame first), computed here: stacked, one
    # momentum-0.9 update with the mean over both pairs; separate, one update per pair in frame
    # order, the second on top of the first. Both modes start from the same variables (seed 0).
    images = np.asarray(batch["pose_images_aug"])
    target, earlier, later = (images[:, nets.frame_ids.index(f)] for f in (0, -1, 1))
    pair_means = [
        _conv1_mean(params["pose"]["encoder"]["conv1"]["kernel"], pair)
        for pair in (np.concatenate([earlier, target], -1), np.concatenate([target, later], -1))
    ]
    start = np.asarray(stats["pose"]["encoder"]["bn1"]["mean"])
    np.testing.assert_allclose(
        stats_a["encoder"]["bn1"]["mean"],
        0.9 * start + 0.1 * (pair_means[0] + pair_means[1]) / 2,
        rtol=1e-4,
        atol=1e-6,
    )
    np.testing.assert_allclose(
        stats_b["encoder"]["bn1"]["mean"],
        0.9 * (0.9 * start + 0.1 * pair_means[0]) + 0.1 * pair_means[1],
        rtol=1e-4,
        atol=1e-6,
    )


def _conv1_mean(kernel, pair: np.ndarray) -> np.ndarray:
    """Mean over batch and pixels of the ResNet stem's 7x7/2 convolution (zero padding 3, no bias)
    of a pair [B,H,W,6] in [0,1], normalised as the pose encoder does: -> [C]."""
    x = (jnp.asarray(pair) - 0.45) / 0.225
    y = jax.lax.conv_general_dilated(
        x,
        jnp.asarray(kernel),
        (2, 2),
        [(3, 3), (3, 3)],
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=jax.lax.Precision.HIGHEST,
    )
    return np.asarray(jnp.mean(y, axis=(0, 1, 2)))
