"""Export a trained model for deployment: an ONNX file (ONNX Runtime, TensorRT) or a serialised
jax.export artefact (JAX alone, CPU and GPU in one file).

    python export.py --checkpoint=runs/synthetic --out=depth.onnx
    python export.py --checkpoint=runs/synthetic --out=depth.jaxexport --height=192 --width=640
    python export.py --checkpoint=runs/ms --out=odometry.onnx --what=both --batch=1

--checkpoint takes every form predict.py and evaluate.py take (a run folder, its checkpoints/ or
one step folder, a converted .msgpack, the authors' / Monodepth2's PyTorch weights); --config as
there. The suffix of --out picks the format. --what=depth exports image -> disparity, depth;
--what=pose frame_a, frame_b -> transform (4x4, points of camera a into camera b); --what=both
all three. Inputs are float32 NHWC RGB in [0, 1]; depth is in metres for a stereo-trained model
(the scale is in the file's metadata), relative otherwise. --batch=dynamic (the default) lets the
file take any batch size. The written file is run once on a fixed input and compared with the JAX
model; one that disagrees is deleted. docs/deploy.md describes the tensors and the metadata.
"""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str]) -> None:
    from absl import logging

    from fmdepth_jax.deploy import export
    from fmdepth_jax.runtime import errors

    logging.set_verbosity(logging.WARNING)
    if len(argv) > 1:
        raise errors.UsageError(
            f"unexpected arguments {' '.join(argv[1:])}; export.py takes only flags "
            f"(--checkpoint, --out, --height, --width, --batch, --what, --config)"
        )
    export.export(
        _CHECKPOINT.value,
        _OUT.value,
        config=_CONFIG.value,
        height=_HEIGHT.value,
        width=_WIDTH.value,
        batch=_BATCH.value,
        what=_WHAT.value,
    )


if __name__ == "__main__":
    from absl import flags

    from fmdepth_jax.runtime import cli

    _CONFIG, _CHECKPOINT = cli.define_model_flags()
    _OUT = flags.DEFINE_string("out", None, "The file to write: *.onnx or *.jaxexport.")
    _HEIGHT = flags.DEFINE_integer(
        "height", None, "Input height, a multiple of 32 (default: the config's)."
    )
    _WIDTH = flags.DEFINE_integer(
        "width", None, "Input width, a multiple of 32 (default: the config's)."
    )
    _BATCH = flags.DEFINE_string(
        "batch", "dynamic", "Images per call: a number, or 'dynamic' (any)."
    )
    _WHAT = flags.DEFINE_string(
        "what",
        "depth",
        "depth (image -> disparity, depth), pose (frame_a, frame_b -> transform) or both.",
    )
    flags.mark_flags_as_required(["checkpoint", "out"])
    cli.run(main)  # user errors as one line (fmdepth_jax.runtime.cli)
