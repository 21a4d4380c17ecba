"""Flax Linen networks of FeatDepth (params have top-level keys `encoder` and `decoder`)."""

from fmdepth_jax.models.depth_net import DepthNet, FeatDepthDecoder, Monodepth2Decoder
from fmdepth_jax.models.feature_net import AutoencoderDecoder, FeatureNet
from fmdepth_jax.models.pose_net import PoseDecoder, PoseNet
from fmdepth_jax.models.resnet import ResNetEncoder, count_params, encoder_channels

__all__ = [
    "AutoencoderDecoder",
    "DepthNet",
    "FeatDepthDecoder",
    "FeatureNet",
    "Monodepth2Decoder",
    "PoseDecoder",
    "PoseNet",
    "ResNetEncoder",
    "count_params",
    "encoder_channels",
]
