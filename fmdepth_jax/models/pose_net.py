"""PoseNet: ResNet-18 on a stacked image pair + FeatDepth's pose decoder (6-DoF, scaled x0.01).

Torch -> flax names (weight -> kernel with OIHW -> HWIO; bias -> bias). The encoder is a
`ResNetEncoder` with num_input_images=2 (table in resnet.py); its conv1 takes 6 channels. An
ImageNet checkpoint provides a 3-channel conv1: the reference tiles it twice along the input
channels and halves it (the job of weights/convert/mapping.py).

Decoder (reference mono/model/mono_fm/pose_decoder.py; plain nn.Conv2d modules, zero padding):
    reduce.{weight,bias}                     decoder/reduce/{kernel,bias}      1x1, 512 -> 256
    conv1.{weight,bias}                      decoder/conv1/{kernel,bias}       3x3 pad 1, 256 -> 256
    conv2.{weight,bias}                      decoder/conv2/{kernel,bias}       3x3 pad 1, 256 -> 256
    conv3.{weight,bias}                      decoder/conv3/{kernel,bias}       1x1, 256 -> 6
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fmdepth_jax.models.resnet import ResNetEncoder, check_images, conv

Dtype = Any


class PoseDecoder(nn.Module):
    """f4 [B,h,w,C] -> (axis_angle [B,3], translation [B,3]), float32, already x0.01."""

    channels: int = 256
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, f4: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = nn.relu(conv(f4, self.channels, 1, name="reduce", dtype=self.dtype))
        x = nn.relu(conv(x, self.channels, 3, name="conv1", dtype=self.dtype, pad_mode="zeros"))
        x = nn.relu(conv(x, self.channels, 3, name="conv2", dtype=self.dtype, pad_mode="zeros"))
        x = conv(x, 6, 1, name="conv3", dtype=self.dtype)
        # Mean over the spatial grid in float32; the x0.01 keeps initial poses near identity.
        out = 0.01 * jnp.mean(x.astype(jnp.float32), axis=(1, 2))
        return out[:, :3], out[:, 3:]


class PoseNet(nn.Module):
    """Relative pose from an image pair stacked along channels (earlier frame first).

    Attributes:
      num_layers: encoder depth (18 in FeatDepth); num_input_images: images in the stack (2).
      dtype: compute dtype; params float32; outputs float32.
      width, stage_sizes: encoder size knobs (see ResNetEncoder); decoder_channels: 256.

    __call__(pair [B,H,W,3*num_input_images] in [0,1], train) -> (axis_angle [B,3],
    translation [B,3]); the encoder sees (x - 0.45)/0.225; H, W multiples of 32.
    """

    num_layers: int = 18
    num_input_images: int = 2
    dtype: Dtype = jnp.float32
    width: int = 64
    stage_sizes: Sequence[int] | None = None
    decoder_channels: int = 256

    @nn.compact
    def __call__(self, pair: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
        check_images(
            pair,
            channels=3 * self.num_input_images,
            multiple=32,
            min_size=32,
            who=f"PoseNet(num_input_images={self.num_input_images})",
        )
        features = ResNetEncoder(
            self.num_layers,
            self.num_input_images,
            normalize_input=True,
            width=self.width,
            stage_sizes=self.stage_sizes,
            dtype=self.dtype,
            name="encoder",
        )(pair, train)
        return PoseDecoder(self.decoder_channels, self.dtype, name="decoder")(features[4])
