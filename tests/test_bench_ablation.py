"""bench/ablation.py's statistics: the paired differences and their intervals, worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from fmdepth_jax.evaluation import run as eval_run
from suite_env import ROOT, load_script, missing


@pytest.fixture(scope="module")
def ablation():
    return load_script("bench_ablation", ROOT / "bench" / "ablation.py")


def test_paired_difference_by_hand(ablation):
    # Differences 0.01, 0.03, 0.02: mean 0.02, sample sd 0.01, t(0.975, 2) = 4.302653,
    # half-width 4.302653 * 0.01 / sqrt(3) = 0.024842: the interval [-0.0048, 0.0448] holds 0.
    d = ablation.paired_difference([0.21, 0.23, 0.22], [0.20, 0.20, 0.20])
    assert d["mean"] == pytest.approx(0.02, abs=1e-4)
    assert d["low"] == pytest.approx(0.02 - 0.024842, abs=1e-4)
    assert d["high"] == pytest.approx(0.02 + 0.024842, abs=1e-4)
    assert d["n"] == 3 and d["established"] is False
    # The same mean with a tenth of the spread is established; pairing removes the seeds' spread
    # (each baseline seed far from the others, each setting 0.02 above its own seed).
    d = ablation.paired_difference([0.121, 0.323, 0.222], [0.10, 0.30, 0.20])
    assert d["mean"] == pytest.approx(0.022, abs=1e-4) and d["established"] is True
    assert 0 < d["low"] < d["high"]
    # One pair: no interval.
    d = ablation.paired_difference([0.3], [0.2])
    assert d["n"] == 1 and d["low"] is None and d["high"] is None


def _run(setting, seed, overall, textureless, seconds=600.0):
    return {
        "setting": setting,
        "seed": seed,
        "seconds": seconds,
        "overall": {"abs_rel": overall, "a1": 0.8},
        "textureless": {"abs_rel": textureless, "a1": 0.7},
    }


def test_summary_pairs_by_seed_and_says_what_is_established(ablation):
    # Listed out of order: the pairing is by seed, not by position. full is 0.010 lower than
    # ph_smooth at every seed overall (established), and -0.01 / +0.01 / 0.0 on textureless pixels
    # (mean 0, not established). Seed 3 of full has no ph_smooth partner and is left out of the pairs.
    runs = [
        _run("ph_smooth", 0, 0.20, 0.30),
        _run("ph_smooth", 1, 0.25, 0.32),
        _run("ph_smooth", 2, 0.22, 0.31, seconds=900.0),
        _run("full", 2, 0.21, 0.31),
        _run("full", 0, 0.19, 0.29),
        _run("full", 1, 0.24, 0.33),
        _run("full", 3, 0.50, 0.50),
    ]
    summary = ablation.summarise(runs)
    assert summary["ph_smooth"]["overall_abs_rel"]["mean"] == pytest.approx(0.2233, abs=1e-4)
    assert summary["full"]["seeds"] == [0, 1, 2, 3]
    assert summary["ph_smooth"]["wall_seconds"] == {"total": 2100.0, "median_per_run": 600.0}
    overall = summary["full"]["vs_ph_smooth"]["overall_abs_rel"]
    assert overall["n"] == 3 and overall["mean"] == pytest.approx(-0.01, abs=1e-6)
    assert overall["established"] is True
    flat = summary["full"]["vs_ph_smooth"]["textureless_abs_rel"]
    assert flat["mean"] == pytest.approx(0.0, abs=1e-6) and flat["established"] is False
    assert "vs_ph_smooth" not in summary["ph_smooth"]
    lines = ablation.verdicts(summary)
    assert any("overall" in line and "lower, established" in line for line in lines)
    assert any("textureless" in line and "not established" in line for line in lines)


def test_a_run_trained_before_records_no_wall_time(ablation):
    rows = {"overall": {"abs_rel": 0.2, "a1": 0.8}, "textureless": {"abs_rel": 0.3, "a1": 0.7}}
    fresh = ablation.run_record(
        "synthetic", "rec", 1, 1500, rows, {"finished_before": False}, 612.34
    )
    assert fresh["seconds"] == 612.3 and fresh["overall"] == rows["overall"]
    again = ablation.run_record("synthetic", "rec", 1, 1500, rows, {"finished_before": True}, 2.0)
    assert "seconds" not in again and again["textureless"] == rows["textureless"]
    # the summary's wall time then counts the runs that trained: 612.3 s, not 614.3 s
    summary = ablation.summarise([fresh, dict(again, seed=2)])
    assert summary["rec"]["wall_seconds"]["total"] == pytest.approx(612.3)


def test_the_drive_error_maps_average_to_the_scored_abs_rel(ablation, shared_data, monkeypatch):
    """The picture's per-point errors are the overall row's protocol, point by point: each frame's
    mean error, averaged over the frames, is depth_results' median-scaled abs_rel."""
    if not (shared_data / "kitti_raw_0005").is_dir():
        missing(f"{shared_data / 'kitti_raw_0005'} is absent", "add the drive to the data folder")
    monkeypatch.setenv("FMDEPTH_SHARED_DATA", str(shared_data))
    scorer = ablation.DriveScorer(ablation.run_config("kitti_drive", "ph_smooth", 0, None))
    rng = np.random.default_rng(0)
    rows = np.linspace(2.0, 40.0, scorer.images.shape[1])[None, :, None]  # far at the top
    preds = (rows * rng.uniform(0.7, 1.3, scorer.images.shape[:3])).astype(np.float32)
    maps = scorer.error_maps(preds)
    assert maps.shape == (len(scorer.gts), *scorer.gts[0].shape)
    expected = eval_run.depth_results(scorer.gts, preds, crop="garg")["median"]["abs_rel"]
    assert np.mean([np.nanmean(m) for m in maps]) == pytest.approx(expected, rel=1e-6)
    assert sum(int(np.isfinite(m).sum()) for m in maps) == scorer.points
