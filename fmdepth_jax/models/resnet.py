"""ResNet encoders in the torchvision layout, plus the torch-style layer helpers the decoders share.

Parameter names mirror torchvision's module names with '.'-indices folded into '_' so that an
imported PyTorch state dict maps by rule (`weights/convert/mapping.py`):

    torch key                              flax path (under the net's `encoder`)
    conv1.weight                           params/conv1/kernel         OIHW -> HWIO
    bn1.{weight,bias}                      params/bn1/{scale,bias}
    bn1.{running_mean,running_var}         batch_stats/bn1/{mean,var}
    layer{i}.{j}.conv{k}.weight            params/layer{i}_{j}/conv{k}/kernel
    layer{i}.{j}.bn{k}.*                   params|batch_stats/layer{i}_{j}/bn{k}/*
    layer{i}.{j}.downsample.0.weight       params/layer{i}_{j}/downsample_0/kernel
    layer{i}.{j}.downsample.1.*            params|batch_stats/layer{i}_{j}/downsample_1/*
    fc.*                                   (absent: the encoders never use the classifier)

Every convolution pads explicitly the way torch does (stem 7x7/2 pad 3, 3x3 pad 1, 1x1 pad 0)
and the stem max-pool pads with -inf; 'SAME' padding would shift stride-2 layers by one pixel
against torchvision weights. BatchNorm uses eps 1e-5 and flax momentum 0.9 (torch momentum 0.1).
The running variance averages the unbiased batch variance, as torch's does (``models.ops.norm``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fmdepth_jax.models.ops import norm, pooling, upsample
from fmdepth_jax.models.ops.conv import conv_general_dilated, fast_convolutions_enabled

Dtype = Any

#: Blocks per stage, torchvision's definitions.
STAGE_SIZES = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}

#: Input normalisation used by Monodepth2 and FeatDepth for the depth and pose encoders.
INPUT_MEAN = 0.45
INPUT_STD = 0.225

# torchvision initialises conv kernels with kaiming_normal(mode='fan_out', nonlinearity='relu').
_resnet_kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


# ------------------------------------------------------------------------------------------------
# torch-style layer helpers (also used by the decoders)
# ------------------------------------------------------------------------------------------------


def torch_default_kernel_init():
    """torch.nn.Conv2d's default weight init, kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in))."""
    return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def torch_default_bias_init(fan_in: int):
    """torch.nn.Conv2d's default bias init U(+-1/sqrt(fan_in)); fan_in = in_channels * kh * kw."""
    bound = 1.0 / float(fan_in) ** 0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def is_bottleneck(num_layers: int) -> bool:
    """ResNet-50 and deeper use bottleneck blocks (expansion 4); 18/34 use basic blocks."""
    return num_layers >= 50


def encoder_channels(num_layers: int = 50, width: int = 64) -> tuple[int, ...]:
    """Channels of the 5 encoder features (f0, layer1..layer4).

    ResNet-50: (64, 256, 512, 1024, 2048); ResNet-18: (64, 64, 128, 256, 512) at width 64.
    """
    _check_num_layers(num_layers)
    expansion = 4 if is_bottleneck(num_layers) else 1
    return (width,) + tuple(width * 2**i * expansion for i in range(4))


def _check_num_layers(num_layers: int) -> None:
    if num_layers not in STAGE_SIZES:
        raise ValueError(
            f"num_layers={num_layers!r} is not a ResNet depth we build; use one of {sorted(STAGE_SIZES)}"
        )


def check_images(x: jax.Array, *, channels: int, multiple: int, min_size: int, who: str) -> None:
    """Raises ValueError unless x is [B,H,W,channels] with H,W multiples of `multiple`, >= min_size.

    Shapes are static under jit, so this runs once per trace at no cost.
    """
    if x.ndim != 4:
        raise ValueError(
            f"{who}: expected images of shape [B,H,W,{channels}] (NHWC), got shape {tuple(x.shape)}"
        )
    _, h, w, c = x.shape
    if c != channels:
        raise ValueError(
            f"{who}: expected {channels} input channels (last axis, NHWC), got shape {tuple(x.shape)}; "
            "images must be RGB (stacked along channels for multi-image inputs)"
        )
    if h % multiple or w % multiple or h < min_size or w < min_size:
        raise ValueError(
            f"{who}: image height and width must be multiples of {multiple} and at least {min_size}, "
            f"got H={h}, W={w} (shape {tuple(x.shape)}); resize or crop the input, e.g. to 192x640"
        )


