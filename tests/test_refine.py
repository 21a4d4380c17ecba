"""Online refinement: it lowers the sample's own objective and its depth error, leaves FeatureNet and
the running statistics alone, and the vmapped forms agree with refining one sample at a time."""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import config_base, system
from fmdepth_jax.data import pipeline, synthetic
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.refinement import per_sample
from fmdepth_jax.train import training

CONFIG_FILE = pathlib.Path(__file__).resolve().parents[1] / "configs" / "synthetic.py"
NUM_SAMPLES = 3
STEPS = 20  # the paper's (docs/method.md §7)
# A freshly initialised network starts far from any optimum; a larger step than the paper's 1e-4
# (meant for a trained model) makes 20 steps move it measurably, for the tests that refinement helps.
LR = 1e-3
# The vmapped and sequential forms are compared at the paper's learning rate. Their objectives
# agree to ~1e-7 at the first steps, but 20 Adam steps amplify float rounding (which differs between
# a batched and an unbatched convolution) the more the larger the step: measured on this config,
# the depths differ by 1.2e-4 (relative) at lr 1e-4 and by 4e-7 at 1e-5, but by 4 % at 1e-3, where
# the untrained network's trajectory is chaotic (its depth changes by a factor of 5 in 20 steps).
LR_PAPER = 1e-4


def tiny_config():
    return config_base.load_config(f"{CONFIG_FILE}:tiny")


@pytest.fixture(scope="module")
def setup():
    config = tiny_config()
    d = config.data
    nets = system.build_networks(config)
    params, stats = training.initial_variables(config, nets)  # seed 0: train()'s (cached) program
    source = synthetic.SyntheticSource(
        "test",
        NUM_SAMPLES,
        height=d.height,
        width=d.width,
        frame_ids=d.frame_ids,
        seed=0,
        frames_per_world=1,
    )
    dataset = pipeline.make_dataset(
        source, pipeline.PipelineOptions.one_pass(d, batch_size=NUM_SAMPLES)
    )
    batch = next(iter(dataset))
    rng = jax.random.PRNGKey(7)
    predict = jax.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))
    # The objective as training computes it (not through per_sample.py), FeatureNet's own losses left
    # out as refinement does (they do not depend on depth or pose parameters).
    frozen = dataclasses.replace(nets, feature_mode="frozen")
    objective = jax.jit(
        lambda p, s, x, r: system.batch_objective(frozen, p, s, x, r, train=False)[0]
    )

    # Sequential reference: sample i alone, key fold_in(rng, i) (the documented per-sample key).
    sequential = []
    for i in range(NUM_SAMPLES):
        sample = {
            k: jnp.asarray(v[i : i + 1]) for k, v in per_sample.select_inputs(batch, nets).items()
        }
        key = jax.random.fold_in(rng, i)
        refined, losses = per_sample.refine_with_losses_jit(
            nets, params, stats, sample, steps=STEPS, lr=LR, rng=key
        )
        # lr is traced: the second learning rate reuses the compilation.
        refined_spec, losses_spec = per_sample.refine_with_losses_jit(
            nets, params, stats, sample, steps=STEPS, lr=LR_PAPER, rng=key
        )
        sequential.append(
            dict(
                sample=sample,
                key=key,
                params=refined,
                losses=np.asarray(losses),
                params_spec=refined_spec,
                losses_spec=np.asarray(losses_spec),
            )
        )
    return dict(
        config=config,
        nets=nets,
        params=params,
        stats=stats,
        batch=batch,
        rng=rng,
        predict=predict,
        objective=objective,
        sequential=sequential,
    )


def _abs_rel(gt, pred):
    return depth_eval.depth_metrics(gt, pred, median_scaling=True, crop=None, max_depth=80.0)[
        "abs_rel"
    ]


@pytest.mark.slow
def test_refinement_lowers_the_objective_of_the_sample(setup):
    for i, seq in enumerate(setup["sequential"]):
        losses = seq["losses"]
        assert losses.shape == (STEPS + 1,) and np.all(np.isfinite(losses))
        before = float(
            setup["objective"](setup["params"], setup["stats"], seq["sample"], seq["key"])
        )
        after = float(setup["objective"](seq["params"], setup["stats"], seq["sample"], seq["key"]))
        np.testing.assert_allclose(losses[0], before, rtol=1e-5)  # step 0 sees the given model
        np.testing.assert_allclose(losses[-1], after, rtol=1e-5)  # the last entry: returned params
        assert after < 0.9 * before, (i, before, after)


@pytest.mark.slow
def test_refinement_lowers_the_depth_error_of_the_sample(setup):
    gts = setup["batch"]["depth_gt"]
    for i, seq in enumerate(setup["sequential"]):
        image = seq["sample"]["images_aug"][:, 0]
        before = _abs_rel(
            gts[i], np.asarray(setup["predict"](setup["params"], setup["stats"], image))[0]
        )
        after = _abs_rel(
            gts[i], np.asarray(setup["predict"](seq["params"], setup["stats"], image))[0]
        )
        assert after < before, (i, before, after)


