"""Where a train step's time goes (the paper configuration, or any config), by kind of operation; prints one JSON line.

Traces one step of the paper configuration (``bench/train_step.py``'s: ResNet-50 DepthNet and frozen
FeatureNet, ResNet-18 PoseNet, MS, batch 2, 192x640; or of ``--config``'s) with ``jax.profiler`` after a warm-up, and
sums the duration of every XLA:CPU thunk (one event per executed HLO instruction of the compiled
step, on the thread that runs them) by the instruction it ran, read from the compiled HLO text:

  conv_forward / conv_input_grad / conv_kernel_grad   convolutions (alone or fused), by role
  matmul                                              dot products (the 1x1 convolutions of
                                                      ``models.ops.conv`` are [N*H*W, C] products)
                                                      (these four: FLOPs by role, time together)
  sampling                                            gathers and scatters (the bilinear sampler)
  reduce_window, reduce, copy_transpose, elementwise  the rest, by the op a fusion is built around

XLA:CPU runs convolutions and large dot products asynchronously on its Eigen thread pool: their
thunk events only cover the launch (a conv of 4.5 GFLOP shows 0.2-0.4 ms), so their time is the
step's wall time in which no synchronous thunk runs (the trace's span minus the others' time).
Wall time is attributed exactly once: an instant in which several thunks run is split evenly among
them (``overlap_of_synchronous_thunks`` says how much they overlapped).

For each kind: seconds, share of the step, GFLOP (counted from the HLO shapes: 2 x output elements
x the products each one sums; XLA's own count adds the elementwise FLOPs) and the GFLOP/s that
achieves. ``lost_seconds`` splits the step's distance from running every convolution and product
FLOP at the float32 matmul's rate (measured in this process) into the time of operations without
such FLOPs and the time the FLOP-carrying ones spend above that rate.

    python bench/profile_train_step.py [--height 192 --width 640 --batch 2 --top 12]
    python bench/profile_train_step.py --config configs/synthetic.py   # the main job's step
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import math
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmdepth_jax.runtime import hugepages  # noqa: E402

if __name__ == "__main__":  # as train.py runs
    hugepages.reexec_with_huge_pages()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from fmdepth_jax import config_base  # noqa: E402
from fmdepth_jax.runtime import parallel
from fmdepth_jax.train import training

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_step as train_step_bench  # noqa: E402

# %name = f32[2,3]{1,0} opcode(operands), attributes   (tuples and token types are not needed here)
_INSTRUCTION = re.compile(
    r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(\(.*?\)|\w+\[[^\]]*\](?:\{[^}]*\})?)\s+([\w\-]+)\((.*?)\)(.*)$"
)
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+)\s")
_SHAPE = re.compile(r"\w+\[([^\]]*)\]")
# XLA:CPU runs these asynchronously on the Eigen pool (module docstring).
ASYNC_KINDS = ("conv_forward", "conv_input_grad", "conv_kernel_grad", "matmul")
MATMUL_CLASS = "convolutions and products (the gaps between synchronous thunks)"


def _dims(shape_text: str) -> list[int]:
    match = _SHAPE.match(shape_text)
    if not match or not match.group(1):
        return []
    return [int(d) for d in match.group(1).split(",")]


def parse_hlo(text: str) -> tuple[dict, dict, str]:
    """({instruction: (computation, opcode, shape, operand names, attributes)}, {computation:
    [instructions]}, the entry computation's name) of an HLO module's text."""
    instructions, computations, entry, current = {}, collections.defaultdict(list), None, None
    for line in text.splitlines():
        if not line.startswith(" ") and "{" in line and ("%" in line):
            head = _COMPUTATION.match(line)
            if head:
                current = head.group(1)
                if line.startswith("ENTRY"):
                    entry = current
            continue
        match = _INSTRUCTION.match(line)
        if match and current:
            name, shape, opcode, operands, attributes = match.groups()
            names = re.findall(r"%([\w.\-]+)", operands)
            instructions[name] = (current, opcode, shape, names, attributes)
            computations[current].append(name)
    return instructions, computations, entry


def _flops(name: str, instructions: dict) -> float:
    """FLOPs of one convolution or dot (2 x output elements x the products each one sums)."""
    _, opcode, shape, operands, attributes = instructions[name]
    out = math.prod(_dims(shape)) if _dims(shape) else 1
    if opcode == "convolution":
        labels = re.search(r"dim_labels=(\w+)_(\w+)->(\w+)", attributes)
        rhs = _dims(instructions[operands[1]][2])
        summed = math.prod(size for size, label in zip(rhs, labels.group(2)) if label != "o")
        return 2.0 * out * summed
    if opcode == "dot":
        lhs = _dims(instructions[operands[0]][2])
        contracting = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", attributes)
        summed = (
            math.prod(lhs[int(d)] for d in contracting.group(1).split(",") if d)
            if contracting
            else 1
        )
        return 2.0 * out * summed
    return 0.0


def _called(attributes: str) -> list[str]:
    return re.findall(r"(?:calls|to_apply)=%([\w.\-]+)", attributes)


def classify(name: str, instructions: dict, computations: dict) -> tuple[str, float]:
    """(kind, FLOPs) of an entry instruction, looking inside the fusion it calls."""
    _, opcode, shape, _, attributes = instructions[name]
    body = [name]
    for called in _called(attributes):
        body.extend(computations.get(called, []))
    opcodes = {instructions[i][1] for i in body}
    flops = sum(
        _flops(i, instructions) for i in body if instructions[i][1] in ("convolution", "dot")
    )
    if "convolution" in opcodes:
        conv = next(i for i in body if instructions[i][1] == "convolution")
        meta = instructions[conv][4]
        if "transpose(jvp" not in meta:
            return "conv_forward", flops
        out = _dims(instructions[conv][2])
        # A kernel gradient's output is the kernel: small spatial window first (HWIO).
        return (
            "conv_kernel_grad"
            if len(out) == 4 and out[0] <= 7 and out[1] <= 7
            else "conv_input_grad"
        ), flops
    if "dot" in opcodes:
        return "matmul", flops
    if opcodes & {"gather", "scatter"}:
        return "sampling", flops
    if "reduce-window" in opcodes or "select-and-scatter" in opcodes:
        return "reduce_window", flops
    if "reduce" in opcodes:
        return "reduce", flops
    if opcodes <= {
        "copy",
        "transpose",
        "bitcast",
        "parameter",
        "reshape",
        "slice",
        "concatenate",
        "pad",
        "broadcast",
        "dynamic-slice",
        "dynamic-update-slice",
        "tuple",
        "get-tuple-element",
    }:
        return "copy_transpose", flops
    return "elementwise", flops


def source_op(name: str, instructions: dict, computations: dict) -> str:
    """The JAX op name (``metadata={op_name=...}``) of an instruction or of the first op of its fusion
    that carries one: where in the model it comes from."""
    body = [name]
    for called in _called(instructions[name][4]):
        body.extend(computations.get(called, []))
    for i in reversed(body):  # the fusion's root is listed last
        found = re.search(r'op_name="([^"]+)"', instructions[i][4])
        if found:
            return found.group(1)[-120:]
    return ""


def thunk_events(trace_dir: str, names: set[str]) -> list[dict]:
    """The trace's complete events of the instructions in ``names``, on any thread (XLA:CPU runs
    independent thunks concurrently on its thread pool)."""
    path = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)[0]
    with gzip.open(path) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    return [e for e in events if e.get("ph") == "X" and e.get("name") in names]


def wall_shares(events: list[dict]) -> list[float]:
    """Each event's share of wall time: every instant is split evenly among the events running then
    (so the shares sum to the time at least one runs, however many overlap)."""
    points = sorted({e["ts"] for e in events} | {e["ts"] + e.get("dur", 0.0) for e in events})
    index = {t: i for i, t in enumerate(points)}
    # Number of events active in each elementary interval, by a difference array.
    active = np.zeros(len(points), np.int64)
    for e in events:
        active[index[e["ts"]]] += 1
        active[index[e["ts"] + e.get("dur", 0.0)]] -= 1
    active = np.cumsum(active)[:-1]
    widths = np.diff(np.asarray(points, np.float64))
    per_interval = np.where(active > 0, widths / np.maximum(active, 1), 0.0)
    prefix = np.concatenate([[0.0], np.cumsum(per_interval)])
    return [
        float(prefix[index[e["ts"] + e.get("dur", 0.0)]] - prefix[index[e["ts"]]]) / 1e6
        for e in events
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config",
        default=None,
        help="config file[:variant] to profile instead of the paper configuration, "
        "e.g. configs/synthetic.py (the main job); its sizes unless overridden",
    )
    parser.add_argument("--height", type=int, default=None, help="default 192, or the config's")
    parser.add_argument("--width", type=int, default=None, help="default 640, or the config's")
    parser.add_argument("--batch", type=int, default=None, help="default 2, or the config's")
    parser.add_argument("--top", type=int, default=12, help="the slowest instructions to list")
    args = parser.parse_args()

    config = (
        config_base.load_config(args.config) if args.config else train_step_bench.paper_config()
    )
    if args.height is not None:
        config.data.height = config.data.pose_height = args.height
    if args.width is not None:
        config.data.width = config.data.pose_width = args.width
    if args.batch is not None:
        config.train.batch_size = args.batch
    nets, tx, schedule, mesh, fresh_state, host_batch = train_step_bench.setup(config)
    state, batch = fresh_state(), parallel.to_global(host_batch(config.train.batch_size), mesh)
    step = training.jit_train_step(training.make_train_step(nets, tx, schedule), mesh)
    compiled = step.lower(state, batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    xla_flops = float(cost["flops"])
    instructions, computations, entry = parse_hlo(compiled.as_text())

    times = []
    for _ in range(3):  # warm-up (allocation, first-touch page faults), then two timed steps
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            t = time.perf_counter()
            state, metrics = compiled(state, batch)
            jax.block_until_ready(metrics)
            traced_s = time.perf_counter() - t
        entry_names = set(computations[entry])
        events = thunk_events(trace_dir, entry_names)
    peak = train_step_bench.matmul_flops_per_second()

    # Thread-seconds (an event's duration) and wall seconds (its share of the instants it ran in).
    by_kind = collections.defaultdict(
        lambda: {"seconds": 0.0, "thread_seconds": 0.0, "flops": 0.0, "count": 0}
    )
    by_instruction = collections.Counter()
    counted_flops, seen = 0.0, set()
    for e, wall in zip(events, wall_shares(events)):
        name = e["name"]
        kind, flops = classify(name, instructions, computations)
        entry_kind = by_kind[kind]
        entry_kind["seconds"] += wall
        entry_kind["thread_seconds"] += e.get("dur", 0.0) / 1e6
        entry_kind["count"] += 1
        if name not in seen:  # an instruction's FLOPs once, however many events it has
            entry_kind["flops"] += flops
            counted_flops += flops
            seen.add(name)
        by_instruction[(name, kind)] += wall
    span_s = (max(e["ts"] + e.get("dur", 0.0) for e in events) - min(e["ts"] for e in events)) / 1e6
    # XLA:CPU's convolution and (large) dot thunks return once they have queued the work on the
    # Eigen pool: their events are the launch, and the work runs while the executor waits. So the
    # step's wall time in which no synchronous thunk runs is theirs.
    launch_s = sum(by_kind[k]["seconds"] for k in ASYNC_KINDS if k in by_kind)
    sync_s = sum(v["seconds"] for k, v in by_kind.items() if k not in ASYNC_KINDS)
    async_s = span_s - sync_s
    roles = {k: round(by_kind[k]["flops"] / 1e9, 1) for k in ASYNC_KINDS if k in by_kind}
    async_flops = sum(by_kind.pop(k)["flops"] for k in ASYNC_KINDS if k in by_kind)
    by_kind[MATMUL_CLASS] = {
        "seconds": async_s,
        "thread_seconds": async_s,
        "flops": async_flops,
        "count": 0,
    }
    busy_s = span_s
    flop_s = async_s
    ideal_s = counted_flops / peak
    result = {
        "bench": "profile_train_step",
        "device": jax.devices()[0].device_kind,
        "config": {
            "file": args.config or "the paper configuration",
            "height": config.data.height,
            "width": config.data.width,
            "batch": config.train.batch_size,
            "frames": list(config.data.frame_ids),
            "feature_mode": config.train.feature_mode,
            "depth_layers": config.model.depth_layers,
            "feature_layers": config.model.feature_layers,
            "pose_layers": config.model.pose_layers,
        },
        "step_seconds_untraced": [round(t, 3) for t in times[1:]],
        "step_seconds_traced": round(traced_s, 3),
        "matmul_gflops": round(peak / 1e9, 1),
        "fraction_of_matmul_untraced": round(xla_flops / float(np.median(times[1:])) / peak, 3),
        "trace_span_seconds": round(span_s, 3),
        "launch_seconds_of_convolutions_and_products": round(launch_s, 4),
        "gflop_by_role": roles,
        # XLA's count includes every elementwise FLOP; the matmul-class work is the convolutions'
        # and products' alone.
        "conv_and_dot_gflop_vs_xla_gflop": [
            round(counted_flops / 1e9, 1),
            round(xla_flops / 1e9, 1),
        ],
        "fraction_of_matmul_conv_and_dot_only": round(
            counted_flops / float(np.median(times[1:])) / peak, 3
        ),
        "overlap_of_synchronous_thunks": round(
            sum(v["thread_seconds"] for k, v in by_kind.items() if k != MATMUL_CLASS)
            / max(sync_s, 1e-9),
            3,
        ),
        "kinds": {
            k: {
                "seconds": round(v["seconds"], 3),
                "share": round(v["seconds"] / busy_s, 3),
                "thread_seconds": round(v["thread_seconds"], 3),
                "count": v["count"],
                "gflop": round(v["flops"] / 1e9, 1),
                "gflops": round(v["flops"] / v["seconds"] / 1e9, 1)
                if v["flops"] and v["seconds"]
                else None,
            }
            for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1]["seconds"])
        },
        "lost_seconds": {
            "ideal_at_matmul_rate": round(ideal_s, 3),
            "operations_without_flops": round(busy_s - flop_s, 3),
            "flop_operations_above_matmul_rate": round(flop_s - ideal_s, 3),
        },
        "slowest": [
            {
                "instruction": n,
                "kind": k,
                "seconds": round(s, 4),
                "op": source_op(n, instructions, computations),
            }
            for (n, k), s in by_instruction.most_common(args.top)
            if k not in ASYNC_KINDS
        ],
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
