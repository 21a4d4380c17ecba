"""Predict depth for images, folders of images or videos with a trained model.

    python predict.py --checkpoint=runs/synthetic photo.png more/ drive.mp4 --out=predictions
    python predict.py --checkpoint=featdepth_authors.pth --config=configs/featdepth_kitti.py:ms frames/ --out=out

--checkpoint: a run folder (its latest checkpoint), its checkpoints/ or a checkpoints/<step>
folder, a .msgpack of `python -m fmdepth_jax.weights.convert`, or the original PyTorch weights.
The config is --config, else the run's config.json, else the architecture read from the file
(monocular; --height/--width set the input size). Every input is resized to the config's size
(own footage, configs/video.py: cut and fitted as its training frames were). For each image or
video frame NAME (videos: VIDEO_000000, ...) the --out folder gets NAME.npy (float32 depth [H,W])
and NAME_disp.png (colour-mapped disparity); each video also VIDEO_disp.mp4; predictions.json says
what the numbers mean: metres for a stereo-trained (MS) model, relative depth otherwise. Folders
are searched recursively for .png/.jpg/.jpeg.
"""

from __future__ import annotations

from collections.abc import Sequence

from absl import flags, logging

from fmdepth_jax.runtime import cli


def main(argv: Sequence[str]) -> None:
    # Imported once cli.run has set what jaxlib reads when it loads (this import loads jax).
    from fmdepth_jax.deploy import predict

    logging.set_verbosity(logging.WARNING)
    with cli.naming_the_trained_config(_CONFIG.value, _CHECKPOINT.value):
        predict.predict_files(
            _CHECKPOINT.value,
            list(argv[1:]),
            _OUT.value,
            config=_CONFIG.value,
            batch_size=_BATCH_SIZE.value,
            native_size=_NATIVE.value,
            height=_HEIGHT.value,
            width=_WIDTH.value,
        )


if __name__ == "__main__":
    _CONFIG, _CHECKPOINT = cli.define_model_flags()
    _OUT = flags.DEFINE_string("out", None, "Output folder (required; created).")
    _BATCH_SIZE = flags.DEFINE_integer(
        "batch_size", None, "Images per jitted call (default: config.eval.batch_size)."
    )
    _NATIVE = flags.DEFINE_bool(
        "native_size",
        False,
        "Write each depth map at its input's own size (disparity resized bilinearly; 0 where a "
        "cut and fitted frame did not reach) instead of the model's.",
    )
    _HEIGHT = flags.DEFINE_integer("height", None, "Network input height (default: the config's).")
    _WIDTH = flags.DEFINE_integer("width", None, "Network input width (default: the config's).")
    cli.run(main, required=("checkpoint", "out"))  # user errors as one line (runtime/cli.py)
