"""Predict depth for images, folders of images or videos with a trained model.

    python predict.py --checkpoint=runs/synthetic photo.png more/ drive.mp4 --out=predictions
    python predict.py --checkpoint=runs/ms/checkpoints --config=configs/featdepth_kitti.py:ms frames/ --out=out
    python predict.py --checkpoint=featdepth_authors.pth --config=configs/featdepth_kitti.py:ms frames/ --out=out

--checkpoint is a run folder (its latest checkpoint), its checkpoints/ folder, one step folder
(checkpoints/<step>), a .msgpack written by `python -m fmdepth_jax.weights.convert`, or original
PyTorch weights (the authors' FeatDepth checkpoint, a Monodepth2 weights folder). The model config
is --config when given, else the run folder's config.json, else the architecture read from the
file (treated as monocular; --height/--width set the input size). Every input is resized to the
config's resolution; for each image / video frame NAME the
output folder receives NAME.npy (float32 depth [H,W]) and NAME_disp.png (colour-mapped disparity),
plus predictions.json saying what the numbers mean: metres (predicted depth x the stereo scale,
36 by default) for a stereo-trained (MS) model, relative depth of unknown scale otherwise.
Folders are searched recursively for .png/.jpg/.jpeg; video frames are named VIDEO_000000, ...
and each video also gets VIDEO_disp.mp4: its frames above their colour-mapped disparity. A model
trained on own footage (configs/video.py) sees every input cut and fitted as its training frames
were (data.crop, data.fit: the aspect ratio kept); --native_size maps its depth back onto the
original frame, 0 where the fitted frame did not reach.
"""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str]) -> None:
    from absl import logging

    from fmdepth_jax.deploy import predict

    logging.set_verbosity(logging.WARNING)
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
    from absl import flags

    from fmdepth_jax.runtime import cli

    _CONFIG, _CHECKPOINT = cli.define_model_flags()
    _OUT = flags.DEFINE_string("out", None, "Output folder (created).")
    _BATCH_SIZE = flags.DEFINE_integer(
        "batch_size", None, "Images per jitted call (default: config.eval.batch_size)."
    )
    _NATIVE = flags.DEFINE_bool(
        "native_size",
        False,
        "Write depth at each input's own size (disparity "
        "resized bilinearly) instead of the model resolution.",
    )
    _HEIGHT = flags.DEFINE_integer("height", None, "Network input height (default: the config's).")
    _WIDTH = flags.DEFINE_integer("width", None, "Network input width (default: the config's).")
    flags.mark_flags_as_required(["checkpoint", "out"])
    cli.run(main)  # user errors as one line (fmdepth_jax.runtime.cli)
