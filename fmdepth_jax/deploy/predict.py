"""Depth for images, folders of images and videos with a trained model (``predict.py``).

``predict_files(checkpoint, inputs, out)`` writes NAME.npy (float32 depth [H,W]), NAME_disp.png and
predictions.json per input; the command line and the meaning of its outputs are in predict.py's
docstring.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time
from collections.abc import Iterator, Sequence

import cv2
import jax.numpy as jnp
import numpy as np

from fmdepth_jax import config_base, system, weights
from fmdepth_jax.analysis import viz
from fmdepth_jax.data import pipeline, video
from fmdepth_jax.runtime import compiler, files, logs
from fmdepth_jax.runtime.errors import DataError, StorageError, UsageError

# FFmpeg's own log lines ("moov atom not found") would precede the error that names the file.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

IMAGE_EXTENSIONS = video.IMAGE_EXTENSIONS
VIDEO_EXTENSIONS = video.VIDEO_EXTENSIONS


# ----------------------------------------------------------------------------------------------
# Checkpoint and config
# ----------------------------------------------------------------------------------------------
def config_from_json(path: str | pathlib.Path):
    """The run config saved by training (``<workdir>/config.json``) as a ConfigDict."""
    return weights.config_from_json(path)


def load_model(checkpoint: str | pathlib.Path, config=None):
    """(config, nets, params, batch_stats, weights) of a trained model in any form that
    ``fmdepth_jax.weights.read`` takes; the config is the given one, else the run's, else built
    from the architecture the file holds."""
    return weights.load_for_inference(checkpoint, config, needs=("depth",), what="--checkpoint")


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------
def expand_inputs(inputs: Sequence[str]) -> list[tuple[str, pathlib.Path]]:
    """[(kind "image" | "video", path)] of the command-line inputs (folders expanded, sorted)."""
    if not inputs:
        raise UsageError(
            "no inputs: pass image files, folders of images or video files after the flags"
        )
    items = []
    for raw in inputs:
        p = pathlib.Path(raw)
        if p.is_dir():
            images = sorted(
                f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS
            )
            if not images:
                raise FileNotFoundError(
                    f"folder {p} contains no {'/'.join(IMAGE_EXTENSIONS)} images"
                )
            items.extend(("image", f) for f in images)
        elif p.is_file():
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                items.append(("image", p))
            elif p.suffix.lower() in VIDEO_EXTENSIONS:
                items.append(("video", p))
            else:
                raise UsageError(
                    f"{p}: unknown file type {p.suffix!r}; images must be "
                    f"{'/'.join(IMAGE_EXTENSIONS)}, videos {'/'.join(VIDEO_EXTENSIONS)}"
                )
        else:
            raise FileNotFoundError(f"input {p} does not exist")
    return items


def iterate_frames(
    items: Sequence[tuple[str, pathlib.Path]], *, with_source: bool = False
) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 [H,W,3]) of every image and video frame; names are made unique. With
    ``with_source``: (name, RGB, (kind, path) of the input it came from)."""
    seen: dict[str, int] = {}

    def unique(name: str) -> str:
        count = seen.get(name, 0)
        seen[name] = count + 1
        return name if count == 0 else f"{name}_{count + 1}"

    for kind, path in items:
        if kind == "image":
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DataError(f"cannot read image {path} (corrupt or not an image)")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            yield (
                (unique(path.stem), rgb, (kind, path)) if with_source else (unique(path.stem), rgb)
            )
            continue
        for index, (_, rgb, why) in enumerate(
            video.read_frames(video.SequenceInput(path.stem, "video", path))
        ):
            if rgb is None:  # decoding stopped before the container's frame count: keep what came
                print(
                    f"predict: {why}; its {index} decoded frames are predicted",
                    file=sys.stderr,
                    flush=True,
                )
                continue
            name = unique(f"{path.stem}_{index:06d}")
            yield (name, rgb, (kind, path)) if with_source else (name, rgb)


