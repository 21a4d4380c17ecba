"""Our train step against the authors' PyTorch one, on one machine in one run; prints one JSON line.

    python bench/peer_train_step.py [--model fm|baseline] [--height 192 --width 640 --batch 2]
                                    [--rounds 2 --steps 3]

``--model fm`` (default): the paper's MS iteration: their ``mono_fm`` (ResNet-50 DepthNet, ResNet-50
extractor with frozen weights, ResNet-18 PoseNet on 192x640 pairs, 4 scales, frames [0, -1, 1, 's'])
against ours with the same networks and frozen FeatureNet (``bench/train_step.py``'s default).
``--model baseline``: their ``mono_baseline`` (ResNet-18 DepthNet with their CRP decoder, M, no
feature-metric term) against ours set up the same way; the pair shows what the feature-metric term
costs in each implementation.

Each side runs in its own process, alternated (ours, theirs, ours, ... for ``--rounds`` rounds, ours
once more at the end), so a drift of the machine's speed hits both alike. A process times
``--steps`` iterations after one warm-up: Adam (lr 1e-4), global-norm clip 35, random inputs. Their
side uses torch on all cores and counts its FLOPs with ``torch.utils.flop_counter`` (forward and
backward of one iteration); ours reads XLA's cost analysis. Each side measures the float32 matmul
rate of its own framework in the same process, so the JSON line gives both FLOP counts, both
fractions of the matmul, both medians (over every timed step of every round), their ratio, and
each side's peak resident memory (``ru_maxrss`` of its own process, the largest over the rounds).

Needs torch and the authors' code at ``../shared/reference/featdepth`` (FMDEPTH_REFERENCE: its
parent folder).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import time
import types

ROOT = pathlib.Path(__file__).resolve().parents[1]
REFERENCE = pathlib.Path(os.environ.get("FMDEPTH_REFERENCE", ROOT.parent / "shared" / "reference"))


def _import_reference():
    """The authors' model modules, with ``.cuda()`` a no-op on a CPU machine."""
    import importlib

    import torch

    torch.Tensor.cuda = lambda self, *a, **k: self
    folder = REFERENCE / "featdepth"
    if not (folder / "mono" / "model").is_dir():
        sys.exit(
            f"error: the authors' code is not at {folder}; set FMDEPTH_REFERENCE to the folder holding featdepth/"
        )
    sys.path.insert(0, str(folder))
    # importlib: mono/model/__init__.py rebinds the package names mono_fm, ... to the classes
    return (
        importlib.import_module("mono.model.mono_fm.net"),
        importlib.import_module("mono.model.mono_baseline.net"),
    )


