"""A new user's first runs, through the entry points as a user starts them.

Progress lines around compilations, the persistent compilation cache of the entry points (a
second run, a re-run of a finished run, evaluate and predict compile nothing), Ctrl-C during a
compilation, the command line (--help, --print_config, evaluate.py without --config, the config a
checkpoint was trained with), TensorBoard pictures and the closing lines.

Compilations are counted in the child processes through jax.monitoring, by a sitecustomize module
that this file writes (``probe``): each backend compile's function name, seconds and whether it
came from the persistent cache.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import struct
import subprocess
import sys
import time
import tomllib

import cv2
import numpy as np
import pytest

from suite_env import ROOT, subprocess_env

TINY = f"--config={ROOT / 'configs' / 'synthetic.py'}:tiny"
# Two steps with a checkpoint, a progress line, a validation and a TensorBoard picture at step 2.
SHORT = [
    "--config.num_devices=1",
    "--config.train.num_steps=2",
    "--config.train.checkpoint_every=2",
    "--config.train.log_every=2",
    "--config.train.val_every=2",
    "--config.train.image_every=2",
    "--config.eval.at_end=False",
]
# The library's own jitted programs, as jax names them in its compile events.
LIBRARY_PROGRAMS = ("jit(train_step)", "jit(eval_step)", "jit(init)", "jit(picture)")

PROBE = """
import atexit, importlib.abc, importlib.util, json, os, sys

_records = {"compiles": []}
_open = []


