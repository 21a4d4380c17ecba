"""FeatureNet: the auto-encoder whose first encoder stage gives the feature-metric features phi.

Torch -> flax names (weight -> kernel with OIHW -> HWIO; bias -> bias). The encoder is
`ResNetEncoder` without input normalisation (table in resnet.py); the reference autoencoder's
Encoder keys are `encoder.<torchvision key>` (checkpoints store them under 'Encoder.').

Decoder (reference mono/model/mono_autoencoder/decoder.py; ConvBlock = Conv3x3 `conv` + ELU,
Conv3x3 = ReflectionPad2d(1) + nn.Conv2d `conv`; the reconstruction heads are called disp{s}):
    upconv{k}.conv.conv.{weight,bias}        decoder/upconv{k}/{kernel,bias}   k = 5..1
    iconv{k}.conv.conv.{weight,bias}         decoder/iconv{k}/{kernel,bias}    k = 5..1
    disp{s}.conv.{weight,bias}               decoder/disp{s}/{kernel,bias}     s = 4..1
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fmdepth_jax.models.resnet import ConvOverUpsampled, ResNetEncoder, check_images, conv

Dtype = Any


class AutoencoderDecoder(nn.Module):
    """Skip-free decoder from f4: 5 blocks (3x3 conv + ELU, nearest x2, 3x3 conv + ELU).

    Block k (k = 5..1) has num_ch_dec[k-1] channels; heads sigmoid(3x3 conv -> 3) after blocks
    4..1 reconstruct the image. Output (float32, finest first): [B,H,W,3], [B,H/2,..], [B,H/4,..],
    [B,H/8,..] for f4 at H/32.
    """

    num_ch_dec: Sequence[int] = (16, 32, 64, 128, 256)
    num_output_channels: int = 3
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, f4: jax.Array) -> tuple[jax.Array, ...]:
        x = f4
        recon = {}
        for k in (5, 4, 3, 2, 1):
            ch = self.num_ch_dec[k - 1]
            x = nn.elu(conv(x, ch, 3, name=f"upconv{k}", dtype=self.dtype))
            # iconv of nearest2x(x), without forming the upsampled map
            x = nn.elu(ConvOverUpsampled(ch, self.dtype, name=f"iconv{k}")([(x, True)]))
            if k <= 4:
                logits = conv(x, self.num_output_channels, 3, name=f"disp{k}", dtype=self.dtype)
                recon[k] = jax.nn.sigmoid(logits.astype(jnp.float32))
        return tuple(recon[k] for k in (1, 2, 3, 4))


class FeatureNet(nn.Module):
    """Auto-encoder on raw [0,1] RGB (no input normalisation).

    Attributes:
      num_layers: encoder depth (50 in FeatDepth).
      dtype: compute dtype; params float32; all returned arrays are float32.
      width, stage_sizes: encoder size knobs (see ResNetEncoder); decoder_channels: the 5 block
        widths (default (16, 32, 64, 128, 256)).

    __call__(images [B,H,W,3], train) -> (features: 5 encoder maps f0..f4,
      reconstructions: 4 maps [B,H,W,3], [B,H/2,W/2,3], [B,H/4,..], [B,H/8,..]); H, W multiples of
      32 and >= 64 (the first decoder conv reflection-pads the H/32 map).
    features(images, train=False) -> phi = f0 [B,H/2,W/2,64]: runs only conv1 + bn1 + relu. Use
      train=False (BatchNorm running statistics) when the FeatureNet is frozen, e.g.
      `model.apply(variables, x, method=FeatureNet.features)`.
    """

    num_layers: int = 50
    dtype: Dtype = jnp.float32
    width: int = 64
    stage_sizes: Sequence[int] | None = None
    decoder_channels: Sequence[int] = (16, 32, 64, 128, 256)

    def setup(self):
        if len(self.decoder_channels) != 5:
            raise ValueError(
                f"FeatureNet: decoder_channels must have 5 entries, got {tuple(self.decoder_channels)!r}"
            )
        self.encoder = ResNetEncoder(
            self.num_layers,
            1,
            normalize_input=False,
            width=self.width,
            stage_sizes=self.stage_sizes,
            dtype=self.dtype,
        )
        self.decoder = AutoencoderDecoder(tuple(self.decoder_channels), 3, self.dtype)

    def __call__(self, images: jax.Array, train: bool = False):
        check_images(images, channels=3, multiple=32, min_size=64, who="FeatureNet")
        features = self.encoder(images, train)
        reconstructions = self.decoder(features[4])
        return tuple(f.astype(jnp.float32) for f in features), reconstructions

    def features(self, images: jax.Array, train: bool = False) -> jax.Array:
        check_images(images, channels=3, multiple=2, min_size=2, who="FeatureNet.features")
        return self.encoder.stem(images, train).astype(jnp.float32)
