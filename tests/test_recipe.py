"""The recipe's joints, end to end on the synthetic world at test size: FeatureNet pre-training,
FeatDepth with that FeatureNet frozen (``train.feature_init``), then the evaluation; and a stage 2
pointed at a missing or wrong-kind stage-1 file stopping before anything is compiled or written."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest
from jax import monitoring

from fmdepth_jax import system, weights
from fmdepth_jax.evaluation import depth as depth_eval
from fmdepth_jax.evaluation import run as eval_run
from fmdepth_jax.train import checkpointing, training
from fmdepth_jax.weights import convert as C
from fmdepth_jax.weights.convert.mapping import _flatten, _torch_shape
from tiny import tiny_config

_COMPILES: list[str] = []
monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: (
        _COMPILES.append(event) if event.endswith("backend_compile_duration") else None
    )
)


def _config(**overrides):
    return tiny_config(
        **{"train.num_steps": 2, "train.val_batches": 0, "train.log_every": 1, **overrides}
    )


def _stage1(**overrides):
    return _config(**{"train.feature_mode": "autoencoder", "data.frame_ids": (0,), **overrides})


def _stage2(feature_init, **overrides):
    return _config(
        **{"train.feature_mode": "frozen", "train.feature_init": str(feature_init), **overrides}
    )


@pytest.mark.slow
def test_pretrain_then_frozen_feature_net_then_evaluate(tmp_path, capsys):
    stage1, stage2 = tmp_path / "autoencoder", tmp_path / "featdepth"
    training.train(_stage1(), stage1)
    training.train(_stage2(stage1), stage2)
    out = capsys.readouterr().out
    assert "train.feature_init: filled feature (" in out and str(stage1) in out
    first = checkpointing.Checkpointer(
        stage1 / "checkpoints", async_save=False, read_only=True
    ).restore_raw()
    final = checkpointing.Checkpointer(
        stage2 / "checkpoints", async_save=False, read_only=True
    ).restore_raw()
    assert int(final["step"]) == 2
    # The frozen FeatureNet of the final checkpoint is stage 1's, bit for bit ...
    chex.assert_trees_all_equal(final["params"]["feature"], first["params"]["feature"])
    chex.assert_trees_all_equal(final["batch_stats"]["feature"], first["batch_stats"]["feature"])
    # ... and it was trained in stage 1 (not a fresh random one that both happened to share).
    fresh, _ = training.initial_variables(_stage1(), system.build_networks(_stage1()))
    assert any(
        np.any(np.asarray(a) != np.asarray(b))
        for a, b in zip(
            jax.tree.leaves(first["params"]["feature"]), jax.tree.leaves(fresh["feature"])
        )
    )
    results = eval_run.evaluate_checkpoint(_stage2(stage1), stage2, baselines=False)
    assert results["num_test_images"] == 8 and (stage2 / "results.json").is_file()
    # The evaluation scored stage 2's final weights on the test images: their depth of each test
    # target (frame 0), median-scaled against the rendered ground truth, gives the same row.
    test = eval_run.collect_test_set(_stage2(stage1))
    nets = system.build_networks(_stage2(stage1))
    preds = eval_run.predict_test_depths(
        nets, final["params"], final["batch_stats"], test["images"][:, 0], 8
    )
    expected = depth_eval.evaluate_depth(
        list(test["depth_gt"]), list(preds), median_scaling=True, crop=None, max_depth=80.0
    )
    assert results["depth"]["model (median scaling)"]["abs_rel"] == pytest.approx(
        expected["abs_rel"], rel=1e-5
    )
    assert results["depth"]["model (median scaling)"]["a1"] == pytest.approx(
        expected["a1"], rel=1e-5
    )
    # ... which tells those weights from stage 2's starting ones (two steps away).
    start_params, start_stats = training.initial_variables(_stage2(stage1), nets)
    start = eval_run.predict_test_depths(nets, start_params, start_stats, test["images"][:, 0], 8)
    before = depth_eval.evaluate_depth(
        list(test["depth_gt"]), list(start), median_scaling=True, crop=None, max_depth=80.0
    )
    print(
        f"abs_rel {before['abs_rel']:.6f} at the start of stage 2, {expected['abs_rel']:.6f} after"
    )
    assert before["abs_rel"] != pytest.approx(expected["abs_rel"], rel=1e-4)


def _torchvision_resnet18_state_dict() -> dict[str, np.ndarray]:
    """Random tensors under torchvision's ResNet-18 keys and shapes (from the converter's rules)."""
    rs = np.random.RandomState(0)
    template = C.encoder_template(18)
    shapes = _flatten(template)
    return {
        key: rs.rand(*_torch_shape(tuple(shapes[t.path].shape), t.transform)).astype(np.float32)
        for key, t in C.mapping_for(template, {"": ("", C.resnet_module_name)}).items()
    }


def test_stage2_with_a_missing_or_wrong_kind_stage1_stops_before_compiling(tmp_path):
    missing = tmp_path / "no_such_run"
    resnet = tmp_path / "resnet18.npz"
    np.savez(resnet, **_torchvision_resnet18_state_dict())
    for path, message in (
        (missing, "no_such_run: no such file or folder"),
        (resnet, "is a bare ResNet encoder .* not feature"),
    ):
        workdir = tmp_path / f"run_{path.stem}"
        before = len(_COMPILES)
        with pytest.raises(weights.WeightsError, match=message):
            training.train(_stage2(path), workdir)
        assert len(_COMPILES) == before, "compiled something before checking the stage-1 weights"
        assert not workdir.exists(), "wrote into the workdir before checking the stage-1 weights"