def max_pool_torch(x: jax.Array, window: int, stride: int, padding: int) -> jax.Array:
    """torch.nn.MaxPool2d(window, stride, padding) on NHWC: padded cells are -inf, never win.

    Separable, with an argmax-reusing gradient (``models.ops.pooling``: XLA:CPU's 2-D window max and
    its transpose are slow).
    """
    return pooling.max_pool(x, window, stride, padding)


def reflect_pad(x: jax.Array, pad: int = 1) -> jax.Array:
    """torch.nn.ReflectionPad2d(pad) on NHWC (mirror without repeating the edge pixel)."""
    return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="reflect")


def upsample_nearest2x(x: jax.Array) -> jax.Array:
    """F.interpolate(x, scale_factor=2, mode='nearest') on NHWC: [B,h,w,C] -> [B,2h,2w,C]
    (``models.ops.upsample``: its gradient as one elementwise pass)."""
    return upsample.nearest2x(x)


def conv(
    x: jax.Array,
    features: int,
    kernel: int,
    *,
    name: str,
    dtype: Dtype,
    pad_mode: str = "reflect",
    use_bias: bool = True,
) -> jax.Array:
    """A decoder convolution (stride 1) with torch's default init, params directly under `name`.

    pad_mode 'reflect' = FeatDepth/Monodepth2 Conv3x3 (ReflectionPad2d(k//2) + Conv2d);
    'zeros' = nn.Conv2d(padding=k//2). Must be called inside a compact method: the nn.Conv
    created here becomes a child of the calling module, named `name`.
    Shapes: [B,h,w,Cin] -> [B,h,w,features].
    """
    pad = kernel // 2
    fan_in = x.shape[-1] * kernel * kernel
    if pad and pad_mode == "reflect":
        x = reflect_pad(x, pad)
        padding = "VALID"
    elif pad_mode in ("reflect", "zeros"):
        padding = [(pad, pad), (pad, pad)]
    else:
        raise ValueError(f"conv {name}: pad_mode must be 'reflect' or 'zeros', got {pad_mode!r}")
    return nn.Conv(
        features,
        (kernel, kernel),
        padding=padding,
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=torch_default_kernel_init(),
        bias_init=torch_default_bias_init(fan_in),
        conv_general_dilated=conv_general_dilated,
        name=name,
    )(x)


class ConvOverUpsampled(nn.Module):
    """The decoder's reflection-padded 3x3 convolution of a channel concatenation in which some
    parts are the nearest-2x upsampling of a half-resolution map, computed without upsampling them.

    ``parts`` is the concatenation in channel order, each ``(map, upsampled)``: ``upsampled`` maps
    are [B,h,w,C] and enter as ``nearest2x(map)``; the others are [B,2h,2w,C]. The parameters are
    those of ``conv(concatenate(...), features, 3)`` (``kernel`` [3,3,sum C,features], ``bias``,
    torch's initialisation), so checkpoints and converted weights are unchanged. The upsampled
    parts go through ``models.ops.upsample.conv3x3_of_nearest2x`` (16/36 of the products, no
    upsampled map), the others through one convolution. Under ``conv.xla_convolutions()`` or
    ``conv.plain_convolutions()`` the concatenation is formed and convolved as written (the
    reference form).
    Shapes: -> [B,2h,2w,features].
    """

    features: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, parts: Sequence[tuple[jax.Array, bool]]) -> jax.Array:
        channels = [m.shape[-1] for m, _ in parts]
        cin = sum(channels)
        kernel = self.param(
            "kernel", torch_default_kernel_init(), (3, 3, cin, self.features), jnp.float32
        )
        bias = self.param("bias", torch_default_bias_init(cin * 9), (self.features,), jnp.float32)
        kernel, bias = kernel.astype(self.dtype), bias.astype(self.dtype)
        parts = [(m.astype(self.dtype), up) for m, up in parts]
        if not fast_convolutions_enabled():
            x = jnp.concatenate([upsample_nearest2x(m) if up else m for m, up in parts], axis=-1)
            return _conv3x3_valid(reflect_pad(x), kernel) + bias
        starts = [sum(channels[:i]) for i in range(len(parts))]
        out = None
        full = [
            (m, kernel[:, :, s : s + m.shape[-1]]) for (m, up), s in zip(parts, starts) if not up
        ]
        if full:
            x = jnp.concatenate([m for m, _ in full], axis=-1)
            k = jnp.concatenate([k for _, k in full], axis=2)
            out = _conv3x3_valid(reflect_pad(x), k)
        for (m, up), s in zip(parts, starts):
            if up:
                term = upsample.conv3x3_of_nearest2x(m, kernel[:, :, s : s + m.shape[-1]])
                out = term if out is None else out + term
        return out + bias


