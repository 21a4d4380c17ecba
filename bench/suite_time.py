"""Where the test suite's time goes: runs pytest and says how much of each test is XLA compiling.

    python bench/suite_time.py [--top 10] [--keep DIR] [-- PYTEST_ARGS...]
    python bench/suite_time.py --report DIR      # summarise a kept folder again

Runs ``python -m pytest -q PYTEST_ARGS`` (the suite as the README runs it, when none are given) with
``FMDEPTH_COMPILE_REPORT`` set: every test process, and every Python process a test starts, counts its
compilations (``tests/helpers/compile_probe``). Then prints the slowest tests with their compile
seconds, the suite's totals and one JSON line:

- ``wall_seconds``, ``cpu_seconds`` (user + system of pytest and all its children), ``pytest_rc``;
- ``test_seconds``: setup + call + teardown summed over tests (both workers' time, with xdist);
- ``backend_seconds``: jax's backend-compile time (fresh XLA compiles and persistent-cache loads),
  ``cache_load_seconds`` the loads alone, ``trace_seconds`` + ``lower_seconds`` the Python side;
  ``compile_share`` = (backend + trace + lower) / test seconds;
- ``compiles``, ``cache_requests``, ``cache_hits`` and the hit rate (a hit is a program another test
  or process compiled before and wrote to the persistent cache);
- ``slowest``: the ``--top`` tests by seconds, each with its compile seconds (in the test process and
  in the processes it started) and compile count;
- ``functions``: the ``--top`` jitted functions by compile seconds over every process (eager
  operations go by their primitive's name), each with how often it was compiled or loaded from the
  persistent cache and in how many processes: a program compiled in many processes, or under many
  shapes, shows up here. A jitted function's trace seconds include those of the jitted functions it
  calls (jax times each nested trace too), so the trace column can count a second twice.

The persistent cache is the suite's own (``$TMPDIR/fmdepth_jax_test_jit_cache`` unless
``JAX_COMPILATION_CACHE_DIR`` is set): point ``TMPDIR`` at an empty folder to measure a cold run.
A process killed without running its exit handlers (SIGKILL, ``os._exit``) reports nothing.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPILE_KEYS = ("backend_seconds", "trace_seconds", "lower_seconds")
COUNT_KEYS = ("compiles", "cache_requests", "cache_hits")
# Everything a process reports, summed over the test processes and the processes tests start.
SUMMED_KEYS = COMPILE_KEYS + ("cache_load_seconds",) + COUNT_KEYS


def read_records(folder: Path) -> tuple[list[dict], list[dict]]:
    """(per-test lines of the pytest processes, exit totals of the processes tests started)."""
    tests, children = [], []
    for path in sorted(folder.glob("*.jsonl")):
        target = tests if path.name.startswith("worker-") else children
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.strip():
                target.append(json.loads(line))
    return tests, children


def function_totals(folder: Path, top: int) -> list[dict]:
    """The ``top`` function names by backend + trace + lower seconds over every process's
    ``functions-PID.json``, with their compile counts (a persistent-cache load counts as one: jax
    names no function in its cache-hit events) and the processes they ran in."""
    totals: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for path in sorted(folder.glob("functions-*.json")):
        for name, counts in json.loads(path.read_text(encoding="utf-8"))["functions"].items():
            totals[name].update(counts)
            totals[name]["processes"] += 1
    seconds = lambda c: sum(c[k] for k in COMPILE_KEYS)
    ranked = sorted(totals.items(), key=lambda kv: -seconds(kv[1]))[:top]
    return [
        {
            "function": name,
            "seconds": round(seconds(c), 1),
            **{k: round(c[k], 1) for k in COMPILE_KEYS},
            "compiles": int(c["compiles"]),
            "processes": int(c["processes"]),
        }
        for name, c in ranked
    ]


def summarise(folder: Path, top: int) -> dict:
    """The figures of the module docstring from a report folder."""
    tests, children = read_records(folder)
    if not tests:
        raise SystemExit(
            f"no test records in {folder}: was the suite run with FMDEPTH_COMPILE_REPORT set?"
        )
    per_test: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for record in tests:
        per_test[record["test"]].update({k: v for k, v in record.items() if k != "test"})
    for record in children:
        counter = per_test[record.get("test") or "(outside any test)"]
        counter.update({f"child_{k}": v for k, v in record.items() if k in SUMMED_KEYS})
        counter["child_processes"] += 1

    def compile_seconds(c):
        return sum(c[k] + c[f"child_{k}"] for k in COMPILE_KEYS)

    totals = collections.Counter()
    for c in per_test.values():
        totals.update(c)
    merged = {k: totals[k] + totals[f"child_{k}"] for k in SUMMED_KEYS}
    slowest = sorted(per_test.items(), key=lambda kv: -kv[1]["seconds"])[:top]
    return {
        "tests": len([t for t in per_test if not t.startswith("(")]),
        "test_seconds": round(totals["seconds"], 1),
        **{k: round(v, 1) if k.endswith("seconds") else int(v) for k, v in merged.items()},
        "compile_share": round(
            sum(merged[k] for k in COMPILE_KEYS) / max(totals["seconds"], 1e-9), 3
        ),
        "cache_hit_rate": round(merged["cache_hits"] / max(merged["cache_requests"], 1), 3),
        "child_processes": int(totals["child_processes"]),
        "slowest": [
            {
                "test": name,
                "seconds": round(c["seconds"], 1),
                "compile_seconds": round(compile_seconds(c), 1),
                "compiles": int(c["compiles"] + c["child_compiles"]),
                "cache_hits": int(c["cache_hits"] + c["child_cache_hits"]),
            }
            for name, c in slowest
        ],
        "functions": function_totals(folder, top),
    }


def print_table(summary: dict) -> None:
    print(f"\n{'seconds':>8} {'compile s':>9} {'compiles':>8} {'hits':>5}  test")
    for row in summary["slowest"]:
        print(
            f"{row['seconds']:8.1f} {row['compile_seconds']:9.1f} {row['compiles']:8d} {row['cache_hits']:5d}  {row['test']}"
        )
    if summary["functions"]:
        print(
            f"\n{'seconds':>8} {'backend':>8} {'trace':>7} {'lower':>7} {'compiles':>8} {'procs':>5}  function"
        )
        for row in summary["functions"]:
            print(
                f"{row['seconds']:8.1f} {row['backend_seconds']:8.1f} {row['trace_seconds']:7.1f} "
                f"{row['lower_seconds']:7.1f} {row['compiles']:8d} {row['processes']:5d}  {row['function']}"
            )
    compile_total = sum(summary[k] for k in COMPILE_KEYS)
    print(
        f"\n{summary['tests']} tests, {summary['test_seconds']:.0f} s of test time; compiling {compile_total:.0f} s "
        f"({summary['compile_share']:.0%}: backend {summary['backend_seconds']:.0f} s of which cache loads "
        f"{summary['cache_load_seconds']:.0f} s, tracing {summary['trace_seconds']:.0f} s, lowering "
        f"{summary['lower_seconds']:.0f} s); {summary['compiles']} compilations, persistent-cache hits "
        f"{summary['cache_hits']} of {summary['cache_requests']} ({summary['cache_hit_rate']:.0%})",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--top", type=int, default=10)
    parser.add_argument(
        "--keep", type=Path, default=None, help="write the per-process records here and keep them"
    )
    parser.add_argument("--report", type=Path, default=None, help="only summarise this kept folder")
    parser.add_argument("pytest_args", nargs="*")
    args = parser.parse_args()
    if args.report is not None:
        summary = summarise(args.report, args.top)
        print_table(summary)
        print(json.dumps({"bench": "suite_time", **summary}))
        return 0
    folder = args.keep or Path(tempfile.mkdtemp(prefix="fmdepth_suite_time_"))
    if folder.exists() and any(folder.glob("*.jsonl")):
        raise SystemExit(f"{folder} already holds records: give --keep an empty or new folder")
    env = {**os.environ, "FMDEPTH_COMPILE_REPORT": str(folder)}
    command = [sys.executable, "-m", "pytest", "-q", *args.pytest_args]
    print("running:", " ".join(command), f"(records in {folder})", flush=True)
    start = time.monotonic()
    rc = subprocess.call(command, cwd=ROOT, env=env)
    wall = time.monotonic() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = summarise(folder, args.top)
    print_table(summary)
    print(
        json.dumps(
            {
                "bench": "suite_time",
                "pytest_args": args.pytest_args,
                "pytest_rc": rc,
                "wall_seconds": round(wall, 1),
                "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 1),
                **summary,
            }
        )
    )
    return rc


if __name__ == "__main__":
    sys.exit(main())