@pytest.mark.slow
def test_only_depth_and_pose_change(setup):
    refined = setup["sequential"][0]["params"]
    for leaf_a, leaf_b in zip(
        jax.tree.leaves(refined["feature"]), jax.tree.leaves(setup["params"]["feature"])
    ):
        np.testing.assert_array_equal(np.asarray(leaf_a), np.asarray(leaf_b))
    for name in per_sample.TRAINABLE:
        delta = max(
            float(jnp.max(jnp.abs(a - b)))
            for a, b in zip(jax.tree.leaves(refined[name]), jax.tree.leaves(setup["params"][name]))
        )
        assert delta > 0, name
    assert jax.tree.structure(refined) == jax.tree.structure(setup["params"])


@pytest.mark.slow
# The two defaults (accelerators: one call per chunk, scan over steps, vmap over samples; CPU: steps
# from Python, one sample at a time); the mixed forms share their pieces and cost 2 more minutes.
# scan_vmap runs refine_batch's program (per_sample._refine_each) too, so it checks its numbers.
@pytest.mark.parametrize(
    "loop,vmap_width", [("scan", None), ("host", 1)], ids=["scan_vmap", "host_per_sample"]
)
def test_refine_split_matches_sequential(setup, loop, vmap_width):
    nets, params, stats = setup["nets"], setup["params"], setup["stats"]
    # chunk_size 2 over 3 samples: one full chunk and one padded chunk, one compilation.
    depths, losses = per_sample.refine_split(
        nets,
        params,
        stats,
        setup["batch"],
        chunk_size=2,
        steps=STEPS,
        lr=LR_PAPER,
        rng=setup["rng"],
        with_losses=True,
        loop=loop,
        vmap_width=vmap_width,
    )
    assert depths.shape == (NUM_SAMPLES,) + setup["batch"]["images"].shape[2:4]
    assert losses.shape == (NUM_SAMPLES, STEPS + 1)
    for i, seq in enumerate(setup["sequential"]):
        image = seq["sample"]["images_aug"][:, 0]
        expected = np.asarray(setup["predict"](seq["params_spec"], stats, image))[0]
        initial = np.asarray(setup["predict"](params, stats, image))[0]
        np.testing.assert_allclose(losses[i, :3], seq["losses_spec"][:3], rtol=1e-5)
        np.testing.assert_allclose(losses[i], seq["losses_spec"], rtol=1e-4)
        np.testing.assert_allclose(depths[i], expected, rtol=1e-3)
        # The refinement moved the depth by far more than the two forms differ.
        assert np.max(np.abs(expected - initial) / initial) > 0.02


@pytest.mark.slow  # the module's set-up compiles the sequential refinement
def test_refine_batch_gives_each_sample_its_own_networks(setup):
    # refine_batch's numbers are checked by test_refine_split_matches_sequential[scan_vmap]:
    # refine_chunk's fully vmapped form runs refine_batch's program (per_sample._refine_each) and then
    # predicts, so a sample refined with another's inputs or networks fails there. Here: the
    # layout of its result, traced without compiling.
    nets, params, stats = setup["nets"], setup["params"], setup["stats"]
    two = {k: v[:2] for k, v in per_sample.select_inputs(setup["batch"], nets).items()}
    batched = jax.eval_shape(
        lambda p, s, x, r: per_sample.refine_batch(nets, p, s, x, steps=STEPS, lr=LR_PAPER, rng=r),
        params,
        stats,
        two,
        setup["rng"],
    )
    assert jax.tree.structure(batched) == jax.tree.structure(params)
    for name in per_sample.TRAINABLE:
        for a, b in zip(jax.tree.leaves(batched[name]), jax.tree.leaves(params[name])):
            assert a.shape == (2,) + b.shape and a.dtype == b.dtype
    for a, b in zip(jax.tree.leaves(batched["feature"]), jax.tree.leaves(params["feature"])):
        assert a.shape == b.shape  # shared, not copied per sample
    one = jax.eval_shape(per_sample.sample_params, batched, 1)
    assert jax.tree.map(lambda x: x.shape, one) == jax.tree.map(lambda x: x.shape, params)