def _conv3x3_valid(x: jax.Array, kernel: jax.Array) -> jax.Array:
    return conv_general_dilated(
        x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


# ------------------------------------------------------------------------------------------------
# ResNet
# ------------------------------------------------------------------------------------------------


def _resnet_conv(features: int, kernel: int, stride: int, dtype: Dtype) -> nn.Conv:
    """Bias-free conv with torch's explicit symmetric padding kernel//2."""
    p = kernel // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=[(p, p), (p, p)],
        use_bias=False,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=_resnet_kernel_init,
        conv_general_dilated=conv_general_dilated,
    )


def _batch_norm(dtype: Dtype) -> norm.BatchNorm:
    # torch BatchNorm2d defaults: eps 1e-5, momentum 0.1 (flax counts the other way: 0.9).
    return norm.BatchNorm(momentum=0.9, epsilon=1e-5, dtype=dtype, param_dtype=jnp.float32)


class BasicBlock(nn.Module):
    """torchvision BasicBlock: conv3x3(stride)-bn-relu-conv3x3-bn + shortcut, relu. Out = planes."""

    planes: int
    stride: int = 1
    downsample: bool = False
    dtype: Dtype = jnp.float32

    def setup(self):
        self.conv1 = _resnet_conv(self.planes, 3, self.stride, self.dtype)
        self.bn1 = _batch_norm(self.dtype)
        self.conv2 = _resnet_conv(self.planes, 3, 1, self.dtype)
        self.bn2 = _batch_norm(self.dtype)
        if self.downsample:
            self.downsample_0 = _resnet_conv(self.planes, 1, self.stride, self.dtype)
            self.downsample_1 = _batch_norm(self.dtype)

    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        ura = not train
        y = nn.relu(self.bn1(self.conv1(x), use_running_average=ura))
        y = self.bn2(self.conv2(y), use_running_average=ura)
        shortcut = (
            self.downsample_1(self.downsample_0(x), use_running_average=ura)
            if self.downsample
            else x
        )
        return nn.relu(y + shortcut)


class Bottleneck(nn.Module):
    """torchvision v1.5 Bottleneck (stride on the 3x3 conv). Out channels = 4 * planes."""

    planes: int
    stride: int = 1
    downsample: bool = False
    dtype: Dtype = jnp.float32

    def setup(self):
        self.conv1 = _resnet_conv(self.planes, 1, 1, self.dtype)
        self.bn1 = _batch_norm(self.dtype)
        self.conv2 = _resnet_conv(self.planes, 3, self.stride, self.dtype)
        self.bn2 = _batch_norm(self.dtype)
        self.conv3 = _resnet_conv(self.planes * 4, 1, 1, self.dtype)
        self.bn3 = _batch_norm(self.dtype)
        if self.downsample:
            self.downsample_0 = _resnet_conv(self.planes * 4, 1, self.stride, self.dtype)
            self.downsample_1 = _batch_norm(self.dtype)

    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        ura = not train
        y = nn.relu(self.bn1(self.conv1(x), use_running_average=ura))
        y = nn.relu(self.bn2(self.conv2(y), use_running_average=ura))
        y = self.bn3(self.conv3(y), use_running_average=ura)
        shortcut = (
            self.downsample_1(self.downsample_0(x), use_running_average=ura)
            if self.downsample
            else x
        )
        return nn.relu(y + shortcut)


