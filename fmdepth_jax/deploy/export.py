"""Deployable predictors: a trained model as an ONNX file or a serialised ``jax.export`` artefact.

``export(checkpoint, out)`` is ``export.py``'s job; the pieces are importable on their own:

- ``load_model``: the networks of a checkpoint in any form ``fmdepth_jax.weights`` reads.
- ``predictor``: the pure function an artefact computes, with its tensor names and metadata.
  Depth is what ``predict.py`` writes: DepthNet in inference mode, the finest disparity upsampled
  bilinearly (half-pixel centres) to the input size, converted to depth, times the stereo scale for
  a stereo-trained (MS) model. Pose is what the odometry evaluation chains: PoseNet on the pair
  (earlier frame first), not inverted.
- ``export_onnx`` / ``export_jax``: write one format; ``run_onnx`` / ``run_jax``: run a written file
  the way a deployment would (onnxruntime; ``jax.export.deserialize`` alone).
- ``verify``: runs the written file once on a fixed input and compares it with the JAX function;
  a file that disagrees is deleted (``ExportError`` says by how much).

Tensors (all float32, NHWC, RGB in [0, 1]; ``B`` is the batch, fixed or dynamic):

    what=depth  inputs  image [B,H,W,3]
                outputs disparity [B,H,W] (the decoder's sigmoid, upsampled), depth [B,H,W]
    what=pose   inputs  frame_a [B,H,W,3] (earlier), frame_b [B,H,W,3] (later)
                outputs transform [B,4,4]: X_b = T X_a (points of camera a into camera b)
    what=both   inputs  frame_a, frame_b; outputs disparity and depth of frame_a, and transform

``depth = scale / (1/max_depth + (1/min_depth - 1/max_depth) * disparity)``; the transform's
translation is multiplied by the same scale, so ``geometry.warp(frame_b, depth, K, transform)``
reconstructs frame_a. Units, scale and the depth range are in the ONNX file's metadata_props and in
the ``.json`` written beside a ``.jaxexport``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import os
import pathlib
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export
from jax import lax

from fmdepth_jax import config_base, geometry, system, weights
from fmdepth_jax.models.ops import conv
from fmdepth_jax.runtime import compiler, errors, files

FORMATS = {".onnx": "onnx", ".jaxexport": "jaxexport"}
WHATS = ("depth", "pose", "both")
DYNAMIC = "dynamic"
#: Formats whose artefacts take any batch size (``--batch=dynamic``): both do.
DYNAMIC_BATCH_FORMATS = ("onnx", "jaxexport")
#: Largest relative difference (max over pixels / entries) that ``verify`` accepts.
PARITY_TOLERANCE = 1e-4
#: Opset 18: jax2onnx writes ReduceMean with its axes as an input (the opset-18 form) even when asked
#: for 17 (PoseNet's spatial mean), which the ONNX checker then rejects. ONNX Runtime runs 18; an older
#: TensorRT may parse only up to 17.
ONNX_OPSET = 18
#: One artefact lowered for both; ``jax.export`` lowers for CUDA without a GPU present.
PLATFORMS = ("cpu", "cuda")
#: The batch at which a dynamic-batch artefact is verified: > 1, so that the symbolic batch is used.
VERIFY_DYNAMIC_BATCH = 2
METADATA_PREFIX = "fmdepth."


class ExportError(errors.UserError, RuntimeError):
    """An artefact that could not be written, or that disagrees with the model (it was deleted)."""


# ------------------------------------------------------------------------------------------------
# Options
# ------------------------------------------------------------------------------------------------
def format_for(out: str | os.PathLike) -> str:
    """``"onnx"`` or ``"jaxexport"`` from the suffix of ``out``; UsageError for anything else."""
    suffix = pathlib.Path(out).suffix.lower()
    if suffix not in FORMATS:
        raise errors.UsageError(
            f"--out={out}: unknown artefact type {suffix or '(no suffix)'!r}; name the "
            f"file {' or '.join('*' + s for s in FORMATS)} (ONNX for ONNX Runtime / "
            f"TensorRT, a serialised jax.export for JAX alone)"
        )
    return FORMATS[suffix]


def parse_batch(batch: int | str | None, fmt: str) -> int | None:
    """``None`` (dynamic batch) or a positive int from ``--batch`` (an int, ``"dynamic"`` or None)."""
    if batch is None or (isinstance(batch, str) and batch.strip().lower() == DYNAMIC):
        if fmt not in DYNAMIC_BATCH_FORMATS:
            raise errors.UsageError(
                f"--batch=dynamic: {fmt} artefacts take a fixed batch only; pass "
                f"--batch=N (dynamic works for {', '.join(DYNAMIC_BATCH_FORMATS)})"
            )
        return None
    text = str(batch).strip()
    value = int(text) if text.isdigit() else 0
    if value < 1:
        raise errors.UsageError(
            f"--batch={batch}: pass a positive number of images per call, or "
            f"--batch=dynamic (any batch size at run time)"
        )
    return value


def check_what(what: str) -> str:
    if what not in WHATS:
        raise errors.UsageError(
            f"--what={what}: export one of {', '.join(WHATS)} (depth: one image -> "
            f"disparity and depth; pose: two frames -> 4x4 transform; both: all three)"
        )
    return what


def check_size(height: int, width: int) -> tuple[int, int]:
    """The networks take sizes that are multiples of 32 and at least 64 (as predict.py)."""
    height, width = int(height), int(width)
    if height % 32 or width % 32 or min(height, width) < 64:
        raise errors.UsageError(
            f"--height={height} --width={width}: the networks take sizes that are "
            f"multiples of 32 and at least 64 (e.g. 192x640 or 320x1024)"
        )
    return height, width


# ------------------------------------------------------------------------------------------------
# The functions that are exported
# ------------------------------------------------------------------------------------------------
def upsample2x_linear(x):
    """Bilinear 2x upsampling with half-pixel centres, [B,h,w] -> [B,2h,2w].

    Equals ``jax.image.resize(x, (B, 2h, 2w), "linear", antialias=False)``: output pixel 2i sits
    at input coordinate i - 1/4 and 2i+1 at i + 1/4, so they are 3/4 x[i] + 1/4 x[i-1] and
    3/4 x[i] + 1/4 x[i+1], with the edge pixel repeated outside (resize renormalises the weights
    there, which is the same). Written with slices and a reshape because jax2onnx converts
    ``jax.image.resize`` only at a fixed batch size; this form also exports with a dynamic batch.
    """

    def along(y, axis: int):
        n = y.shape[axis]
        before = jnp.concatenate(
            [lax.slice_in_dim(y, 0, 1, axis=axis), lax.slice_in_dim(y, 0, n - 1, axis=axis)], axis
        )
        after = jnp.concatenate(
            [lax.slice_in_dim(y, 1, n, axis=axis), lax.slice_in_dim(y, n - 1, n, axis=axis)], axis
        )
        pairs = jnp.stack([0.25 * before + 0.75 * y, 0.75 * y + 0.25 * after], axis=axis + 1)
        shape = list(y.shape)
        shape[axis] = 2 * n
        return pairs.reshape(shape)

    return along(along(x, 1), 2)


def upsample_to(x, height: int, width: int, method: str):
    """[B,h,w] -> [B,height,width] bilinear, half-pixel (``system.predict_depth``'s resize).

    method "resize": ``jax.image.resize`` (what predict.py runs); "slices": ``upsample2x_linear``
    where the factor is 2 (the FeatDepth decoder's finest disparity is at half resolution), a copy
    where it is 1 (Monodepth2's is at full resolution), ``jax.image.resize`` otherwise.
    """
    b, h, w = x.shape
    if method == "slices" and (h, w) == (height, width):
        return x
    if method == "slices" and (2 * h, 2 * w) == (height, width):
        return upsample2x_linear(x)
    if method not in ("resize", "slices"):
        raise ValueError(f"upsample_to: method must be 'resize' or 'slices', got {method!r}")
    return jax.image.resize(x, (b, height, width), "linear", antialias=False)


def depth_outputs(
    nets, params: Mapping, batch_stats: Mapping, images, *, scale: float, upsample: str = "resize"
) -> dict:
    """``{"disparity": [B,H,W], "depth": [B,H,W]}`` of images [B,H,W,3] in [0,1]:
    ``system.predict_disparity`` (predict.py's function) with the upsampling ``method`` of
    ``upsample_to``, and the stereo scale predict.py multiplies by (1 for a monocular model)."""
    disparity, depth = system.predict_disparity(
        nets, params, batch_stats, images, upsample=lambda x, h, w: upsample_to(x, h, w, upsample)
    )
    return {"disparity": disparity, "depth": depth * jnp.float32(scale)}


def pose_output(nets, params: Mapping, batch_stats: Mapping, frame_a, frame_b, *, scale: float):
    """T [B,4,4] mapping points of camera ``frame_a`` [B,H,W,3] (earlier) into camera ``frame_b``.

    ``evaluation.odometry_run.pair_poses`` with the translation times ``scale`` (metres for a
    stereo-trained model, the units of the exported depth).
    """
    pair = jnp.concatenate([frame_a, frame_b], axis=-1)
    axis_angle, translation = nets.pose.apply(
        {"params": params["pose"], "batch_stats": batch_stats["pose"]}, pair, train=False
    )
    return geometry.pose_to_matrix(axis_angle, translation * jnp.float32(scale), invert=False)


@dataclasses.dataclass(frozen=True)
class Model:
    """A checkpoint's networks for inference (``weights.load_for_inference``'s result)."""

    config: Any
    nets: Any
    params: dict
    batch_stats: dict
    weights: Any  # fmdepth_jax.weights.Weights: source, form, step

    @property
    def scale(self) -> float:
        """Metres per unit of predicted depth for a stereo-trained model, else 1 (as predict.py)."""
        if not self.nets.stereo:
            return 1.0

        return config_base.stereo_scale(
            self.config
        )  # eval.stereo_scale, or an own video's baseline


@dataclasses.dataclass(frozen=True)
class Predictor:
    """What one artefact computes.

    Attributes:
      fn: ``fn(*inputs) -> {output name: array}``, inputs [B,height,width,3] float32 in [0,1].
      inputs, outputs: tensor names in order (``inputs`` positional).
      height, width: the fixed spatial size.
      metadata: strings recorded with the artefact (units, scale, depth range, layout ...).
    """

    fn: Callable[..., dict]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    height: int
    width: int
    metadata: dict[str, str]

    def tuple_fn(self) -> Callable[..., tuple]:
        """``fn`` returning its outputs as a tuple in ``outputs`` order (what jax2onnx names)."""

        def ordered(*xs):
            out = self.fn(
                *xs
            )  # once: a comprehension calling fn per output would trace the network twice
            return tuple(out[name] for name in self.outputs)

        return ordered


def load_model(checkpoint: str | os.PathLike, config=None, *, what: str = "depth") -> Model:
    """The networks ``what`` needs from ``checkpoint`` (any form predict.py / evaluate.py take);
    UsageError when a pose export is asked of a file without a PoseNet."""
    needs = {"depth": ("depth",), "pose": ("pose",), "both": ("depth", "pose")}[check_what(what)]
    try:
        loaded = weights.load_for_inference(checkpoint, config, needs=needs, what="--checkpoint")
    except weights.WeightsError as error:
        if "pose" in needs:  # say what to do instead of only which tensors are missing
            held = weights.read(checkpoint)
            if "pose" not in held.networks:
                raise errors.UsageError(
                    f"--what={what}: {checkpoint} holds no PoseNet (it holds {held.describe()}); export "
                    f"--what=depth, or pass a checkpoint of a run that trained poses (a run folder or "
                    f"the authors' FeatDepth checkpoint)"
                ) from error
        raise
    return Model(*loaded)


def predictor(
    model: Model,
    *,
    what: str = "depth",
    height: int | None = None,
    width: int | None = None,
    upsample: str = "resize",
) -> Predictor:
    """The function of one artefact (module docstring for its tensors).

    Args:
      height, width: the input size; default the config's (its pose size for ``what="pose"``).
      upsample: "resize" (predict.py's ``jax.image.resize``) or "slices" (``upsample_to``: the same
        values in ops that jax2onnx exports with a dynamic batch).
    """
    check_what(what)
    data = model.config.data
    default_hw = (
        (data.pose_height, data.pose_width) if what == "pose" else (data.height, data.width)
    )
    height, width = check_size(height or default_hw[0], width or default_hw[1])
    nets, params, stats, scale = model.nets, model.params, model.batch_stats, model.scale

    if what == "depth":

        def fn(image):
            return depth_outputs(nets, params, stats, image, scale=scale, upsample=upsample)

        inputs, outputs = ("image",), ("disparity", "depth")
    elif what == "pose":

        def fn(frame_a, frame_b):
            return {"transform": pose_output(nets, params, stats, frame_a, frame_b, scale=scale)}

        inputs, outputs = ("frame_a", "frame_b"), ("transform",)
    else:

        def fn(frame_a, frame_b):
            out = depth_outputs(nets, params, stats, frame_a, scale=scale, upsample=upsample)
            out["transform"] = pose_output(nets, params, stats, frame_a, frame_b, scale=scale)
            return out

        inputs, outputs = ("frame_a", "frame_b"), ("disparity", "depth", "transform")
    return Predictor(
        fn, inputs, outputs, height, width, metadata(model, what, height, width, inputs, outputs)
    )


def metadata(
    model: Model, what: str, height: int, width: int, inputs: Sequence[str], outputs: Sequence[str]
) -> dict[str, str]:
    """The strings an artefact carries: what the numbers mean and where they came from."""
    obj = model.nets.objective_config
    stereo = model.nets.stereo
    scale = model.scale
    units = "metres" if stereo else "relative"
    meta = {
        "what": what,
        "inputs": ",".join(inputs),
        "outputs": ",".join(outputs),
        "input_layout": f"NHWC float32 [B,{height},{width},3], RGB in [0,1]",
        "height": str(height),
        "width": str(width),
        "stereo_trained": str(stereo).lower(),
        "depth_units": units,
        "stereo_scale": f"{scale:g}",
        "min_depth": f"{obj.min_depth:g}",
        "max_depth": f"{obj.max_depth:g}",
        "depth_from_disparity": "depth = stereo_scale / (1/max_depth + (1/min_depth - 1/max_depth) * disparity)",
        "checkpoint": str(model.weights.source),
        "checkpoint_form": str(model.weights.form),
        "step": "" if model.weights.step is None else str(model.weights.step),
    }
    data = model.config.data
    if data.name == "video":  # own footage: frames are cut and fitted as in training, aspect kept
        meta["input_fit"] = (
            f"cut data.crop={tuple(data.crop)} (top, bottom, left, right), then fit "
            f"'{data.fit}' to {height}x{width} (fmdepth_jax.data.video.apply_geometry)"
        )
    else:
        meta["input_fit"] = f"resized to {height}x{width} (area when shrinking), aspect not kept"
    if what != "depth":
        meta["transform"] = (
            f"X_b = T X_a: points of camera frame_a (earlier) into camera frame_b; translation "
            f"in {'metres' if stereo else 'the units of relative depth'}"
        )
    return {METADATA_PREFIX + k: v for k, v in meta.items()}


def input_specs(pred: Predictor, batch: int | None) -> list:
    """``jax.ShapeDtypeStruct`` per input, [B,H,W,3]; one symbol ``b`` shared by all of them
    when ``batch`` is None (the pair of a pose export must have equal batches)."""
    if batch is None:
        scope = jax_export.SymbolicScope()
        shapes = [
            jax_export.symbolic_shape(f"b, {pred.height}, {pred.width}, 3", scope=scope)
            for _ in pred.inputs
        ]
    else:
        shapes = [(batch, pred.height, pred.width, 3)] * len(pred.inputs)
    return [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]


# ------------------------------------------------------------------------------------------------
# ONNX
# ------------------------------------------------------------------------------------------------
def fuse_select_max(graph) -> int:
    """Rewrites ``Where(Greater(a, b), a, b)`` into ``Max(a, b)`` in an ONNX graph; returns the count.

    The networks' separable max pool (``models.ops.pooling``) keeps ties and an argmax for its
    custom gradient, so it traces as compare-and-select; ONNX Runtime's Where was half the CPU time of the
    exported DepthNet (ResNet-18 at 192x640), Max computes the same values. Greater nodes left
    without a consumer are dropped.
    """
    producers = {out: node for node in graph.node for out in node.output}
    count = 0
    for node in graph.node:
        if node.op_type != "Where" or len(node.input) != 3:
            continue
        condition, a, b = node.input
        source = producers.get(condition)
        if source is None or source.op_type != "Greater" or list(source.input) != [a, b]:
            continue
        node.op_type = "Max"
        del node.input[:]
        node.input.extend([a, b])
        del node.attribute[:]
        count += 1
    used = {name for node in graph.node for name in node.input} | {o.name for o in graph.output}
    dead = [
        n for n in graph.node if n.op_type == "Greater" and not any(o in used for o in n.output)
    ]
    for node in dead:
        graph.node.remove(node)
    return count


def onnx_model(pred: Predictor, batch: int | None):
    """The ``onnx.ModelProto`` of ``pred`` (jax2onnx), tensors named, Max fused, metadata set."""
    # The ONNX tools are the optional export extra (docs/deploy.md): imported where used.
    import jax2onnx
    import onnx

    # onnx_ir logs a warning for every shape tensor it serialises without a type: noise to users.
    logging.getLogger("onnx_ir").setLevel(logging.ERROR)
    dims = ["B" if batch is None else batch, pred.height, pred.width, 3]
    try:
        # jax2onnx converts flax's nn.Conv itself, not the custom_vjp / custom_vmap convolutions of
        # ``models.ops.conv`` that the decoders' ConvOverUpsampled calls: those trace lax's here.
        with conv.plain_convolutions():
            model = jax2onnx.to_onnx(
                pred.tuple_fn(),
                [tuple(dims)] * len(pred.inputs),
                model_name="fmdepth",
                opset=ONNX_OPSET,
                input_names=list(pred.inputs),
                output_names=list(pred.outputs),
            )
    except Exception as error:  # an op jax2onnx has no rule for: the other format still works
        raise ExportError(
            f"jax2onnx cannot convert this model ({errors.first_line(error)}); export to a "
            f".jaxexport file instead, or a fixed --batch=N (run with --debug for the "
            f"traceback)"
        ) from error
    fuse_select_max(model.graph)
    for function in model.functions:
        fuse_select_max(function)
    onnx.helper.set_model_props(model, pred.metadata)
    model.doc_string = (
        f"fmdepth-jax {pred.metadata[METADATA_PREFIX + 'what']}: inputs "
        f"{', '.join(pred.inputs)} {pred.metadata[METADATA_PREFIX + 'input_layout']}; "
        f"outputs {', '.join(pred.outputs)}; depth in {pred.metadata[METADATA_PREFIX + 'depth_units']}"
    )
    onnx.checker.check_model(model)
    return model


def export_onnx(pred: Predictor, path: str | os.PathLike, batch: int | None) -> pathlib.Path:
    """Writes ``pred`` as one self-contained ONNX file (weights inside, no ``.data`` sidecar)."""
    import onnx  # optional: the export extra

    path = pathlib.Path(path)
    model = onnx_model(pred, batch)
    if model.ByteSize() >= 2**31:  # protobuf's limit for one message
        raise ExportError(
            f"{path}: the model is {model.ByteSize() / 2**30:.1f} GiB, over ONNX's 2 GiB "
            f"single-file limit; export a smaller network or use .jaxexport"
        )
    with files.replaced_when_done(path) as tmp:
        onnx.save_model(model, str(tmp), save_as_external_data=False)
    return path


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An onnxruntime CPU session of ``path`` (``threads``: intra-op threads, default ORT's)."""
    import onnxruntime  # optional: the export extra

    options = onnxruntime.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_onnx(path: str | os.PathLike, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``{output name: array}`` of the ONNX file on ``{input name: float32 array}`` (onnxruntime)."""
    session = onnx_session(path)
    names = [o.name for o in session.get_outputs()]
    values = session.run(names, {k: np.asarray(v, np.float32) for k, v in inputs.items()})
    return dict(zip(names, values))


# ------------------------------------------------------------------------------------------------
# jax.export
# ------------------------------------------------------------------------------------------------
def exported(pred: Predictor, batch: int | None, platforms: Sequence[str] = PLATFORMS):
    """The ``jax.export.Exported`` of ``pred``: weights as constants, outputs a dict by name.

    Its convolutions are XLA's (``conv.direct_3x3``): the artefact serves every platform it names,
    whose compilers choose their own algorithms, and a symbolic batch has no size to choose by."""
    try:
        with conv.direct_3x3():
            return jax_export.export(jax.jit(pred.fn), platforms=tuple(platforms))(
                *input_specs(pred, batch)
            )
    except Exception as error:  # e.g. a platform this jax cannot lower for
        raise ExportError(
            f"jax.export cannot lower this model for {', '.join(platforms)} "
            f"({errors.first_line(error)}); export to .onnx instead, or call "
            f"fmdepth_jax.deploy.export.export(..., platforms=('cpu',)) (--debug shows the "
            f"traceback)"
        ) from error


#: What to pass as ``jax.jit(exported.call, compiler_options=...)`` on a CPU: ``fmdepth_jax.runtime.compiler``'s
#: options (XLA:CPU's YNNPACK fusions off), with which the library compiles predict.py's function.
#: The artefact does not carry compiler options; with XLA's defaults it ran 2.6-3.7x slower on the
#: project's CPU (bench/inference.py, ResNet-50 DepthNet). Other backends ignore the option.
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def sidecar_path(path: str | os.PathLike) -> pathlib.Path:
    """``model.jaxexport`` -> ``model.jaxexport.json`` (the metadata; not needed to load)."""
    path = pathlib.Path(path)
    return path.with_name(path.name + ".json")


def export_jax(
    pred: Predictor,
    path: str | os.PathLike,
    batch: int | None,
    platforms: Sequence[str] = PLATFORMS,
) -> pathlib.Path:
    """Writes ``pred`` as ``Exported.serialize()`` bytes, and its metadata as ``<path>.json``."""
    path = pathlib.Path(path)
    artefact = exported(pred, batch, platforms)
    with files.replaced_when_done(path) as tmp:
        tmp.write_bytes(artefact.serialize())
    described = {k[len(METADATA_PREFIX) :]: v for k, v in pred.metadata.items()}
    described["platforms"] = ",".join(artefact.platforms)
    described["batch"] = DYNAMIC if batch is None else str(batch)
    described["load"] = (
        "exp = jax.export.deserialize(open(path, 'rb').read()); jax.jit(exp.call, "
        f"compiler_options=...)({', '.join(pred.inputs)}) -> dict {', '.join(pred.outputs)}"
    )
    described["cpu_compiler_options"] = CPU_COMPILER_OPTIONS
    files.write_text(sidecar_path(path), json.dumps(described, indent=2) + "\n")
    return path


def load_jax(path: str | os.PathLike):
    """The deserialised artefact (``jax.export.Exported``): ``jax.export`` and nothing of this package."""
    return jax_export.deserialize(bytearray(pathlib.Path(path).read_bytes()))


def run_jax(path: str | os.PathLike, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``{output name: array}`` of a ``.jaxexport`` file; inputs by name, as ``Predictor.inputs``."""
    artefact = load_jax(path)
    meta_file = sidecar_path(path)
    order = (
        json.loads(meta_file.read_text())["inputs"].split(",")
        if meta_file.is_file()
        else list(inputs)
    )
    out = jax.jit(artefact.call)(*(np.asarray(inputs[name], np.float32) for name in order))
    return {k: np.asarray(v) for k, v in out.items()}


# ------------------------------------------------------------------------------------------------
# Parity
# ------------------------------------------------------------------------------------------------
#: Denominator floor per output: depth is >= min_depth, the sigmoid disparity can near 0 (below the
#: floor the difference is absolute), the transform's entries are rotations (|.| <= 1) and translations.
RELATIVE_FLOOR = {"depth": 0.0, "disparity": 1e-2, "transform": 1.0}


def max_relative_difference(got: np.ndarray, want: np.ndarray, floor: float = 0.0) -> float:
    """max |got - want| / max(|want|, floor) over all entries (inf on a shape mismatch or NaN)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        return float("inf")
    diff = np.abs(got - want) / np.maximum(np.abs(want), max(floor, 1e-30))
    return float("inf") if not np.all(np.isfinite(diff)) else float(diff.max(initial=0.0))


def verification_inputs(pred: Predictor, batch: int) -> dict[str, np.ndarray]:
    """Fixed inputs [batch,H,W,3] in [0,1]: smooth colour waves plus seeded noise; frame_b is
    frame_a shifted by 4 pixels, a plausible small camera motion."""
    yy, xx = np.mgrid[0 : pred.height, 0 : pred.width].astype(np.float32)
    rng = np.random.default_rng(19)
    images = []
    for k in range(batch):
        waves = np.stack(
            [np.sin(xx / 11.0 + k), np.cos(yy / 7.0 - 0.5 * k), np.sin((xx + yy) / 17.0)], -1
        )
        images.append(np.clip(0.5 + 0.4 * waves + 0.1 * rng.standard_normal(waves.shape), 0.0, 1.0))
    frame_a = np.stack(images).astype(np.float32)
    if pred.inputs == ("image",):
        return {"image": frame_a}
    return {"frame_a": frame_a, "frame_b": np.roll(frame_a, 4, axis=2)}


def reference_outputs(
    reference: Predictor, inputs: Mapping[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """The JAX function's outputs (jitted with the library's compiler options, as predict.py)."""
    out = compiler.jit(reference.fn)(*(inputs[name] for name in reference.inputs))
    return {k: np.asarray(v) for k, v in out.items()}


def run_artefact(
    fmt: str, path: str | os.PathLike, inputs: Mapping[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Runs a written file as a deployment would (looked up at call time: tests replace them)."""
    return run_onnx(path, inputs) if fmt == "onnx" else run_jax(path, inputs)


def verify(
    fmt: str, path: str | os.PathLike, reference: Predictor, batch: int | None
) -> dict[str, float]:
    """Runs the written artefact once on ``verification_inputs`` and compares it with ``reference``.

    Returns ``{output: max relative difference}``; deletes the file (and its sidecar) and raises
    ExportError naming the outputs when one exceeds ``PARITY_TOLERANCE`` or the file fails to run.
    """
    path = pathlib.Path(path)
    inputs = verification_inputs(reference, VERIFY_DYNAMIC_BATCH if batch is None else batch)
    want = reference_outputs(reference, inputs)
    try:
        got = run_artefact(fmt, path, inputs)
    except Exception as error:  # whatever the runtime raises, the file is not usable
        remove(path)
        raise ExportError(
            f"{path}: the exported {fmt} file fails to run ({errors.first_line(error)}); it "
            f"was deleted. Run with --debug for the traceback"
        ) from error
    report = {
        name: max_relative_difference(got.get(name, np.empty(0)), want[name], RELATIVE_FLOOR[name])
        for name in reference.outputs
    }
    bad = {k: v for k, v in report.items() if not v <= PARITY_TOLERANCE}
    if bad:
        remove(path)
        worst = ", ".join(f"{k} {v:.3g}" for k, v in bad.items())
        raise ExportError(
            f"{path}: the exported {fmt} model disagrees with the JAX model on the check input "
            f"(max relative difference {worst}; tolerance {PARITY_TOLERANCE:g}); the file was "
            f"deleted. Try the other format, or report it with the command line"
        )
    return report


def remove(path: str | os.PathLike) -> None:
    """Deletes an artefact and its ``.json`` sidecar where they exist."""
    for p in (pathlib.Path(path), sidecar_path(path)):
        if p.exists():
            p.unlink()


# ------------------------------------------------------------------------------------------------
# The command's job
# ------------------------------------------------------------------------------------------------
def export(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    config=None,
    height: int | None = None,
    width: int | None = None,
    batch: int | str | None = DYNAMIC,
    what: str = "depth",
    platforms: Sequence[str] = PLATFORMS,
    announce: bool = True,
) -> dict:
    """Exports ``checkpoint`` to ``out`` (the suffix picks the format) and verifies the file.

    Returns a summary: format, tensors, metadata, parity (max relative difference per output),
    file size and seconds. Raises UsageError for options that cannot work (naming the supported
    ones) and ExportError when the written file disagrees with the model (the file is deleted).
    """
    start = time.perf_counter()
    out = pathlib.Path(out)
    fmt = format_for(out)  # every option is checked before the checkpoint is read
    batch_size = parse_batch(batch, fmt)
    check_what(what)
    if height is not None or width is not None:
        check_size(height or 64, width or 64)
    if out.is_dir():
        raise errors.UsageError(
            f"--out={out} is a folder; pass a file name ending in {' or '.join(FORMATS)}"
        )
    if fmt == "onnx":
        _require("onnx", "jax2onnx", "onnxruntime")

    files.check_writable(out, "--out", is_file=True)  # before the minutes of tracing, not after

    def stage(line: str) -> None:  # the steps take tens of seconds each on a small CPU
        if announce:
            print(
                f"export: {line} ({time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True
            )

    stage(f"reading the model from {checkpoint}")
    model = load_model(checkpoint, config, what=what)
    # The JAX artefact runs predict.py's own resize; ONNX the equivalent slices (jax2onnx's resize
    # needs a fixed batch). verify compares either with predict.py's function.
    reference = predictor(model, what=what, height=height, width=width, upsample="resize")
    pred = (
        reference
        if fmt == "jaxexport"
        else predictor(model, what=what, height=height, width=width, upsample="slices")
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    size = f"{pred.height}x{pred.width}, batch {'any' if batch_size is None else batch_size}"
    if fmt == "onnx":
        stage(f"tracing {what} ({size}) and converting it to ONNX")
        export_onnx(pred, out, batch_size)
    else:
        stage(f"tracing {what} ({size}) and serialising it for {', '.join(platforms)}")
        export_jax(pred, out, batch_size, platforms)
    stage(f"running {out.name} once and comparing it with the JAX model")
    parity = verify(fmt, out, reference, batch_size)
    summary = {
        "out": str(out),
        "format": fmt,
        "what": what,
        "batch": DYNAMIC if batch_size is None else batch_size,
        "inputs": {
            n: ["B" if batch_size is None else batch_size, pred.height, pred.width, 3]
            for n in pred.inputs
        },
        "outputs": list(pred.outputs),
        "platforms": list(platforms) if fmt == "jaxexport" else ["onnxruntime"],
        "metadata": {k[len(METADATA_PREFIX) :]: v for k, v in pred.metadata.items()},
        "parity_max_relative_difference": parity,
        "size_bytes": out.stat().st_size,
        "seconds": round(time.perf_counter() - start, 2),
    }
    if announce:
        units = (
            "depth in metres"
            if summary["metadata"]["depth_units"] == "metres"
            else "relative depth"
        )
        print(
            f"export: wrote {out} ({fmt}, {what}, {pred.height}x{pred.width}, batch {summary['batch']}, "
            f"{summary['size_bytes'] / 2**20:.1f} MiB, {units}); parity with the JAX model: "
            + ", ".join(f"{k} {v:.2g}" for k, v in parity.items()),
            file=sys.stderr,
            flush=True,
        )
    return summary


def _require(*modules: str) -> None:
    """UsageError naming the extra to install when one of ``modules`` cannot be imported."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise errors.UsageError(
            f"ONNX export needs {', '.join(missing)}: pip install -e '.[export]' (or "
            f"export to a .jaxexport file, which needs only jax)"
        )
