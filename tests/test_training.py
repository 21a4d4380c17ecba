"""Training: the train step on the tiny synthetic config, schedule, resume, sharding, robustness."""

from __future__ import annotations

import json
import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax import system
from fmdepth_jax.data import make_source, pipeline
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.evaluation import run as eval_run
from fmdepth_jax.runtime import parallel
from fmdepth_jax.train import checkpointing, training
from tiny import CONFIG_FILE, tiny_config


def batches(config, count, batch_size=None):
    d = config.data
    options = pipeline.PipelineOptions.from_data(
        d, batch_size=batch_size or config.train.batch_size, seed=config.seed, augment=d.augment
    )
    ds = pipeline.make_dataset(make_source(d, "train"), options)
    it = iter(ds)
    return [next(it) for _ in range(count)]


@pytest.fixture(scope="module")
def setup():
    """Networks, optimiser, a fresh state and the compiled single-device step, shared by the tests.

    The initial variables and the step are train()'s own (``training.train_functions`` on a
    one-device mesh, 32 steps an epoch as train() counts them), so the calls of ``train()`` below
    run this very step, and those in other processes load its compilation from the persistent
    cache. The step donates its state: pass it a copy of ``state``.
    """
    config = tiny_config()
    nets = system.build_networks(config)
    params, stats = training.initial_variables(config, nets)
    mesh = parallel.make_data_mesh(jax.devices()[:1])
    tx, jitted, _ = training.train_functions(config, nets, 32, mesh)
    # Placed as train() places them: the mesh's sharding is part of the arrays' types, so a state or
    # batch placed otherwise would be another signature (a second trace, another program).
    state = jax.device_put(
        training.create_state(
            params, stats, tx, jax.random.PRNGKey(config.seed), config.train.feature_mode
        ),
        parallel.replicated(mesh),
    )
    data = [system.model_inputs(b, nets) for b in batches(config, 30)]
    _, schedule = training.make_optimizer(config, 32)
    return dict(
        config=config,
        nets=nets,
        state=state,
        jitted=jitted,
        data=data,
        step_fn=training.make_train_step(nets, tx, schedule),
        mesh=mesh,
    )


def train_step(setup, state, batch):
    """One step of the shared compiled step (the batch placed as train() places it)."""
    return setup["jitted"](state, parallel.to_global(batch, setup["mesh"]))


def run_steps(setup, state, data):
    metrics = []
    for batch in data:
        state, m = train_step(setup, state, batch)
        metrics.append(jax.device_get(m))
    return state, metrics


def test_train_keeps_its_jitted_functions_for_the_same_settings():
    """A second train() in the process gets the same jitted step (jax then reuses its trace and
    compilation), and any setting the step depends on gives new ones. Nothing is compiled here."""
    config = tiny_config()
    nets = system.build_networks(config)
    mesh = parallel.make_data_mesh(jax.devices()[:1])
    first = training.train_functions(config, nets, 32, mesh)
    again = training.train_functions(
        tiny_config(),
        system.build_networks(tiny_config()),
        32,
        parallel.make_data_mesh(jax.devices()[:1]),
    )
    assert all(a is b for a, b in zip(first, again))
    for other in (
        training.train_functions(tiny_config(**{"train.lr": 3e-4}), nets, 32, mesh),
        training.train_functions(config, nets, 16, mesh),
        training.train_functions(config, nets, 32, parallel.make_data_mesh(jax.devices()[:2])),
        training.train_functions(
            config,
            system.build_networks(tiny_config(**{"train.feature_mode": "frozen"})),
            32,
            mesh,
        ),
    ):
        assert other[1] is not first[1] and other[2] is not first[2]