def _register():
    import jax.monitoring as monitoring

    def on_start(event, value, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            _open.append(False)

    def on_event(event, **kwargs):
        if event == "/jax/compilation_cache/cache_hits" and _open:
            _open[-1] = True

    def on_duration(event, seconds, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration" and _open:
            hit = _open.pop()
            _records["compiles"].append([str(kwargs.get("fun_name")), seconds, hit])

    monitoring.register_scalar_listener(on_start)
    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)


class _AfterJax(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "jax":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("jax")
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            _register()

        spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _AfterJax())


@atexit.register
def _write():
    with open(os.environ["FIRST_HOUR_PROBE_OUT"], "w") as f:
        json.dump(_records, f)
"""


@pytest.fixture(scope="module")
def probe(tmp_path_factory) -> pathlib.Path:
    folder = tmp_path_factory.mktemp("probe")
    (folder / "sitecustomize.py").write_text(PROBE)
    return folder


def run_script(script, *args, probe_dir=None, env=None, timeout=900):
    """``(process, probe records or None)`` of ``python SCRIPT ARGS`` in the repository."""
    # Every program into the cache, however fast its compile: "loaded from the cache" in a second
    # run must not depend on how fast this machine compiled it the first time.
    env = dict(env or subprocess_env(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"))
    out = None
    if probe_dir is not None:
        out = probe_dir / f"records-{time.monotonic_ns()}.json"
        env["FIRST_HOUR_PROBE_OUT"] = str(out)
        env["PYTHONPATH"] = os.pathsep.join([str(probe_dir), env["PYTHONPATH"]])
    proc = subprocess.run(
        [sys.executable, str(ROOT / script), *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )
    records = json.loads(out.read_text()) if out is not None and out.is_file() else None
    return proc, records


def fresh_cache_env(folder: pathlib.Path) -> dict[str, str]:
    """The suite's environment without its compilation cache: the entry points' own default
    then puts the cache under ``$FMDEPTH_CACHE``."""
    env = subprocess_env(FMDEPTH_CACHE=str(folder))
    for name in list(env):
        if name.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE")):
            del env[name]
    return env


def compiled(records: dict, longer_than: float = 2.0) -> list:
    """The compiles that were not loaded from the cache and took longer than ``longer_than``
    seconds. Eager operations compile in milliseconds to a second on a loaded machine, in every
    run: those that happen to pass jax's time threshold for the cache are written to it, so the
    number of cache writes is not a test of anything."""
    return [c for c in records["compiles"] if not c[2] and c[1] > longer_than]


def loaded(records: dict, name: str) -> bool:
    """Whether every compile of the jitted function ``name`` came from the persistent cache."""
    found = [c for c in records["compiles"] if c[0] == name]
    return bool(found) and all(c[2] for c in found)


def tensorboard_images(folder: pathlib.Path) -> list[str]:
    """The image tags of every event file under ``folder``, read as TFRecords of Event protos."""
    from tensorboardX.proto import event_pb2

    tags = []
    for path in sorted(folder.rglob("events.out.tfevents.*")):
        data = path.read_bytes()
        offset = 0
        while offset + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            record = data[offset + 12 : offset + 12 + length]
            offset += 12 + length + 4
            event = event_pb2.Event.FromString(record)
            tags += [v.tag for v in event.summary.value if v.HasField("image")]
    return tags


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "script, own_flags",
    [
        ("train.py", ["--config", "--workdir"]),
        ("evaluate.py", ["--config", "--workdir", "--checkpoint", "--baselines"]),
        ("predict.py", ["--checkpoint", "--config", "--out", "--native_size", "--batch_size"]),
        ("export.py", ["--checkpoint", "--config", "--out", "--what", "--batch"]),
    ],
)
def test_help_lists_the_scripts_flags_with_their_help(script, own_flags):
    proc, _ = run_script(script, "--help", timeout=120)  # absl's --help exits with status 1
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    listed = {
        line.split(":")[0].strip().replace("[no]", ""): line
        for line in proc.stdout.splitlines()
        if line.startswith("  --")
    }
    for flag in [*own_flags, "--print_config", "--debug"]:
        assert flag in listed, (flag, proc.stdout[-3000:])
        assert len(listed[flag].split(":", 1)[1].strip()) > 10, listed[flag]  # a help text


def test_print_config_prints_the_resolved_config_and_exits():
    sys.path.insert(0, str(ROOT / "configs"))
    try:
        import synthetic
    finally:
        sys.path.pop(0)
    want = synthetic.get_config("tiny")
    want.train.num_steps = 7
    proc, _ = run_script(
        "train.py", TINY, "--config.train.num_steps=7", "--print_config", timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout) == json.loads(want.to_json_best_effort())
    # Training still needs --workdir: one line saying so.
    proc, _ = run_script("train.py", TINY, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith("error: --workdir is required"), lines


def test_the_parity_extra_asks_for_a_range_and_tensorboard_has_one():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    (torch,) = [r for r in extras["parity"] if r.startswith("torch")]
    assert "==" not in torch and ">=" in torch and "<" in torch.replace("<=", "<"), torch
    assert any(r.startswith("tensorboard") for r in extras["tensorboard"]), extras


def test_the_smoke_run_and_the_main_job_write_a_tensorboard_picture(tmp_path):
    sys.path.insert(0, str(ROOT / "configs"))
    try:
        import synthetic
    finally:
        sys.path.pop(0)
    from fmdepth_jax.train import experiment

    for variant in ("tiny", None):
        config = synthetic.get_config(variant)
        steps, every = config.train.num_steps, config.train.image_every
        assert 0 < every <= steps, (variant, every, steps)
        assert 2 * every > steps, (variant, every, steps)  # one picture: one compile, not more
        (tmp_path / "tensorboard").mkdir(exist_ok=True)
        lines = experiment.closing_lines(config, tmp_path)
        assert any(f"the depth picture of step {every} under Images" in line for line in lines)
        assert any("pip install -e '.[tensorboard]'" in line for line in lines), lines
        smoke = [line for line in lines if "smoke run" in line]
        assert bool(smoke) == (variant == "tiny"), lines


def test_closing_lines_say_what_a_smoke_run_shows(tmp_path):
    sys.path.insert(0, str(ROOT / "configs"))
    try:
        import synthetic
    finally:
        sys.path.pop(0)
    from fmdepth_jax.train import experiment

    lines = experiment.closing_lines(synthetic.get_config("tiny"), tmp_path)
    assert "installation" in lines[0] and "not the method" in lines[0], lines
    assert lines[1].endswith(
        "python train.py --config=configs/synthetic.py --workdir=runs/synthetic"
    )
    assert experiment.closing_lines(synthetic.get_config(None), tmp_path) == []


# ----------------------------------------------------------------------------------------------
# The compilation cache's switch
# ----------------------------------------------------------------------------------------------
SHOW_CACHE = (
    "from fmdepth_jax.runtime import compile_cache; folder = compile_cache.enable(); "
    "import jax; print(folder, jax.config.jax_compilation_cache_dir)"
)


def test_the_cache_is_on_by_default_and_set_values_win(tmp_path):
    def show(env):
        proc = subprocess.run(
            [sys.executable, "-c", SHOW_CACHE], capture_output=True, text=True, env=env
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stdout.split()

    env = fresh_cache_env(tmp_path / "mine")
    assert show(env) == [str(tmp_path / "mine" / "xla")] * 2
    assert (tmp_path / "mine" / "xla").is_dir()
    assert show({**env, "FMDEPTH_COMPILATION_CACHE": "0"}) == ["None", "None"]
    theirs = str(tmp_path / "theirs")
    assert show({**env, "JAX_COMPILATION_CACHE_DIR": theirs}) == [theirs, theirs]


# ----------------------------------------------------------------------------------------------
# Ctrl-C while XLA compiles
# ----------------------------------------------------------------------------------------------
def test_ctrl_c_during_a_compile_exits_within_2_s_and_leaves_the_folder_as_it_was(tmp_path):
    workdir = tmp_path / "run"
    workdir.mkdir()
    (workdir / "notes.txt").write_text("mine")
    # An empty cache: the networks' initialisation compiles for many seconds.
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), TINY, f"--workdir={workdir}", *SHORT],
        cwd=ROOT,
        env=fresh_cache_env(tmp_path / "cache"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # SIGINT at its default, as in a terminal (pytest-xdist's workers ignore it).
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    seen = []
    deadline = time.time() + 300
    while time.time() < deadline:
        line = proc.stdout.readline()
        seen.append(line)
        if not line or line.startswith("compiling "):
            break
    assert seen[-1].startswith("compiling "), seen
    time.sleep(1.0)  # inside XLA's compile, which holds the main thread
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    waited = time.monotonic() - sent
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    assert waited < 2.0, (waited, out, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: interrupted (Ctrl-C)"), err[-3000:]
    assert sorted(p.name for p in workdir.iterdir()) == ["notes.txt"]
    assert (workdir / "notes.txt").read_text() == "mine"


# ----------------------------------------------------------------------------------------------
# A trained run: compile lines, the cache across runs and scripts, evaluate without --config
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def first_runs(tmp_path_factory, probe):
    """Two 2-step tiny runs in fresh folders, one after the other in the suite's cache, and a
    re-run of the first once it is finished: ``{name: (process, probe records, workdir)}``."""
    root = tmp_path_factory.mktemp("first_hour")
    runs = {}
    for name, folder in (("first", "a"), ("second", "b"), ("rerun", "a")):
        workdir = root / folder
        proc, records = run_script(
            "train.py", TINY, f"--workdir={workdir}", *SHORT, probe_dir=probe
        )
        assert proc.returncode == 0, (name, proc.stderr[-3000:])
        runs[name] = (proc, records, workdir)
    return runs


@pytest.mark.slow
def test_compile_lines_come_before_the_first_step_and_the_eta_counts_steps(first_runs):
    proc, records, _ = first_runs["first"]
    lines = proc.stdout.splitlines()
    start = lines.index(
        next(line for line in lines if line.startswith("compiling the train step ..."))
    )
    end = next(
        i
        for i, line in enumerate(lines)
        if line.startswith(("compiled the train step in ", "loaded the train step from"))
    )
    first_step = next(i for i, line in enumerate(lines) if line.startswith("step 2/2 "))
    assert start < end < first_step, lines
    # One train step program: the one compiled ahead is the one the loop runs.
    assert [c[0] for c in records["compiles"]].count("jit(train_step)") == 1, records
    # Two steps of the tiny network take well under a second each; compiling took far longer.
    rate = float(lines[first_step].split(" steps/s")[0].rsplit(" ", 1)[1])
    assert rate > 0.5, lines[first_step]
    assert "Very slow compile" not in proc.stderr


@pytest.mark.slow
def test_a_second_run_and_a_finished_run_compile_nothing(first_runs):
    proc, records, _ = first_runs["second"]
    assert compiled(records) == [], records
    assert all(loaded(records, name) for name in LIBRARY_PROGRAMS), records
    assert "loaded the train step from the compilation cache" in proc.stdout, proc.stdout
    proc, records, workdir = first_runs["rerun"]
    assert "is already trained" in proc.stdout, proc.stdout
    assert "compiling" not in proc.stdout, proc.stdout
    names = [c[0] for c in records["compiles"]]
    assert not set(names) & set(LIBRARY_PROGRAMS), names
    assert sum(c[1] for c in records["compiles"]) < 1.0, records


@pytest.mark.slow
def test_the_run_writes_its_pictures_and_says_it_is_a_smoke_run(first_runs):
    proc, _, workdir = first_runs["first"]
    tags = tensorboard_images(workdir / "tensorboard")
    assert {"target", "disparity", "reconstruction"} <= set(tags), tags
    assert "This was a smoke run" in proc.stdout and "not the method" in proc.stdout
    assert "python train.py --config=configs/synthetic.py --workdir=runs/synthetic" in proc.stdout


@pytest.mark.slow
def test_evaluate_without_config_uses_the_runs_and_a_mismatch_names_it(first_runs, probe, tmp_path):
    _, _, trained = first_runs["first"]
    workdir = tmp_path / "run"
    shutil.copytree(trained, workdir)
    proc, _ = run_script("evaluate.py", f"--workdir={workdir}", "--baselines=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((workdir / "results.json").read_text())
    assert results["num_test_images"] == 8  # the tiny config's data.num_test, from config.json
    proc, records = run_script(
        "evaluate.py", f"--workdir={workdir}", "--baselines=False", probe_dir=probe
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert compiled(records) == [] and loaded(records, "jit(predict_depth)"), records
    # The main job's config does not fit the tiny run: the error names the run's config.json.
    proc, _ = run_script(
        "evaluate.py", f"--config={ROOT / 'configs' / 'synthetic.py'}", f"--workdir={workdir}"
    )
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr[-3000:]
    assert f"trained with the config in {workdir / 'config.json'}" in lines[0], lines[0]
    assert "model.depth_kwargs" in lines[0] and "omit --config" in lines[0], lines[0]


@pytest.mark.slow
def test_predict_and_export_reuse_their_programs_and_export_prints_its_stages(
    first_runs, probe, tmp_path
):
    _, _, trained = first_runs["first"]
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((64, 96, 3), 128, np.uint8))
    for attempt in range(2):
        proc, records = run_script(
            "predict.py",
            f"--checkpoint={trained}",
            image,
            f"--out={tmp_path / f'out{attempt}'}",
            probe_dir=probe,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert compiled(records) == [] and loaded(records, "jit(predict_depth)"), records
    out = tmp_path / "depth.jaxexport"
    for attempt in range(2):
        proc, records = run_script(
            "export.py", f"--checkpoint={trained}", f"--out={out}", probe_dir=probe
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert compiled(records) == [], records
    stages = [line for line in proc.stderr.splitlines() if line.startswith("export: ")]
    assert [s.split(" ")[1] for s in stages] == ["reading", "tracing", "running", "wrote"], stages


def test_a_loops_eta_leaves_out_the_compile_of_its_first_items(monkeypatch, capsys):
    from fmdepth_jax.runtime import logs

    clock = iter([100.0, 102.0, 104.0])  # the first 4 images waited 100 s for XLA, then 1 s each
    monkeypatch.setattr(logs.time, "time", lambda: next(clock))
    for done in (4, 6, 8):
        logs.print_progress("predicting", done, 8, 0.0, "images")
    reports = capsys.readouterr().err.split("\r")[1:]
    assert reports[0].endswith("100 s elapsed, ETA 100 s")  # nothing better known yet
    assert reports[1].endswith("102 s elapsed, ETA 2 s")
    assert reports[2] == "predicting: 8/8 images, 104 s elapsed, ETA 0 s\n"