def test_refine_batch_passes_its_settings_and_per_sample_keys(monkeypatch):
    # What refine_batch adds to _refine_each (whose numbers scan_vmap checks): the steps, lr and
    # mode it was given, sample i's key fold_in(rng, i), and the given networks for steps=0.
    nets, sample = _cheap_inputs()
    two = {k: np.concatenate([v, v]) for k, v in sample.items()}
    params = {"depth": {"w": np.ones(3)}, "pose": {"w": np.ones(2)}, "feature": {"w": np.zeros(1)}}
    seen = {}

    def recording(nets_, params_, stats_, samples, keys, *, steps, lr, train):
        seen.update(
            keys=np.asarray(keys), steps=steps, lr=lr, train=train, n=len(samples["images"])
        )
        return {
            k: jax.tree.map(lambda x: np.stack([x + 1, x + 2]), params_[k])
            for k in per_sample.TRAINABLE
        }, None

    monkeypatch.setattr(per_sample, "_refine_each", recording)
    rng = jax.random.PRNGKey(3)
    out = per_sample.refine_batch(nets, params, {}, two, steps=7, lr=0.25, rng=rng, train=True)
    assert (seen["steps"], seen["lr"], seen["train"], seen["n"]) == (7, 0.25, True, 2)
    want = np.stack([np.asarray(jax.random.fold_in(rng, i)) for i in range(2)])
    np.testing.assert_array_equal(seen["keys"], want)
    np.testing.assert_array_equal(out["depth"]["w"], [[2, 2, 2], [3, 3, 3]])
    assert out["feature"] is params["feature"]
    seen.clear()
    still = per_sample.refine_batch(nets, params, {}, two, steps=0, rng=rng)
    assert not seen  # nothing refined
    np.testing.assert_array_equal(still["pose"]["w"], np.ones((2, 2)))


def _cheap_inputs():
    """Nets and a zero sample of the tiny config (no compilation: the checks run before tracing)."""
    config = tiny_config()
    d = config.data
    f = len(d.frame_ids)
    sample = {
        "images": np.zeros((1, f, d.height, d.width, 3), np.float32),
        "images_aug": np.zeros((1, f, d.height, d.width, 3), np.float32),
        "pose_images_aug": np.zeros((1, f, d.pose_height, d.pose_width, 3), np.float32),
        "K": np.eye(3, dtype=np.float32)[None],
        "stereo_T": np.eye(4, dtype=np.float32)[None],
        "depth_gt": np.zeros((1, d.height, d.width), np.float32),  # ignored
    }
    return system.build_networks(config), sample


def test_zero_steps_returns_the_given_params_and_inputs_are_checked():
    nets, sample = _cheap_inputs()
    params = {"depth": {"w": np.ones(3)}, "pose": {"w": np.ones(2)}, "feature": {"w": np.zeros(1)}}
    assert per_sample.refine(nets, params, {}, sample, steps=0, rng=jax.random.PRNGKey(0)) is params
    two = {k: np.concatenate([v, v]) for k, v in sample.items()}
    with pytest.raises(ValueError, match="leading batch 1"):
        per_sample.refine(nets, None, None, two, rng=jax.random.PRNGKey(0))
    with pytest.raises(KeyError, match="pose_images_aug"):
        per_sample.refine(
            nets,
            None,
            None,
            {k: v for k, v in sample.items() if k != "pose_images_aug"},
            rng=jax.random.PRNGKey(0),
        )
    with pytest.raises(KeyError, match="stereo_T"):
        per_sample.refine_split(
            nets, None, None, {k: v for k, v in sample.items() if k != "stereo_T"}
        )
    with pytest.raises(ValueError, match="vmap_width"):
        per_sample.refine_split(nets, None, None, two, chunk_size=2, vmap_width=3)
    with pytest.raises(ValueError, match="loop="):
        per_sample.refine_split(nets, None, None, two, loop="python")
    assert per_sample.default_strategy("cpu") == ("host", 1)
    assert per_sample.default_strategy("gpu") == ("scan", None)
    assert set(per_sample.select_inputs(sample, nets)) == {
        "images",
        "images_aug",
        "pose_images_aug",
        "K",
        "stereo_T",
    }


@pytest.mark.slow
def test_evaluate_adds_refined_rows(setup, tmp_path):
    from fmdepth_jax.evaluation import run as eval_run

    config = setup["config"].copy_and_resolve_references()
    config.data.num_test = 2
    config.eval.refine_steps, config.eval.refine_lr, config.eval.refine_chunk = 3, LR, 1
    state = {"params": setup["params"], "batch_stats": setup["stats"]}
    depth = eval_run.evaluate_checkpoint(
        config, tmp_path, nets=setup["nets"], state=state, baselines=False
    )["depth"]
    refined_row = depth["model + 3-step online refinement per sample (median scaling)"]
    # The same refinement called directly on the test samples gives the row's numbers.
    test = eval_run.collect_test_set(config)
    direct = per_sample.refine_split(
        setup["nets"],
        setup["params"],
        setup["stats"],
        test,
        chunk_size=1,
        steps=3,
        lr=LR,
        rng=jax.random.PRNGKey(config.seed),
    )
    expected = eval_run.depth_results(test["depth_gt"], direct, stereo_scale=None)["median"]
    np.testing.assert_allclose(refined_row["abs_rel"], expected["abs_rel"], rtol=1e-5)
    assert refined_row["abs_rel"] != depth["model (median scaling)"]["abs_rel"]
