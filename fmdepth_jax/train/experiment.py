"""What ``train.py`` runs: training, then (``config.eval.at_end``) the evaluation of the final model.

Kept apart from ``training`` so that the training loop imports nothing of the evaluation (which
itself builds on ``system``); notebooks call ``train_and_evaluate`` for the same behaviour.
"""

from __future__ import annotations

import pathlib

import ml_collections

from fmdepth_jax.train import training


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """``training.train``'s result, with ``"eval"`` (``evaluate_checkpoint``'s results) added when
    ``config.eval.at_end`` and the run was not stopped by a signal.

    Re-running a finished run trains nothing; it evaluates only when ``results.json`` is missing
    (a run stopped during its final evaluation)."""
    result = training.train(config, workdir)
    results_file = pathlib.Path(workdir) / "results.json"
    if result["finished_before"] and config.eval.at_end:
        if results_file.is_file():
            print(f"Its evaluation is in {results_file}.", flush=True)
            return result
        print(f"{results_file} is missing: evaluating the final checkpoint.", flush=True)
    if config.eval.at_end and not result["stopped_by"] and _nothing_held_out(config):
        print(
            f"No evaluation: data.val_fraction=0 and no data.val_sequences hold out frames of "
            f"{config.data.root}; the model is in {workdir}. predict.py shows its depth.",
            flush=True,
        )
        return result
    if config.eval.at_end and not result["stopped_by"]:
        from fmdepth_jax.data import video
        from fmdepth_jax.evaluation import run as eval_run

        try:
            result["eval"] = eval_run.evaluate_checkpoint(config, workdir)
        except video.NoHeldOutTargets as error:  # own footage too short to hold frames out
            print(
                f"No evaluation: {error}. The model is in {workdir}; predict.py shows its depth.",
                flush=True,
            )
    return result


def _nothing_held_out(config: ml_collections.ConfigDict) -> bool:
    """Own footage trained on every frame: there is no test split to evaluate."""
    d = config.data
    return d.name == "video" and not d.val_fraction and not tuple(d.val_sequences)
