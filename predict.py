"""Predict depth for images, folders of images or videos with a trained model.

    python predict.py --checkpoint=runs/synthetic photo.png more/ drive.mp4 --out=predictions
    python predict.py --checkpoint=runs/ms/checkpoints --config=configs/featdepth_kitti.py:ms frames/ --out=out

--checkpoint is a run folder (its latest checkpoint), its checkpoints/ folder, or one step folder
(checkpoints/<step>). The model config is read from the run folder's config.json unless --config
is given. Every input is resized to the config's resolution; for each image / video frame NAME the
output folder receives NAME.npy (float32 depth [H,W]) and NAME_disp.png (colour-mapped disparity),
plus predictions.json saying what the numbers mean: metres (predicted depth x the stereo scale,
36 by default) for a stereo-trained (MS) model, relative depth of unknown scale otherwise.
Folders are searched recursively for .png/.jpg/.jpeg; video frames are named VIDEO_000000, ...
"""

from __future__ import annotations

import json
import pathlib
import sys
import time
from collections.abc import Iterator, Sequence

import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


# ----------------------------------------------------------------------------------------------
# Checkpoint and config
# ----------------------------------------------------------------------------------------------
def resolve_checkpoint(path: str | pathlib.Path) -> tuple[pathlib.Path, int | None, pathlib.Path]:
    """(checkpoint folder, step or None for the latest, run folder) of a --checkpoint argument."""
    p = pathlib.Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"--checkpoint={path}: no such folder; pass a run folder (the --workdir of "
                                f"train.py), its checkpoints/ folder or a checkpoints/<step> folder.")
    if (p / "checkpoints").is_dir():
        return p / "checkpoints", None, p
    if p.name.isdigit() and p.parent.name == "checkpoints":
        return p.parent, int(p.name), p.parent.parent
    return p, None, p.parent


def _tuples(value):
    """JSON lists back to tuples (ConfigDict.to_json_best_effort writes tuples as lists)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def config_from_json(path: str | pathlib.Path):
    """The run config saved by training (``<workdir>/config.json``) as a ConfigDict."""
    import ml_collections

    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read the run config {path} ({error}); pass --config=configs/<file>.py"
                         f"[:variant] instead.") from error
    return ml_collections.ConfigDict(_tuples(data))


def find_run_config(run_dir: pathlib.Path, checkpoint_dir: pathlib.Path) -> pathlib.Path:
    for candidate in (run_dir / "config.json", checkpoint_dir / "config.json"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"no config.json in {run_dir} (written by train.py into its --workdir); pass "
                            f"the model's config with --config=configs/<file>.py[:variant].")


def load_model(checkpoint: str | pathlib.Path, config=None):
    """(config, nets, params, batch_stats, step) of a trained model."""
    from fmdepth_jax import checkpointing, training

    ckpt_dir, step, run_dir = resolve_checkpoint(checkpoint)
    if config is None:
        config = config_from_json(find_run_config(run_dir, ckpt_dir))
    ckpt = checkpointing.Checkpointer(ckpt_dir, async_save=False)
    try:
        step = ckpt.latest_step() if step is None else step
        raw = ckpt.restore_raw(step)
    finally:
        ckpt.close()
    for key in ("params", "batch_stats"):
        if key not in raw:
            raise ValueError(f"checkpoint {ckpt_dir}/{step} holds no '{key}' (keys {sorted(raw)}); is it "
                             f"a training checkpoint of this project?")
    nets = training.build_networks(config)
    return config, nets, raw["params"], raw["batch_stats"], step


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------
def expand_inputs(inputs: Sequence[str]) -> list[tuple[str, pathlib.Path]]:
    """[(kind "image" | "video", path)] of the command-line inputs (folders expanded, sorted)."""
    if not inputs:
        raise ValueError("no inputs: pass image files, folders of images or video files after the flags")
    items = []
    for raw in inputs:
        p = pathlib.Path(raw)
        if p.is_dir():
            images = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS)
            if not images:
                raise FileNotFoundError(f"folder {p} contains no {'/'.join(IMAGE_EXTENSIONS)} images")
            items.extend(("image", f) for f in images)
        elif p.is_file():
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                items.append(("image", p))
            elif p.suffix.lower() in VIDEO_EXTENSIONS:
                items.append(("video", p))
            else:
                raise ValueError(f"{p}: unknown file type {p.suffix!r}; images must be "
                                 f"{'/'.join(IMAGE_EXTENSIONS)}, videos {'/'.join(VIDEO_EXTENSIONS)}")
        else:
            raise FileNotFoundError(f"input {p} does not exist")
    return items


def _video_frame_count(path: pathlib.Path) -> int:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"cannot open video {path} (OpenCV found no decoder for it)")
        return max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        cap.release()


def iterate_frames(items: Sequence[tuple[str, pathlib.Path]]) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 [H,W,3]) of every image and video frame; names are made unique."""
    import cv2

    seen: dict[str, int] = {}

    def unique(name: str) -> str:
        count = seen.get(name, 0)
        seen[name] = count + 1
        return name if count == 0 else f"{name}_{count + 1}"

    for kind, path in items:
        if kind == "image":
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot read image {path} (corrupt or not an image)")
            yield unique(path.stem), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            continue
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise ValueError(f"cannot open video {path} (OpenCV found no decoder for it)")
        try:
            index = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield unique(f"{path.stem}_{index:06d}"), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            cap.release()
        if index == 0:
            raise ValueError(f"video {path} has no readable frame")