def test_schedule_warmup_and_halving():
    schedule = training.learning_rate_schedule(
        1e-4, steps_per_epoch=100, warmup_steps=500, decay_epochs=(20, 30)
    )
    np.testing.assert_allclose(schedule(0), 1e-4 / 3, rtol=1e-6)
    np.testing.assert_allclose(schedule(250), 1e-4 / 3 + (1e-4 - 1e-4 / 3) * 0.5, rtol=1e-5)
    np.testing.assert_allclose(schedule(500), 1e-4, rtol=1e-6)
    np.testing.assert_allclose(schedule(1999), 1e-4, rtol=1e-6)
    np.testing.assert_allclose(schedule(2000), 5e-5, rtol=1e-6)
    np.testing.assert_allclose(schedule(3000), 2.5e-5, rtol=1e-6)


@pytest.fixture(scope="module")
def trained(setup):
    """The shared step run 30 times from a copy of the fresh state: ``{"state", "metrics"}``."""
    state, metrics = run_steps(setup, jax.tree.map(jnp.array, setup["state"]), setup["data"])
    return dict(state=state, metrics=metrics)


def probe_losses(setup, state, data) -> np.ndarray:
    """The training objective of ``state``'s parameters on each batch of ``data``, [len(data)]: the
    loss the shared step reports before its update, with the step counter (which picks the step's
    random streams) at 0 whatever ``state``'s, so that two states are scored alike."""
    probe = jax.device_put(
        dict(jax.tree.map(jnp.array, state), step=jnp.zeros((), jnp.int32)),
        parallel.replicated(setup["mesh"]),
    )
    losses = []
    for batch in data:
        copy = jax.tree.map(jnp.array, probe)  # the step donates its state
        losses.append(float(train_step(setup, copy, batch)[1]["total"]))
    return np.array(losses)


@pytest.mark.slow
def test_loss_goes_down_and_compiles_once(setup, trained):
    """After 30 steps the objective is lower than at the start on each of 5 batches that training
    never saw, by more than 5 % on average (9 % measured). Scored on the same batches before and
    after: the objective of one batch differs from another's by up to 19 %, more than 30 steps
    take off it. The step was traced and compiled once."""
    state, metrics = trained["state"], trained["metrics"]
    assert np.all(np.isfinite([m["total"] for m in metrics]))
    assert int(state["step"]) == 30 and int(state["nonfinite"]) == 0
    held_out = [system.model_inputs(b, setup["nets"]) for b in batches(setup["config"], 35)[30:]]
    before = probe_losses(setup, setup["state"], held_out)
    after = probe_losses(setup, state, held_out)
    print(f"held-out objective before {np.round(before, 4)}, after 30 steps {np.round(after, 4)}")
    assert np.all(after < before), (before, after)
    assert np.mean((before - after) / before) > 0.05, (before, after)
    assert setup["jitted"]._cache_size() == 1  # every call above, one trace and compilation


@pytest.mark.slow
def test_depth_does_not_collapse(setup, trained):
    """The guard against the known pitfall (scale swinging by orders of magnitude): 70 steps on from
    the 30 of ``trained``, the stereo-scaled depth of test images stays within the world's range and
    the median-scaled error is below the untrained model's (after 30 steps the tiny model is not
    better yet: abs_rel 0.60 untrained, 0.65 at 30 steps, 0.43 at 100, measured on this config)."""
    config, nets = setup["config"], setup["nets"]
    test = eval_run.collect_test_set(config)
    predict = jax.jit(lambda p, s, x: system.predict_depth(nets, p, s, x))

    def evaluate(state):
        pred = np.asarray(predict(state["params"], state["batch_stats"], test["images"][:, 0]))
        metric = config.eval.stereo_scale * pred  # MS: the nominal 0.015 baseline fixes the scale
        abs_rel = depth_eval.evaluate_depth(
            list(test["depth_gt"]), list(pred), median_scaling=True, crop=None, max_depth=80.0
        )["abs_rel"]
        return np.median(metric, axis=(1, 2)), abs_rel

    more = [system.model_inputs(b, nets) for b in batches(config, 100)[30:]]
    resumed, _ = run_steps(setup, jax.tree.map(jnp.array, trained["state"]), more)
    medians_before, abs_rel_before = evaluate(setup["state"])
    medians_after, abs_rel_after = evaluate(resumed)
    gt_valid = test["depth_gt"][test["depth_gt"] > 0]
    print(
        f"median metric depth before {np.median(medians_before):.2f} m, after "
        f"{np.median(medians_after):.2f} m (ground truth {np.median(gt_valid):.2f} m); abs_rel "
        f"{abs_rel_before:.3f} -> {abs_rel_after:.3f}"
    )
    # Within the synthetic world's depths (0.1 m .. the 80 m far plane), per image.
    assert np.all(medians_after > 0.1) and np.all(medians_after < 80.0), medians_after
    assert abs_rel_after < abs_rel_before


