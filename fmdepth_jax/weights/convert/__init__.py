"""Import PyTorch weights into our Flax variables: torchvision ResNets, FeatDepth, its auto-encoder.

Layout rules (torch -> flax):
    Conv2d weight [O,I,kh,kw]        -> params .../kernel [kh,kw,I,O]
    Linear weight [O,I]              -> params .../kernel [I,O]
    bias                             -> params .../bias
    BatchNorm2d weight, bias         -> params .../scale, .../bias
    BatchNorm2d running_mean/var     -> batch_stats .../mean, .../var
    BatchNorm2d num_batches_tracked  -> (nothing: flax keeps no counter; consumed with its BN)
Module names follow the tables at the top of resnet.py, depth_net.py, feature_net.py and
pose_net.py: torchvision's `layer1.0.downsample.1` is our `layer1_0/downsample_1`, FeatDepth's
`crp4.0.1_pointwise.conv` is our `crp4/1_pointwise`, and so on.

Strictness: every tensor of a checkpoint is accounted for. A missing key, an unexpected key or a
shape that does not fit raises `ConversionError` naming the key and the expected vs got shapes.
Tensors that are unused by design (a ResNet's `fc` classifier) are dropped and logged; anything
else unexpected is an error unless `ignore_extras=True` (then it is logged and ignored).

Files: `.pth`/`.pt` need torch and are read with `weights_only=True` (no arbitrary unpickling);
`.safetensors` and `.npz` are read without torch, `.npz` by this module's own reader (numeric
arrays only: never a pickle). Every zip archive (`.npz`, torch's zip format) has its members'
declared sizes checked against `ARCHIVE_LIMITS` before anything is decompressed, so an archive that
would inflate to gigabytes is refused at once. A file that is not what its suffix says raises
`ConversionError` naming it. The CLI writes the converted variables as a flax msgpack file read
back by `load_variables`:

    python -m fmdepth_jax.weights.convert featdepth.pth featdepth.msgpack            # kind=auto
    python -m fmdepth_jax.weights.convert resnet18.pth pose_encoder.msgpack \
        --kind=torchvision --num_input_images=2
    python -m fmdepth_jax.weights.convert encoder.pth md2_depth.msgpack --depth_decoder=depth.pth
"""

from fmdepth_jax.weights.convert.mapping import (
    FlaxPath,
    ResNetLayout,
    Target,
    autoencoder_decoder_module_name,
    featdepth_decoder_module_name,
    load_into,
    mapping_for,
    monodepth2_decoder_module_name,
    pose_decoder_module_name,
    resnet_layout,
    resnet_module_name,
)
from fmdepth_jax.weights.convert.networks import (
    KINDS,
    autoencoder_checkpoint_to_flax,
    convert_state_dict,
    depth_template,
    detect_kind,
    encoder_template,
    featdepth_checkpoint_to_flax,
    feature_template,
    monodepth2_depth_to_flax,
    pose_template,
    torchvision_resnet_to_flax,
)
from fmdepth_jax.weights.convert.torch_files import (
    ARCHIVE_LIMITS,
    TORCH_SUFFIXES,
    ArchiveLimits,
    ConversionError,
    StateDict,
    check_archive,
    read_state_dict,
    unwrap_state_dict,
    write_state_dict,
)
from fmdepth_jax.weights.convert.variables import (
    FORMAT_NAME,
    FORMAT_VERSION,
    load_variables,
    main,
    save_variables,
    summarize,
)

__all__ = [
    "StateDict",
    "TORCH_SUFFIXES",
    "ConversionError",
    "unwrap_state_dict",
    "ArchiveLimits",
    "ARCHIVE_LIMITS",
    "check_archive",
    "read_state_dict",
    "write_state_dict",
    "FlaxPath",
    "Target",
    "load_into",
    "resnet_module_name",
    "featdepth_decoder_module_name",
    "monodepth2_decoder_module_name",
    "autoencoder_decoder_module_name",
    "pose_decoder_module_name",
    "mapping_for",
    "ResNetLayout",
    "resnet_layout",
    "encoder_template",
    "depth_template",
    "pose_template",
    "feature_template",
    "torchvision_resnet_to_flax",
    "featdepth_checkpoint_to_flax",
    "autoencoder_checkpoint_to_flax",
    "monodepth2_depth_to_flax",
    "KINDS",
    "detect_kind",
    "convert_state_dict",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "save_variables",
    "load_variables",
    "summarize",
    "main",
]