def torch_matmul_flops_per_second(n: int = 2048, repeats: int = 5) -> float:
    import torch

    a = torch.ones(n, n)
    a @ a
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a @ a
        times.append(time.perf_counter() - t)
    return 2 * n**3 / sorted(times)[len(times) // 2]


def theirs(args) -> dict:
    """Times the authors' training iteration (one process)."""
    import torch

    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    fm_net, baseline_net = _import_reference()
    fm = args.model == "fm"
    frame_ids = [0, -1, 1, "s"] if fm else [0, -1, 1]
    opts = types.SimpleNamespace(
        depth_num_layers=50 if fm else 18,
        pose_num_layers=18,
        depth_pretrained_path=None,
        pose_pretrained_path=None,
        extractor_pretrained_path=None,
        imgs_per_gpu=args.batch,
        height=args.height,
        width=args.width,
        frame_ids=frame_ids,
        scales=[0, 1, 2, 3],
        min_depth=0.1,
        max_depth=100.0,
        automask=not fm,
        disp_norm=not fm,
        perception_weight=1e-3,
        smoothness_weight=1e-3,
        disparity_smoothness=1e-3,
    )
    model = fm_net.mono_fm(opts) if fm else baseline_net.Baseline(opts)
    if fm:  # frozen weights, as with their extractor_pretrained_path (its BatchNorm trains: theirs)
        for p in model.extractor.parameters():
            p.requires_grad_(False)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=1e-4, weight_decay=0)
    g = torch.Generator().manual_seed(0)
    inputs = {}
    for f in frame_ids:
        inputs[("color", f, 0)] = torch.rand(args.batch, 3, args.height, args.width, generator=g)
        inputs[("color_aug", f, 0)] = inputs[("color", f, 0)]
    K = torch.tensor(
        [
            [0.58 * args.width, 0, 0.5 * args.width, 0],
            [0, 1.92 * args.height, 0.5 * args.height, 0],
            [0, 0, 1, 0],
            [0, 0, 0, 1],
        ]
    ).repeat(args.batch, 1, 1)
    inputs["K"], inputs["inv_K"] = K, torch.linalg.pinv(K)
    stereo = torch.eye(4).repeat(args.batch, 1, 1)
    stereo[:, 0, 3] = -0.015
    inputs["stereo_T"] = stereo

    def iteration():
        _, losses = model(inputs)
        loss = sum(losses.values())
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 35.0)
        optimizer.step()
        return float(loss.detach())

    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:  # also the warm-up
        iteration()
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        loss = iteration()
        times.append(time.perf_counter() - t)
    return {
        "step_seconds_all": times,
        "gflop_per_step": counter.get_total_flops() / 1e9,
        "matmul_gflops": torch_matmul_flops_per_second() / 1e9,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "loss": loss,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def ours_command(args) -> list[str]:
    cmd = [
        sys.executable,
        str(ROOT / "bench" / "train_step.py"),
        "--height",
        str(args.height),
        "--width",
        str(args.width),
        "--batch",
        str(args.batch),
        "--steps",
        str(args.steps),
    ]
    if args.model == "baseline":  # their mono_baseline: ResNet-18, their (CRP) decoder, M, no L_fm
        cmd += ["--depth_layers", "18", "--frames", "m", "--no_feature_metric"]
    return cmd


def run_json(cmd: list[str], what: str) -> dict:
    print(f"[peer_train_step] {what}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"error: {what} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="fm", choices=["fm", "baseline"])
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument(
        "--rounds", type=int, default=2, help="their processes; ours runs rounds + 1 times"
    )
    parser.add_argument("--steps", type=int, default=3, help="timed iterations per process")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(theirs(args)))
        return

    started = time.perf_counter()
    ours_runs, their_runs = [], []
    worker = [
        sys.executable,
        __file__,
        "--worker",
        "--model",
        args.model,
        "--height",
        str(args.height),
        "--width",
        str(args.width),
        "--batch",
        str(args.batch),
        "--steps",
        str(args.steps),
    ]
    for r in range(args.rounds):
        ours_runs.append(run_json(ours_command(args), f"ours, round {r + 1}"))
        their_runs.append(run_json(worker, f"theirs, round {r + 1}"))
    ours_runs.append(run_json(ours_command(args), f"ours, round {args.rounds + 1}"))

    import numpy as np

    ours_times = [t for run in ours_runs for t in run["step_seconds_all"]]
    their_times = [t for run in their_runs for t in run["step_seconds_all"]]
    ours_s, theirs_s = float(np.median(ours_times)), float(np.median(their_times))
    ours_gflop = ours_runs[0]["gflop_per_step"]
    theirs_gflop = their_runs[0]["gflop_per_step"]
    ours_matmul = float(np.median([r["matmul_gflops"] for r in ours_runs]))
    theirs_matmul = float(np.median([r["matmul_gflops"] for r in their_runs]))
    print(
        json.dumps(
            {
                "bench": "peer_train_step",
                "model": args.model,
                "config": {
                    "height": args.height,
                    "width": args.width,
                    "batch": args.batch,
                    "mode": "MS" if args.model == "fm" else "M",
                    "rounds": args.rounds,
                    "steps": args.steps,
                },
                "cpu_count": os.cpu_count(),
                "torch": their_runs[0]["torch"],
                "torch_threads": their_runs[0]["threads"],
                "ours_step_seconds": round(ours_s, 3),
                "theirs_step_seconds": round(theirs_s, 3),
                "theirs_over_ours": round(theirs_s / ours_s, 2),
                "ours_step_seconds_all": [round(t, 3) for t in ours_times],
                "theirs_step_seconds_all": [round(t, 3) for t in their_times],
                "ours_gflop_per_step": ours_gflop,
                "theirs_gflop_per_step": round(theirs_gflop, 1),
                "ours_matmul_gflops": round(ours_matmul, 1),
                "theirs_matmul_gflops": round(theirs_matmul, 1),
                "ours_fraction_of_matmul": round(ours_gflop / ours_s / ours_matmul, 3),
                "theirs_fraction_of_matmul": round(theirs_gflop / theirs_s / theirs_matmul, 3),
                "ours_compile_seconds": [r["compile_seconds"] for r in ours_runs],
                # Each process's own peak resident memory (its max over the rounds), in MB.
                "ours_peak_rss_mb": max(r["peak_rss_mb"] for r in ours_runs),
                "theirs_peak_rss_mb": max(r["peak_rss_mb"] for r in their_runs),
                "wall_seconds": round(time.perf_counter() - started, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
