"""bench/suite_time.py and its compile probe: the counts reach it from a subprocess, and the summary
adds them up as worked out by hand."""

from __future__ import annotations

import json
import subprocess
import sys

from suite_env import ROOT, load_script, subprocess_env

PROBE_DIR = ROOT / "tests" / "helpers" / "compile_probe"


def test_probe_counts_a_subprocess_without_importing_jax_early(tmp_path):
    """The program sets its device count after start-up, as several of ours do: the probe must not
    have imported jax before that (three devices come out), and its compilations are written."""
    program = (
        "import os\n"
        "os.environ['XLA_FLAGS'] = '--xla_force_host_platform_device_count=3'\n"
        "import jax, jax.numpy as jnp\n"
        "jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(4)).block_until_ready()\n"
        "print(jax.device_count())\n"
    )
    env = subprocess_env(
        FMDEPTH_COMPILE_REPORT=str(tmp_path),
        FMDEPTH_COMPILE_TEST="some::test",
        PYTHONPATH=str(PROBE_DIR),
    )
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(
        [sys.executable, "-c", program], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "3"
    records = [
        json.loads(line)
        for path in tmp_path.glob("child-*.jsonl")
        for line in path.read_text().splitlines()
    ]
    assert len(records) == 1 and records[0]["test"] == "some::test"
    assert records[0]["compiles"] >= 1 and records[0]["backend_seconds"] > 0
    # Its compilations by function: the jitted lambda under its own name, eager ones under theirs.
    [functions_file] = tmp_path.glob("functions-*.json")
    functions = json.loads(functions_file.read_text())["functions"]
    assert functions["<lambda>"]["compiles"] == 1 and functions["<lambda>"]["backend_seconds"] > 0


def test_summary_adds_test_and_child_records(tmp_path):
    (tmp_path / "worker-1.jsonl").write_text(
        json.dumps(
            {
                "test": "a::x",
                "seconds": 10.0,
                "backend_seconds": 4.0,
                "trace_seconds": 1.0,
                "compiles": 3,
                "cache_requests": 3,
                "cache_hits": 1,
            }
        )
        + "\n"
        + json.dumps({"test": "a::y", "seconds": 2.0})
        + "\n"
    )
    (tmp_path / "child-7.jsonl").write_text(
        json.dumps(
            {
                "test": "a::y",
                "backend_seconds": 1.5,
                "cache_load_seconds": 0.3,
                "lower_seconds": 0.5,
                "compiles": 2,
                "cache_requests": 2,
                "cache_hits": 0,
            }
        )
        + "\n"
    )
    summary = load_script("suite_time", ROOT / "bench" / "suite_time.py").summarise(tmp_path, top=2)
    assert summary["tests"] == 2 and summary["test_seconds"] == 12.0
    assert summary["backend_seconds"] == 5.5 and summary["compiles"] == 5
    assert summary["cache_load_seconds"] == 0.3  # the child's: counted with the rest
    # (4 + 1 + 1.5 + 0.5) s of compiling in 12 s of tests; 1 hit of 5 requests.
    assert summary["compile_share"] == round(7.0 / 12.0, 3) and summary["cache_hit_rate"] == 0.2
    assert summary["child_processes"] == 1
    assert [row["test"] for row in summary["slowest"]] == ["a::x", "a::y"]
    assert (
        summary["slowest"][1]["compile_seconds"] == 2.0 and summary["slowest"][1]["compiles"] == 2
    )
    assert summary["functions"] == []  # no per-function files in this folder


def test_function_totals_add_processes(tmp_path):
    (tmp_path / "functions-1.json").write_text(
        json.dumps(
            {
                "argv": ["-c"],
                "functions": {
                    "train_step": {
                        "backend_seconds": 20.0,
                        "trace_seconds": 8.0,
                        "lower_seconds": 2.0,
                        "compiles": 1,
                    },
                    "add": {"backend_seconds": 0.1, "compiles": 3},
                },
            }
        )
    )
    (tmp_path / "functions-2.json").write_text(
        json.dumps(
            {
                "argv": ["train.py"],
                "functions": {
                    "train_step": {
                        "backend_seconds": 1.5,
                        "trace_seconds": 7.0,
                        "lower_seconds": 2.5,
                        "compiles": 1,
                    }
                },
            }
        )
    )
    rows = load_script("suite_time", ROOT / "bench" / "suite_time.py").function_totals(
        tmp_path, top=1
    )
    # 20 + 8 + 2 + 1.5 + 7 + 2.5 = 41 s over two processes; "add" is cut by top=1.
    assert rows == [
        {
            "function": "train_step",
            "seconds": 41.0,
            "backend_seconds": 21.5,
            "trace_seconds": 15.0,
            "lower_seconds": 4.5,
            "compiles": 2,
            "processes": 2,
        }
    ]