def _resize_rgb(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 [h,w,3] -> float32 [height,width,3] in [0,1], as the data pipeline resizes."""
    import cv2

    from fmdepth_jax.data import pipeline

    if rgb.shape[:2] != (height, width):
        rgb = cv2.resize(rgb, (width, height), interpolation=pipeline.interpolation_for(rgb.shape[:2], (height, width)))
    return rgb.astype(np.float32) / np.float32(255.0)


def _resize_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Depth resized through its disparity (bilinear), as the benchmark resizes predictions."""
    import cv2

    if depth.shape == (height, width):
        return depth
    disp = cv2.resize(1.0 / depth, (width, height), interpolation=cv2.INTER_LINEAR)
    return (1.0 / np.maximum(disp, 1e-12)).astype(np.float32)


class _Progress:
    def __init__(self, total: int):
        self.total, self.start, self.done = total, time.time(), 0

    def update(self, count: int) -> None:
        self.done += count
        elapsed = time.time() - self.start
        rate = self.done / max(elapsed, 1e-9)
        total = max(self.total, self.done)
        eta = (total - self.done) / rate if rate > 0 else float("inf")
        print(f"\rpredict: {self.done}/{total} frames, {rate:.1f} frames/s, ETA {eta:.0f} s",
              end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        print(file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Prediction
# ----------------------------------------------------------------------------------------------
def predict_files(checkpoint: str | pathlib.Path, inputs: Sequence[str], out: str | pathlib.Path, *,
                  config=None, batch_size: int | None = None, native_size: bool = False,
                  progress: bool = True) -> dict:
    """Predicts depth for every image / video frame and writes NAME.npy and NAME_disp.png into ``out``.

    Returns the summary also written to ``out/predictions.json``: units, scale, resolution, step and
    the list of written names.
    """
    import cv2
    import jax
    import jax.numpy as jnp

    from fmdepth_jax import compiler, training, viz

    items = expand_inputs(inputs)  # fails on missing inputs before the model is loaded
    config, nets, params, batch_stats, step = load_model(checkpoint, config)
    height, width = int(config.data.height), int(config.data.width)
    batch_size = int(batch_size or config.eval.batch_size)
    scale = float(config.eval.stereo_scale) if nets.stereo else 1.0
    units = (f"metres: the model is stereo-trained (MS), depth = {scale:g} x predicted depth "
             f"(nominal baseline 0.015)" if nets.stereo else
             "relative depth of unknown scale: the model is monocular (M); scale it, e.g. by the "
             "median of known depths")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"predict: step {step} of {checkpoint}, {height}x{width}, batch {batch_size}; depth in {units}",
          file=sys.stderr, flush=True)

    predict = compiler.jit(lambda p, s, x: training.predict_depth(nets, p, s, x))
    total = sum(1 if kind == "image" else _video_frame_count(path) for kind, path in items)
    bar = _Progress(total) if progress else None
    names: list[str] = []
    pending: list[tuple[str, tuple[int, int], np.ndarray]] = []

    def flush() -> None:
        count = len(pending)
        batch = np.stack([x for _, _, x in pending])
        if count < batch_size:  # pad so that every call has the compiled shape
            batch = np.concatenate([batch, np.repeat(batch[-1:], batch_size - count, axis=0)])
        depths = np.asarray(predict(params, batch_stats, jnp.asarray(batch)))[:count] * np.float32(scale)
        for (name, native_hw, _), depth in zip(pending, depths):
            if native_size:
                depth = _resize_depth(depth, *native_hw)
            np.save(out / f"{name}.npy", depth.astype(np.float32))
            disp = viz.colorize_disparity(1.0 / depth)
            cv2.imwrite(str(out / f"{name}_disp.png"),
                        cv2.cvtColor((np.clip(disp, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
            names.append(name)
        pending.clear()
        if bar:
            bar.update(count)

    for name, rgb in iterate_frames(items):
        pending.append((name, rgb.shape[:2], _resize_rgb(rgb, height, width)))
        if len(pending) == batch_size:
            flush()
    if pending:
        flush()
    if bar:
        bar.close()
    summary = {
        "checkpoint": str(checkpoint), "step": None if step is None else int(step),
        "stereo": nets.stereo, "scale": scale, "units": units,
        "resolution": "native input size" if native_size else [height, width],
        "files": {n: {"depth": f"{n}.npy", "disparity_png": f"{n}_disp.png"} for n in names},
    }
    (out / "predictions.json").write_text(json.dumps(summary, indent=2))
    print(f"predict: wrote {len(names)} depth maps to {out} ({units})", file=sys.stderr, flush=True)
    return summary


def main(argv: Sequence[str]) -> None:
    from absl import app, logging

    logging.set_verbosity(logging.WARNING)
    try:  # user mistakes (missing inputs, wrong folder) as a short message, not a traceback
        expand_inputs(list(argv[1:]))
        ckpt_dir, _, run_dir = resolve_checkpoint(_CHECKPOINT.value)
        if _CONFIG.value is None:
            find_run_config(run_dir, ckpt_dir)
    except (FileNotFoundError, ValueError) as error:
        raise app.UsageError(str(error)) from error
    predict_files(_CHECKPOINT.value, list(argv[1:]), _OUT.value, config=_CONFIG.value,
                  batch_size=_BATCH_SIZE.value, native_size=_NATIVE.value)


if __name__ == "__main__":
    from absl import app, flags
    from ml_collections import config_flags

    _CONFIG = config_flags.DEFINE_config_file(
        "config", None, "Model config file[:variant]; default: the run folder's config.json.",
        lock_config=True)
    _CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Run folder, its checkpoints/ folder or a "
                                      "checkpoints/<step> folder.")
    _OUT = flags.DEFINE_string("out", None, "Output folder (created).")
    _BATCH_SIZE = flags.DEFINE_integer("batch_size", None, "Images per jitted call (default: "
                                       "config.eval.batch_size).")
    _NATIVE = flags.DEFINE_bool("native_size", False, "Write depth at each input's own size (disparity "
                                "resized bilinearly) instead of the model resolution.")
    flags.mark_flags_as_required(["checkpoint", "out"])
    app.run(main)
