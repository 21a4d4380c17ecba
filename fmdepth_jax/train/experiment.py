"""What ``train.py`` runs: training, then (``config.eval.at_end``) the evaluation of the final model,
and the closing lines that say what the run shows and where its pictures are.

Kept apart from ``training`` so that the training loop imports nothing of the evaluation (which
itself builds on ``system``); notebooks call ``train_and_evaluate`` for the same behaviour.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections

from fmdepth_jax.data import video
from fmdepth_jax.evaluation import run as eval_run
from fmdepth_jax.runtime import lock
from fmdepth_jax.train import training

#: Runs shorter than this train too little to show the method: they check the installation.
SMOKE_STEPS = 100
MAIN_JOB = "python train.py --config=configs/synthetic.py --workdir=runs/synthetic"
TENSORBOARD_INSTALL = "pip install -e '.[tensorboard]'"


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """``training.train``'s result, with ``"eval"`` (``evaluate_checkpoint``'s results) added when
    ``config.eval.at_end`` and the run was not stopped by a signal.

    Re-running a finished run trains nothing; it evaluates only when ``results.json`` is missing,
    unreadable or of another step (a run stopped during its final evaluation), and otherwise
    returns the results that ``results.json`` holds as ``"eval"``. The run folder's
    lock is held from the start of training to the end of the evaluation."""
    with lock.kept(workdir):
        result = training.train(config, workdir)
        if not result["stopped_by"]:
            _evaluate_at_end(config, workdir, result)
            for line in closing_lines(config, workdir):
                print(line, flush=True)
    return result


def _recorded_results(results_file: pathlib.Path, step: int) -> tuple[dict | None, str | None]:
    """(the results in ``results_file``, None) when they are the evaluation of the final ``step``
    (results of older versions, which record no checkpoint, are taken as they are), else (None,
    what keeps them from being it)."""
    if not results_file.is_file():
        return None, "is missing"
    try:
        results = json.loads(results_file.read_text())
    except (OSError, ValueError) as error:
        return None, f"is unreadable ({type(error).__name__})"
    if not isinstance(results, dict):
        return None, "is not a JSON object"
    scored = results.get("checkpoint")
    if isinstance(scored, dict) and scored.get("step") not in (None, step):
        return None, f"holds the results of step {scored.get('step')}, not of the final step {step}"
    return results, None


def _evaluate_at_end(config: ml_collections.ConfigDict, workdir, result: dict) -> dict:
    results_file = pathlib.Path(workdir) / "results.json"
    if result["finished_before"] and config.eval.at_end:
        recorded, problem = _recorded_results(results_file, result["step"])
        if problem is None:
            print(f"Its evaluation is in {results_file}.", flush=True)
            result["eval"] = recorded  # what evaluating it again would give
            return result
        print(f"{results_file} {problem}: evaluating the final checkpoint.", flush=True)
    if config.eval.at_end and not result["stopped_by"] and _nothing_held_out(config):
        print(
            f"No evaluation: data.val_fraction=0 and no data.val_sequences hold out frames of "
            f"{config.data.root}; the model is in {workdir}. predict.py shows its depth.",
            flush=True,
        )
        return result
    if config.eval.at_end and not result["stopped_by"]:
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


def closing_lines(config: ml_collections.ConfigDict, workdir) -> list[str]:
    """What the run shows (a smoke run: the installation, not the method) and where to look."""
    workdir = pathlib.Path(workdir)
    lines = []
    steps = int(config.train.num_steps)
    if steps < SMOKE_STEPS:
        lines.append(
            f"This was a smoke run: its {steps} steps check the installation (training, "
            f"evaluation, the files written), not the method; a model trained this briefly is "
            f"expected to lose to the constant-depth baseline."
        )
        lines.append(
            f"The method shows in the main job: {MAIN_JOB}"
            if config.data.name == "synthetic"
            else "The method shows in a full-length run of this config."
        )
    tensorboard = workdir / "tensorboard"
    if tensorboard.is_dir():
        every = int(config.train.image_every)
        if every <= 0 or every > steps:
            pictures = "no pictures (train.image_every is past the run's end)"
        elif 2 * every > steps:
            pictures = f"the depth picture of step {every} under Images"
        else:
            pictures = f"a depth picture every {every} steps under Images"
        lines.append(
            f"TensorBoard ({TENSORBOARD_INSTALL}): tensorboard --logdir {tensorboard}: the training "
            f"curves under Scalars, {pictures}."
        )
    return lines