def test_frozen_feature_net_is_untouched(tmp_path):
    """A step of train() in frozen mode changes DepthNet and leaves FeatureNet's parameters and
    BatchNorm statistics as they started."""
    config = tiny_config(
        **{"train.feature_mode": "frozen", "train.num_steps": 1, "train.val_batches": 0}
    )
    params, stats = training.initial_variables(config, system.build_networks(config))
    training.train(config, tmp_path)
    final = checkpointing.Checkpointer(
        tmp_path / "checkpoints", async_save=False, read_only=True
    ).restore_raw()
    assert int(final["step"]) == 1
    chex.assert_trees_all_equal(final["params"]["feature"], params["feature"])
    chex.assert_trees_all_equal(final["batch_stats"]["feature"], stats["feature"])
    changed = jax.tree.leaves(
        jax.tree.map(
            lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))),
            final["params"]["depth"],
            params["depth"],
        )
    )
    assert any(changed)


@pytest.mark.slow
def test_nan_batch_is_skipped_and_counted(setup):
    state = jax.tree.map(jnp.array, setup["state"])
    bad = dict(setup["data"][0])
    bad["images"] = bad["images"].copy()
    bad["images"][0, 1, 3, 4, 0] = np.nan
    new_state, metrics = train_step(
        setup, state, bad
    )  # donates the copy; setup["state"] is its twin
    assert float(metrics["skipped"]) == 1.0
    assert int(new_state["nonfinite"]) == 1
    assert int(new_state["step"]) == 1
    chex.assert_trees_all_equal(new_state["params"], setup["state"]["params"])
    chex.assert_trees_all_equal(new_state["opt_state"], setup["state"]["opt_state"])


@pytest.mark.slow
def test_two_devices_match_one_device(setup):
    """The global batch of 2 split over two devices (one sample each) steps as on one device. The
    one-device side is the module's compiled step, so only the two-device program is compiled here
    (the eight-device version compiled a one-device batch-8 step as well: 111 s against 52 s, one
    after the other on one host); more devices per process are the two-process test's (2 x 2)."""
    assert jax.device_count() >= 2, "conftest should provide 8 fake CPU devices"
    batch = setup["data"][0]
    results, metrics = [], []
    for devices, step in ((jax.devices()[:1], setup["jitted"]), (jax.devices()[:2], None)):
        mesh = parallel.make_data_mesh(devices)
        state = jax.device_put(jax.tree.map(jnp.array, setup["state"]), parallel.replicated(mesh))
        step = step or training.jit_train_step(setup["step_fn"], mesh)
        new_state, m = step(state, parallel.to_global(batch, mesh))
        results.append(jax.device_get(new_state["params"]))
        metrics.append(jax.device_get(m))
    # The loss and the gradient norm see the global batch (BatchNorm statistics included: one sample
    # per device, so statistics that were not global would show). The gradient norm's tolerance is
    # its rounding spread: two single-device compilations of the same step (XLA's default options
    # and the library's, fmdepth_jax.runtime.compiler) differed by 1.2e-4 relative, and 1 against 8 devices
    # by 1.2e-4 with the library's options (2.4e-7 with XLA's), with plain XLA convolutions as with
    # the library's, while the loss agreed to 1e-6.
    for key, rtol in (("total", 1e-5), ("photometric", 1e-5), ("grad_norm", 5e-4)):
        np.testing.assert_allclose(metrics[0][key], metrics[1][key], rtol=rtol, err_msg=key)
    # Adam's first step is about lr * sign(g): where g is at rounding level its sign may differ
    # between reduction orders, so a few elements may move by up to 2 lr; the rest must agree.
    lr = float(metrics[0]["lr"])
    a = np.concatenate([x.ravel() for x in jax.tree.leaves(results[0])])
    b = np.concatenate([x.ravel() for x in jax.tree.leaves(results[1])])
    assert np.max(np.abs(a - b)) <= 2.5 * lr
    assert np.mean(np.abs(a - b) < 1e-6) > 0.99