def check_inputs(items: Sequence[tuple[str, pathlib.Path]], progress: bool = True) -> int:
    """Decodes every image and the first frame of every video once, before anything is written;
    returns the number of frames to predict. Raises DataError naming the first input that fails."""
    start, total = time.time(), 0
    for i, (kind, path) in enumerate(items):
        if kind == "image":
            if cv2.imread(str(path), cv2.IMREAD_COLOR) is None:
                raise DataError(
                    f"cannot read image {path} (corrupt, truncated or not an image); nothing "
                    f"was written: remove it or fix it"
                )
            total += 1
        else:
            cap = cv2.VideoCapture(str(path))
            try:
                if not cap.isOpened() or not cap.read()[0]:
                    raise DataError(
                        f"cannot read video {path} (OpenCV found no decoder for it, or it "
                        f"has no readable frame); nothing was written"
                    )
                total += max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 1)
            finally:
                cap.release()
        if progress and len(items) > 200 and ((i + 1) % 200 == 0 or i + 1 == len(items)):
            logs.print_progress("predict: checking inputs", i + 1, len(items), start, "files")
    return total


def _resize_rgb(rgb: np.ndarray, height: int, width: int, data=None) -> np.ndarray:
    """uint8 [h,w,3] -> float32 [height,width,3] in [0,1], as the data pipeline resizes (a video
    config's ``data`` block: cut and fitted as its training frames were, aspect ratio kept)."""
    if data is not None and data.name == "video":
        return video.apply_geometry(
            rgb, _video_geometry(rgb.shape[:2], height, width, data)
        ).astype(np.float32) / np.float32(255.0)
    if rgb.shape[:2] != (height, width):
        rgb = cv2.resize(
            rgb,
            (width, height),
            interpolation=pipeline.interpolation_for(rgb.shape[:2], (height, width)),
        )
    return rgb.astype(np.float32) / np.float32(255.0)


def _video_geometry(source_hw: tuple[int, int], height: int, width: int, data):
    return video.plan_geometry(source_hw, tuple(data.crop), (height, width), data.fit)