class ResNetEncoder(nn.Module):
    """ResNet-18/34/50/101 feature encoder (no fc), NHWC.

    Attributes:
      num_layers: 18, 34, 50 or 101.
      num_input_images: images stacked along channels; the input has 3 * num_input_images channels.
      normalize_input: apply (x - 0.45) / 0.225 first (depth and pose encoders do, FeatureNet not).
      width: stem / first-stage width (64 in torchvision); smaller values give test-sized nets.
      stage_sizes: blocks per stage, overriding torchvision's for num_layers (test-sized nets).
      dtype: compute dtype (e.g. jnp.bfloat16); parameters stay float32.

    __call__(x [B,H,W,3n], train) -> (f0 [B,H/2,W/2,w], f1 [B,H/4,..], f2 [H/8], f3 [H/16], f4 [H/32])
    with f0 = relu(bn1(conv1(x))) and f1 = layer1(maxpool(f0)); channels `encoder_channels(...)`.
    Features come out in `dtype`.
    """

    num_layers: int = 50
    num_input_images: int = 1
    normalize_input: bool = False
    width: int = 64
    stage_sizes: Sequence[int] | None = None
    dtype: Dtype = jnp.float32

    def setup(self):
        _check_num_layers(self.num_layers)
        block = Bottleneck if is_bottleneck(self.num_layers) else BasicBlock
        expansion = 4 if block is Bottleneck else 1
        sizes = (
            tuple(self.stage_sizes)
            if self.stage_sizes is not None
            else STAGE_SIZES[self.num_layers]
        )
        if len(sizes) != 4 or min(sizes) < 1:
            raise ValueError(
                f"ResNetEncoder: stage_sizes must be 4 positive block counts, got {sizes!r}"
            )
        self.conv1 = nn.Conv(
            self.width,
            (7, 7),
            strides=(2, 2),
            padding=[(3, 3), (3, 3)],
            use_bias=False,
            dtype=self.dtype,
            param_dtype=jnp.float32,
            kernel_init=_resnet_kernel_init,
            conv_general_dilated=conv_general_dilated,
        )
        self.bn1 = _batch_norm(self.dtype)
        names = []
        in_ch = self.width
        for stage, n_blocks in enumerate(sizes):
            planes = self.width * 2**stage
            for j in range(n_blocks):
                stride = 2 if (stage > 0 and j == 0) else 1
                downsample = j == 0 and (stride != 1 or in_ch != planes * expansion)
                name = f"layer{stage + 1}_{j}"
                setattr(self, name, block(planes, stride, downsample, self.dtype))
                names.append((stage, name))
                in_ch = planes * expansion
        self._block_names = tuple(names)

    def _prepare(self, x: jax.Array, multiple: int, min_size: int) -> jax.Array:
        check_images(
            x,
            channels=3 * self.num_input_images,
            multiple=multiple,
            min_size=min_size,
            who=f"ResNetEncoder(num_layers={self.num_layers}, num_input_images={self.num_input_images})",
        )
        x = x.astype(jnp.float32)
        if self.normalize_input:
            x = (x - INPUT_MEAN) / INPUT_STD
        return x.astype(self.dtype)

    def stem(self, x: jax.Array, train: bool = False) -> jax.Array:
        """Only conv1 + bn1 + relu: [B,H,W,3n] -> f0 [B,H/2,W/2,width] (H, W even)."""
        x = self._prepare(x, multiple=2, min_size=2)
        return self._stem(x, train)

    def _stem(self, x: jax.Array, train: bool) -> jax.Array:
        return nn.relu(self.bn1(self.conv1(x), use_running_average=not train))

    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, ...]:
        x = self._prepare(x, multiple=32, min_size=32)
        f0 = self._stem(x, train)
        y = max_pool_torch(f0, 3, 2, 1)
        feats = [f0]
        for i, (stage, name) in enumerate(self._block_names):
            y = getattr(self, name)(y, train)
            last_of_stage = i + 1 == len(self._block_names) or self._block_names[i + 1][0] != stage
            if last_of_stage:
                feats.append(y)
        return tuple(feats)


def count_params(tree) -> int:
    """Total number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))