def _train(config, workdir):
    return training.train(config, workdir)


@pytest.mark.slow
def test_resume_is_bit_identical(tmp_path):
    config = tiny_config(
        **{"train.num_steps": 8, "train.checkpoint_every": 4, "train.val_every": 4}
    )
    straight = tmp_path / "straight"
    _train(config, straight)
    resumed = tmp_path / "resumed"
    _train(
        tiny_config(**{"train.num_steps": 4, "train.checkpoint_every": 4, "train.val_every": 4}),
        resumed,
    )
    _train(config, resumed)  # picks up step 4 from the workdir and runs to 8
    a = checkpointing.Checkpointer(straight / "checkpoints", async_save=False).restore_raw()
    b = checkpointing.Checkpointer(resumed / "checkpoints", async_save=False).restore_raw()
    assert int(a["step"]) == int(b["step"]) == 8
    chex.assert_trees_all_equal(a["params"], b["params"])
    chex.assert_trees_all_equal(a["opt_state"], b["opt_state"])
    chex.assert_trees_all_equal(a["batch_stats"], b["batch_stats"])
    lines = [json.loads(l) for l in (resumed / "metrics.jsonl").read_text().splitlines()]
    assert any("train/total" in l for l in lines)
    assert (resumed / "config.json").exists()


def test_corrupted_checkpoint_names_the_folder(tmp_path):
    config = tiny_config(**{"train.num_steps": 2, "train.log_every": 1})
    _train(config, tmp_path)
    step_dir = tmp_path / "checkpoints" / "2"
    assert step_dir.is_dir()
    for path in (step_dir / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"garbage")
    with pytest.raises(checkpointing.CheckpointError, match=str(step_dir)):
        _train(tiny_config(**{"train.num_steps": 4}), tmp_path)


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_exits(tmp_path):
    """train.py as users run it: SIGTERM after the first progress line (between checkpoints) saves
    that step and exits with 143, preempted rather than done."""
    import os
    import signal
    import subprocess
    import sys
    import time

    repo = pathlib.Path(__file__).resolve().parents[1]
    command = [
        sys.executable,
        str(repo / "train.py"),
        f"--config={CONFIG_FILE}:tiny",
        f"--workdir={tmp_path}",
        "--config.num_devices=1",
        "--config.train.num_steps=100000",
        "--config.train.log_every=2",
        "--config.train.val_every=100000",
        "--config.train.checkpoint_every=100000",
        "--config.eval.at_end=False",
    ]
    proc = subprocess.Popen(
        command,
        cwd=repo,
        env=dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines, deadline = [], time.time() + 900
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.lstrip().startswith("step "):
            proc.send_signal(signal.SIGTERM)
            break
    out = "".join(lines) + proc.communicate(timeout=600)[0]
    assert proc.returncode == 143, out[-3000:]
    assert "SIGTERM received: saving a checkpoint" in out, out[-3000:]
    saved = checkpointing.Checkpointer(tmp_path / "checkpoints", async_save=False).latest_step()
    assert saved is not None and 2 <= saved < 100000, (saved, out[-2000:])