def _resize_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Depth resized through its disparity (bilinear), as the benchmark resizes predictions."""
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
        print(
            f"\rpredict: {self.done}/{total} frames, {rate:.1f} frames/s, ETA {eta:.0f} s",
            end="",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        print(file=sys.stderr, flush=True)


class _DisparityMovies:
    """``<out>/<video stem>_disp.mp4`` for each input video: its frames as the network saw them
    above their colour-mapped disparity, at the video's frame rate. Written under a partial name
    and renamed when the video is done, so a stopped run leaves no half file that looks whole."""

    def __init__(self, out: pathlib.Path):
        self.out = out
        self.written: dict[str, str] = {}  # input video -> movie file name
        self._path: pathlib.Path | None = None
        self._writer = None
        self._partial: pathlib.Path | None = None
        self._final: pathlib.Path | None = None

    def add(self, video_path: pathlib.Path, image: np.ndarray, disparity: np.ndarray) -> None:
        """image float [h,w,3] in [0,1] (network input), disparity colour float [H,W,3] in [0,1]."""
        if video_path != self._path:
            self.close()
            self._open(video_path, image.shape[:2], disparity.shape[:2])
        h, w = self._size
        top = cv2.resize(np.asarray(image, np.float32), (w, h), interpolation=cv2.INTER_AREA)
        bottom = cv2.resize(
            np.asarray(disparity, np.float32), (w, h), interpolation=cv2.INTER_NEAREST
        )
        frame = (
            (np.clip(np.concatenate([top, bottom], axis=0), 0, 1) * 255).round().astype(np.uint8)
        )
        self._writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

    def _open(self, video_path: pathlib.Path, image_hw, disparity_hw) -> None:
        capture = cv2.VideoCapture(str(video_path))
        fps = capture.get(cv2.CAP_PROP_FPS) or 10.0
        capture.release()
        h, w = disparity_hw
        self._size = (h - h % 2, w - w % 2)  # the MPEG-4 encoder takes even sizes
        stem = video_path.stem
        taken = set(self.written.values())
        name, n = f"{stem}_disp.mp4", 1
        while name in taken:
            n += 1
            name = f"{stem}_{n}_disp.mp4"
        self._final = self.out / name
        self._partial = self.out / f".{name}.partial.mp4"
        self._writer = cv2.VideoWriter(
            str(self._partial),
            cv2.VideoWriter_fourcc(*"mp4v"),
            fps if 0 < fps < 1000 else 10.0,
            (self._size[1], 2 * self._size[0]),
        )
        if not self._writer.isOpened():
            raise DataError(
                f"cannot write {self._final}: OpenCV has no MPEG-4 encoder here; give the video's "
                f"frames as images instead (e.g. extracted with ffmpeg) to get their depth maps"
            )
        self._path = video_path

    def close(self, keep: bool = True) -> None:
        if self._writer is None:
            return
        self._writer.release()
        if keep:
            os.replace(self._partial, self._final)
            self.written[str(self._path)] = self._final.name
        else:
            self._partial.unlink(missing_ok=True)
        self._writer, self._path = None, None


# ----------------------------------------------------------------------------------------------
# Prediction
# ----------------------------------------------------------------------------------------------
def _describe_partial(summary, names: list[str], error: BaseException) -> str:
    """Writes predictions.json for the outputs complete before ``error``; says whether it could."""
    try:
        summary(f"stopped after {len(names)} frames: {type(error).__name__}: {error}")
    except OSError:  # the disk that stopped the outputs may refuse this file too
        return "predictions.json could not be written either"
    return "predictions.json lists them"


def predict_files(
    checkpoint: str | pathlib.Path,
    inputs: Sequence[str],
    out: str | pathlib.Path,
    *,
    config=None,
    batch_size: int | None = None,
    native_size: bool = False,
    progress: bool = True,
    height: int | None = None,
    width: int | None = None,
) -> dict:
    """Predicts depth for every image / video frame and writes NAME.npy and NAME_disp.png into ``out``.

    Returns the summary also written to ``out/predictions.json``: units, scale, resolution, step and
    the list of written names.
    """
    if batch_size is not None and int(batch_size) < 1:
        raise UsageError(
            f"--batch_size={batch_size}: must be at least 1 (leave it out for the config's "
            f"eval.batch_size)"
        )
    files.check_run_folder(out, "--out")
    items = expand_inputs(inputs)  # fails on missing inputs before the model is loaded
    out = pathlib.Path(out)
    files.check_writable(out, "--out")
    total = check_inputs(items, progress)
    config, nets, params, batch_stats, loaded = load_model(checkpoint, config)
    step = loaded.step
    if height is not None or width is not None:
        config = config.copy_and_resolve_references()
        config.data.height = int(height or config.data.height)
        config.data.width = int(width or config.data.width)
    height, width = int(config.data.height), int(config.data.width)
    if height % 32 or width % 32 or min(height, width) < 64:
        raise UsageError(
            f"--height={height} --width={width}: the networks take sizes that are multiples "
            f"of 32 and at least 64"
        )
    batch_size = int(batch_size or config.eval.batch_size)
    scale = config_base.stereo_scale(config) if nets.stereo else 1.0
    units = (
        f"metres: the model is stereo-trained (MS), depth = {scale:g} x predicted depth "
        f"(nominal baseline 0.015)"
        if nets.stereo
        else "relative depth of unknown scale: the model is monocular (M); scale it, e.g. by the "
        "median of known depths"
    )
    out.mkdir(parents=True, exist_ok=True)
    at = f"step {step} of " if step is not None else ""
    print(
        f"predict: {at}{checkpoint} ({loaded.form}), {height}x{width}, batch {batch_size}; depth in {units}",
        file=sys.stderr,
        flush=True,
    )

    def predict_depth(p, s, x):  # a named function: the compile line names it
        return system.predict_depth(nets, p, s, x)

    predict = compiler.jit(predict_depth)
    bar = _Progress(total) if progress else None
    names: list[str] = []
    # (name, native size, network input, (video, the frame as the movie shows it) or None)
    pending: list[tuple[str, tuple[int, int], np.ndarray, tuple | None]] = []
    movies = _DisparityMovies(out)
    fitted = config.data if config.data.name == "video" else None

    def flush() -> None:
        count = len(pending)
        batch = np.stack([x for _, _, x, _ in pending])
        if count < batch_size:  # pad so that every call has the compiled shape
            batch = np.concatenate([batch, np.repeat(batch[-1:], batch_size - count, axis=0)])
        depths = np.asarray(predict(params, batch_stats, jnp.asarray(batch)))[:count] * np.float32(
            scale
        )
        for (name, native_hw, _, movie_frame), depth in zip(pending, depths):
            if native_size and fitted is not None:  # 0 where the fitted frame did not reach
                depth = video.restore_geometry(
                    depth, _video_geometry(native_hw, height, width, fitted)
                )
            elif native_size:
                depth = _resize_depth(depth, *native_hw)
            with files.replaced_when_done(out / f"{name}.npy") as tmp:
                np.save(tmp, depth.astype(np.float32))
            disp = viz.colorize_disparity(np.where(depth > 0, 1.0 / np.maximum(depth, 1e-12), 0.0))
            if movie_frame is not None:
                movies.add(movie_frame[0], movie_frame[1], disp)
            files.write_image(
                out / f"{name}_disp.png",
                cv2.cvtColor(
                    (np.clip(disp, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR
                ),
            )
            names.append(name)
        pending.clear()
        if bar:
            bar.update(count)

    def summary(error: str | None = None) -> dict:
        written = {
            "checkpoint": str(checkpoint),
            "step": None if step is None else int(step),
            "stereo": nets.stereo,
            "scale": scale,
            "units": units,
            "resolution": "native input size" if native_size else [height, width],
            "files": {n: {"depth": f"{n}.npy", "disparity_png": f"{n}_disp.png"} for n in names},
            "videos": movies.written,
        }
        if error:  # what was written before a frame failed, so that the folder is still described
            written["incomplete"] = error
        files.write_text(out / "predictions.json", json.dumps(written, indent=2))
        return written

    try:
        for name, rgb, (kind, path) in iterate_frames(items, with_source=True):
            image = _resize_rgb(rgb, height, width, fitted)
            shown = (rgb.astype(np.float32) / np.float32(255.0)) if native_size else image
            pending.append((name, rgb.shape[:2], image, (path, shown) if kind == "video" else None))
            if len(pending) == batch_size:
                flush()
        if pending:
            flush()
        movies.close()
    except (
        BaseException
    ) as error:  # a bad frame, a full disk, Ctrl-C: the folder says what it holds
        movies.close(keep=False)
        if bar:
            bar.close()
        described = _describe_partial(summary, names, error)
        if isinstance(error, StorageError):
            raise StorageError(
                f"{error}; {len(names)} of {total} depth maps are complete in {out} ({described})",
                error.errno,
            ) from error
        if isinstance(error, DataError):
            raise DataError(
                f"{error}; the {len(names)} depth maps before it are in {out} ({described})"
            ) from error
        raise
    if bar:
        bar.close()
    result = summary()
    print(
        f"predict: wrote {len(names)} depth maps to {out} ({units})"
        + "".join(
            f"; {out / movie} (input above, disparity below)" for movie in movies.written.values()
        ),
        file=sys.stderr,
        flush=True,
    )
    return result
