"""DepthNet: ResNet encoder + FeatDepth cascaded-refinement decoder (or Monodepth2's U-Net decoder).

Torch -> flax names (weight -> kernel with OIHW -> HWIO; bias -> bias). The encoder is
`ResNetEncoder` (table in resnet.py); reference DepthEncoder keys `encoder.<torchvision key>`.

FeatDepth decoder (reference mono/model/mono_fm/depth_decoder.py + layers.py, key prefix of the
reference DepthDecoder; every Conv1x1/Conv3x3 wraps an nn.Conv2d called `conv`):
    reduce{s}.conv.weight                    decoder/reduce{s}/kernel          s = 4..1, no bias
    iconv{s}.conv.{weight,bias}              decoder/iconv{s}/{kernel,bias}
    crp{s}.0.{k}_pointwise.conv.weight       decoder/crp{s}/{k}_pointwise/kernel   k = 1..4, no bias
    merge{s}.conv.{weight,bias}              decoder/merge{s}/{kernel,bias}
    disp{s}.0.conv.{weight,bias}             decoder/disp{s}/{kernel,bias}     (disp{s}.1 = Sigmoid)

Monodepth2 decoder (nianticlabs/monodepth2 networks/depth_decoder.py; `decoder` is a ModuleList of
the OrderedDict `convs` in insertion order; ConvBlock = Conv3x3 `conv` + ELU, Conv3x3 = pad + `conv`):
    decoder.{2*(4-i)+j}.conv.conv.*          decoder/upconv_{i}_{j}/*          i = 4..0, j = 0, 1
                                             (index 0 = upconv_4_0, 1 = upconv_4_1, ..., 9 = upconv_0_1)
    decoder.{10+s}.conv.*                    decoder/dispconv_{s}/*            s = 0..3
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fmdepth_jax.models.resnet import (
    ConvOverUpsampled,
    ResNetEncoder,
    check_images,
    conv,
    max_pool_torch,
)

Dtype = Any

DECODERS = ("featdepth", "monodepth2")


class CRPBlock(nn.Module):
    """Chained residual pooling: n times top = conv1x1(maxpool5x5/1 pad 2(top)); x = x + top.

    [B,h,w,C] -> [B,h,w,C]; 1x1 convs without bias, named like the reference (`1_pointwise`, ...).
    """

    features: int
    stages: int = 4
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        top = x
        for i in range(self.stages):
            top = max_pool_torch(top, 5, 1, 2)
            top = conv(
                top, self.features, 1, name=f"{i + 1}_pointwise", dtype=self.dtype, use_bias=False
            )
            x = x + top
        return x


class FeatDepthDecoder(nn.Module):
    """FeatDepth cascaded-refinement decoder (docs/method.md §3.2).

    Input: 5 encoder features (f0 unused). Output: 4 sigmoid disparities finest first,
    [B,H/2,W/2,1], [B,H/4,..], [B,H/8,..], [B,H/16,..], float32.
    Per stage s (4 = coarsest): reduce (1x1, no bias) -> [concat upsampled previous stage and its
    disparity] -> iconv 3x3 + leaky-ReLU -> CRP x4 -> merge 3x3 + leaky-ReLU -> nearest x2 ->
    disparity = sigmoid(3x3 conv). The disparity is predicted after the upsampling, so stage s
    outputs at twice the resolution of its encoder feature. The upsampled map is never formed: the
    disparity convolution and the next stage's iconv read it through ``ConvOverUpsampled``.
    """

    bottleneck: int = 256
    dropout_rate: float = 0.5
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], train: bool) -> tuple[jax.Array, ...]:
        _, f1, f2, f3, f4 = features
        # One Dropout module in the reference (self.do), applied to f4 and f3 with independent masks.
        drop = nn.Dropout(self.dropout_rate, deterministic=not train, name="do")
        encoded = {1: f1, 2: f2, 3: drop(f3), 4: drop(f4)}
        width = self.bottleneck
        x_prev = disp_prev = None
        disps = {}
        for s in (4, 3, 2, 1):
            reduce_ch = 2 * width if s == 4 else width  # 512 for stage 4 at the reference width
            x = conv(encoded[s], reduce_ch, 1, name=f"reduce{s}", dtype=self.dtype, use_bias=False)
            if s == 4:
                x = conv(x, width, 3, name=f"iconv{s}", dtype=self.dtype)
            else:
                # iconv of concat[reduced, nearest2x(previous stage), its disparity]: 2*width + 1
                parts = [(x, False), (x_prev, True), (disp_prev.astype(x.dtype), False)]
                x = ConvOverUpsampled(width, self.dtype, name=f"iconv{s}")(parts)
            x = nn.leaky_relu(x, 0.01)
            x = CRPBlock(width, 4, self.dtype, name=f"crp{s}")(x)
            x = nn.leaky_relu(conv(x, width, 3, name=f"merge{s}", dtype=self.dtype), 0.01)
            # disparity = sigmoid(conv3x3(nearest2x(x))); x stays at this stage's resolution and
            # the next stage's iconv reads its upsampling the same way
            logits = ConvOverUpsampled(1, self.dtype, name=f"disp{s}")([(x, True)])
            disp = jax.nn.sigmoid(logits.astype(jnp.float32))
            disps[s] = disp
            x_prev, disp_prev = x, disp
        return tuple(disps[s] for s in (1, 2, 3, 4))


class Monodepth2Decoder(nn.Module):
    """Monodepth2 U-Net depth decoder: skips, ELU, reflection-padded 3x3 convs, nearest x2.

    Output: 4 sigmoid disparities finest first [B,H,W,1], [B,H/2,..], [B,H/4,..], [B,H/8,..], float32.
    """

    num_ch_dec: Sequence[int] = (16, 32, 64, 128, 256)
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], train: bool) -> tuple[jax.Array, ...]:
        del train  # no dropout / batch norm in this decoder
        x = features[4]
        disps = {}
        for i in (4, 3, 2, 1, 0):
            x = nn.elu(conv(x, self.num_ch_dec[i], 3, name=f"upconv_{i}_0", dtype=self.dtype))
            # upconv_i_1 of concat[nearest2x(x), skip], without forming the upsampled map
            parts = [(x, True)] + ([(features[i - 1].astype(x.dtype), False)] if i > 0 else [])
            x = ConvOverUpsampled(self.num_ch_dec[i], self.dtype, name=f"upconv_{i}_1")(parts)
            x = nn.elu(x)
            if i < 4:
                logits = conv(x, 1, 3, name=f"dispconv_{i}", dtype=self.dtype)
                disps[i] = jax.nn.sigmoid(logits.astype(jnp.float32))
        return tuple(disps[s] for s in (0, 1, 2, 3))


class DepthNet(nn.Module):
    """Monocular depth network: ResNet encoder on (I - 0.45)/0.225 and a disparity decoder.

    Attributes:
      num_layers: encoder depth (50 in FeatDepth; 18 for the Monodepth2-sized baseline).
      decoder: "featdepth" (outputs H/2..H/16) or "monodepth2" (outputs H..H/8).
      dtype: compute dtype; parameters float32; the returned disparities are float32.
      width, stage_sizes: encoder size knobs (see ResNetEncoder), for test-sized nets.
      decoder_channels: FeatDepth bottleneck width (default 256) or Monodepth2 channel tuple
        (default (16, 32, 64, 128, 256)).
      dropout_rate: the FeatDepth decoder's dropout on f3 and f4 in training (0.5; 0 turns it off,
        e.g. to compare training-mode outputs with another implementation).

    __call__(images [B,H,W,3] in [0,1], train) -> tuple of 4 sigmoid disparities [B,h,w,1], finest
    first. H and W must be multiples of 32 and >= 64 (the first decoder conv reflection-pads the
    H/32 map, which needs at least 2 pixels). train=True uses batch statistics (call with
    mutable=['batch_stats']) and, for "featdepth", dropout with the rng named 'dropout'.
    """

    num_layers: int = 50
    decoder: str = "featdepth"
    dtype: Dtype = jnp.float32
    width: int = 64
    stage_sizes: Sequence[int] | None = None
    decoder_channels: int | Sequence[int] | None = None
    dropout_rate: float = 0.5

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False) -> tuple[jax.Array, ...]:
        if self.decoder not in DECODERS:
            raise ValueError(f"DepthNet: decoder must be one of {DECODERS}, got {self.decoder!r}")
        check_images(
            images, channels=3, multiple=32, min_size=64, who=f"DepthNet(decoder={self.decoder!r})"
        )
        encoder = ResNetEncoder(
            self.num_layers,
            1,
            normalize_input=True,
            width=self.width,
            stage_sizes=self.stage_sizes,
            dtype=self.dtype,
            name="encoder",
        )
        features = encoder(images, train)
        if self.decoder == "featdepth":
            bottleneck = 256 if self.decoder_channels is None else int(self.decoder_channels)
            dec = FeatDepthDecoder(
                bottleneck, dropout_rate=self.dropout_rate, dtype=self.dtype, name="decoder"
            )
        else:
            channels = (
                (16, 32, 64, 128, 256)
                if self.decoder_channels is None
                else tuple(self.decoder_channels)
            )
            if len(channels) != 5:
                raise ValueError(
                    f"DepthNet: Monodepth2 decoder_channels must have 5 entries, got {channels!r}"
                )
            dec = Monodepth2Decoder(channels, dtype=self.dtype, name="decoder")
        return dec(features, train)


def output_shapes(
    height: int, width: int, decoder: str = "featdepth"
) -> tuple[tuple[int, int], ...]:
    """(h, w) of the 4 disparities, finest first, for an input of height x width."""
    if decoder not in DECODERS:
        raise ValueError(f"output_shapes: decoder must be one of {DECODERS}, got {decoder!r}")
    first = 2 if decoder == "featdepth" else 1
    return tuple((height // (first * 2**s), width // (first * 2**s)) for s in range(4))


__all__ = ["DepthNet", "FeatDepthDecoder", "Monodepth2Decoder", "CRPBlock", "output_shapes"]
