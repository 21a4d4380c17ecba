"""Export a trained model for deployment: an ONNX file (ONNX Runtime, TensorRT) or a serialised
jax.export artefact (JAX alone, CPU and GPU in one file).

    python export.py --checkpoint=runs/synthetic --out=depth.onnx
    python export.py --checkpoint=runs/ms --out=odometry.jaxexport --what=both --batch=1

--checkpoint and --config take what predict.py takes. The suffix of --out picks the format.
--what=depth exports image -> disparity, depth; --what=pose frame_a, frame_b -> transform (4x4,
points of camera a into camera b); --what=both all three. Inputs are float32 NHWC RGB in [0, 1];
depth is in metres for a stereo-trained model (the scale is in the file's metadata), relative
otherwise. The written file is run once on a fixed input and compared with the JAX model; one
that disagrees is deleted. docs/deploy.md describes the tensors and the metadata.
"""

from __future__ import annotations

from collections.abc import Sequence

from absl import flags, logging

from fmdepth_jax.runtime import cli


def main(argv: Sequence[str]) -> None:
    # Imported once cli.run has set what jaxlib reads when it loads (this import loads jax).
    from fmdepth_jax.deploy import export

    logging.set_verbosity(logging.WARNING)
    cli.no_arguments(argv)
    with cli.naming_the_trained_config(_CONFIG.value, _CHECKPOINT.value):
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
    _CONFIG, _CHECKPOINT = cli.define_model_flags()
    _OUT = flags.DEFINE_string("out", None, "The file to write (required): *.onnx or *.jaxexport.")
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
    cli.run(main, required=("checkpoint", "out"))  # user errors as one line (runtime/cli.py)
