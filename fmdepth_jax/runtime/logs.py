"""Metric writers: a JSONL file of scalars and TensorBoard event files (scalars and images), and the
one-line progress report of long host-side loops (evaluation, refinement, odometry).

Only process 0 writes; on other processes every method is a no-op, so the training loop can call
them unconditionally.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time
from collections.abc import Mapping

import jax
import numpy as np

from fmdepth_jax.runtime import files


class MetricWriter:
    """Writes ``<workdir>/metrics.jsonl`` and TensorBoard events under ``<workdir>/tensorboard``.

    ``resume_step``: the step training continues from. Records of later steps (written after that
    checkpoint by a run that was then killed) are dropped first, so that the file holds one record
    per step and kind however often a run is resumed.
    """

    def __init__(
        self, workdir: str | pathlib.Path, *, tensorboard: bool = True, resume_step: int = 0
    ):
        self.active = jax.process_index() == 0
        self._tb = None
        self._jsonl = None
        if not self.active:
            return
        workdir = pathlib.Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        drop_records_after(workdir / "metrics.jsonl", resume_step)
        # Line-buffered append: a crash loses at most the line being written, a resume continues.
        self._jsonl = open(workdir / "metrics.jsonl", "a", buffering=1)
        if tensorboard:
            from tensorboardX import SummaryWriter  # imported lazily: optional at read time

            self._tb = SummaryWriter(str(workdir / "tensorboard"))

    def scalars(self, step: int, values: Mapping[str, float], prefix: str = "train") -> None:
        if not self.active:
            return
        record = {"step": int(step), **{f"{prefix}/{k}": float(v) for k, v in values.items()}}
        self._jsonl.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for key, value in values.items():
                self._tb.add_scalar(f"{prefix}/{key}", float(value), int(step))

    def images(self, step: int, images: Mapping[str, np.ndarray]) -> None:
        """``images``: name -> [H,W,3] float in [0,1] or uint8."""
        if not self.active or self._tb is None:
            return
        for name, image in images.items():
            image = np.asarray(image)
            if image.dtype != np.uint8:
                image = (np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
            self._tb.add_image(name, image, int(step), dataformats="HWC")

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()


def drop_records_after(path: pathlib.Path, step: int) -> int:
    """Rewrites a metrics.jsonl without its records of steps after ``step`` (and any line a crash
    cut short); returns how many were dropped. The rewrite is atomic (a new file renamed over)."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    # Bytes that are not UTF-8 (a disk error, an editor) spoil their line, not the file.
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        try:
            record = json.loads(line)
            keep = int(record["step"]) <= step
        except (ValueError, KeyError, TypeError):
            keep = False
        if keep:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        files.write_text(path, "".join(f"{line}\n" for line in kept))
    return dropped


# (what, start) -> (time, done) of a loop's first report: its first items include compiling.
_FIRST_REPORT: dict[tuple[str, float], tuple[float, int]] = {}


def print_progress(what: str, done: int, total: int, start: float, unit: str) -> None:
    """Rewrites one stderr line ``what: done/total unit, elapsed, ETA``; ends it when done == total.

    ``start`` is the ``time.time()`` at which the loop began. The ETA is measured from the loop's
    first report on, once there is a second: the first items wait for XLA to compile the loop's
    program, which the rest do not.
    """
    now = time.time()
    elapsed = now - start
    first_time, first_done = _FIRST_REPORT.setdefault((what, start), (now, done))
    if done > first_done:
        per_item = (now - first_time) / (done - first_done)
    else:
        per_item = elapsed / max(done, 1)
    eta = per_item * (total - done)
    if done >= total:
        _FIRST_REPORT.pop((what, start), None)
    print(
        f"\r{what}: {done}/{total} {unit}, {elapsed:.0f} s elapsed, ETA {eta:.0f} s",
        end="" if done < total else "\n",
        file=sys.stderr,
        flush=True,
    )
