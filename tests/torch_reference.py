"""PyTorch modules laid out like the FeatDepth / Monodepth2 / torchvision reference networks.

Test helper only (imported by tests/test_convert.py when torch is installed). Written for this
project from the published layer shapes: what matters is that the module *names* produce the same
state-dict keys as the reference checkpoints, and that the forward passes compute the reference
maths, so converted weights can be checked output by output against our Flax models.

State-dict keys produced here (the facts the converter relies on):
  torchvision ResNet:      conv1.weight, bn1.{weight,bias,running_mean,running_var,num_batches_tracked},
                           layer{1..4}.{j}.conv{1,2[,3]}.weight, .bn{1,2[,3]}.*, .downsample.{0,1}.*,
                           fc.weight, fc.bias
  FeatDepth depth decoder: reduce{1..4}.conv.weight, iconv{1..4}.conv.{weight,bias},
                           crp{1..4}.0.{1..4}_pointwise.conv.weight, merge{1..4}.conv.{weight,bias},
                           disp{1..4}.0.conv.{weight,bias}
  FeatDepth pose decoder:  reduce, conv1, conv2, conv3 (.weight/.bias)
  auto-encoder decoder:    upconv{1..5}.conv.conv.*, iconv{1..5}.conv.conv.*, disp{1..4}.conv.*
  Monodepth2 decoder:      decoder.{0..13}.conv[.conv].{weight,bias}
  training checkpoints:    DepthEncoder.encoder.*, DepthDecoder.*, PoseEncoder.encoder.*,
                           PoseDecoder.*, [extractor.encoder.*]; auto-encoder: Encoder.encoder.*, Decoder.*

All tensors are NCHW; images are in [0, 1].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# ----------------------------------------------------------------------------------------------
# torchvision-layout ResNet


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(
        self, in_planes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + shortcut)


class Bottleneck(nn.Module):
    """v1.5 bottleneck: the stride sits on the 3x3 conv."""

    expansion = 4

    def __init__(
        self, in_planes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + shortcut)


RESNET_BLOCKS = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
    152: (Bottleneck, (3, 8, 36, 3)),
}


class ResNet(nn.Module):
    """torchvision key layout (conv1, bn1, layer1..4, fc); in_channels=6 for the pose encoder."""

    def __init__(self, num_layers: int, in_channels: int = 3, num_classes: int = 1000):
        super().__init__()
        block, counts = RESNET_BLOCKS[num_layers]
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_planes = 64
        for index, (planes, count) in enumerate(zip((64, 128, 256, 512), counts)):
            stride = 1 if index == 0 else 2
            blocks = []
            for j in range(count):
                downsample = None
                if j == 0 and (stride != 1 or in_planes != planes * block.expansion):
                    downsample = nn.Sequential(
                        nn.Conv2d(
                            in_planes, planes * block.expansion, 1, stride=stride, bias=False
                        ),
                        nn.BatchNorm2d(planes * block.expansion),
                    )
                blocks.append(block(in_planes, planes, stride if j == 0 else 1, downsample))
                in_planes = planes * block.expansion
            setattr(self, f"layer{index + 1}", nn.Sequential(*blocks))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512 * block.expansion, num_classes)

    def forward(self, x):
        """Classifier forward (only used to check the fc conversion)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


class ResnetEncoder(nn.Module):
    """DepthEncoder / PoseEncoder / auto-encoder Encoder: a ResNet under the attribute `encoder`.

    forward(x [B,3n,H,W]) -> [f0 (H/2), f1 (H/4), f2, f3, f4 (H/32)].
    normalize=True applies (x - 0.45) / 0.225 (depth and pose nets); the auto-encoder does not.
    """

    def __init__(self, num_layers: int, num_input_images: int = 1, normalize: bool = True):
        super().__init__()
        self.normalize = normalize
        self.encoder = ResNet(num_layers, in_channels=3 * num_input_images)
        expansion = RESNET_BLOCKS[num_layers][0].expansion
        self.num_ch_enc = [64] + [c * expansion for c in (64, 128, 256, 512)]

    def forward(self, x):
        if self.normalize:
            x = (x - 0.45) / 0.225
        e = self.encoder
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        f4 = e.layer4(f3)
        return [f0, f1, f2, f3, f4]


# ----------------------------------------------------------------------------------------------
# Decoder building blocks (FeatDepth layers.py names)


class Conv1x1(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=bias)

    def forward(self, x):
        return self.conv(x)


class Conv3x3(nn.Module):
    """Reflection pad 1 then a biased 3x3 conv."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class CRPBlock(nn.Module):
    """Chained residual pooling: top = 1x1(maxpool5(top)); x += top, n_stages times."""

    def __init__(self, in_planes: int, out_planes: int, n_stages: int):
        super().__init__()
        self.n_stages = n_stages
        for i in range(n_stages):
            setattr(
                self, f"{i + 1}_pointwise", Conv1x1(in_planes if i == 0 else out_planes, out_planes)
            )
        self.maxpool = nn.MaxPool2d(5, stride=1, padding=2)

    def forward(self, x):
        top = x
        for i in range(self.n_stages):
            top = getattr(self, f"{i + 1}_pointwise")(self.maxpool(top))
            x = x + top
        return x


def upsample2(x):
    return F.interpolate(x, scale_factor=2, mode="nearest")


# ----------------------------------------------------------------------------------------------
# Decoders


class FeatDepthDecoder(nn.Module):
    """Cascaded-refinement depth decoder. forward(features) -> (disp at H/2, H/4, H/8, H/16)."""

    def __init__(self, num_ch_enc, dropout: float = 0.5):
        super().__init__()
        width = 256
        self.do = nn.Dropout(p=dropout)
        self.reduce4 = Conv1x1(num_ch_enc[4], 512)
        self.reduce3 = Conv1x1(num_ch_enc[3], width)
        self.reduce2 = Conv1x1(num_ch_enc[2], width)
        self.reduce1 = Conv1x1(num_ch_enc[1], width)
        self.iconv4 = Conv3x3(512, width)
        self.iconv3 = Conv3x3(2 * width + 1, width)
        self.iconv2 = Conv3x3(2 * width + 1, width)
        self.iconv1 = Conv3x3(2 * width + 1, width)
        for s in (4, 3, 2, 1):
            setattr(self, f"crp{s}", nn.Sequential(CRPBlock(width, width, 4)))
            setattr(self, f"merge{s}", Conv3x3(width, width))
            setattr(self, f"disp{s}", nn.Sequential(Conv3x3(width, 1), nn.Sigmoid()))

    def _stage(self, s, x):
        x = F.leaky_relu(getattr(self, f"iconv{s}")(x))
        x = getattr(self, f"crp{s}")(x)
        x = F.leaky_relu(getattr(self, f"merge{s}")(x))
        x = upsample2(x)
        return x, getattr(self, f"disp{s}")(x)

    def forward(self, features):
        _, l1, l2, l3, l4 = features
        l4 = self.do(l4)
        l3 = self.do(l3)
        x, disp4 = self._stage(4, self.reduce4(l4))
        x, disp3 = self._stage(3, torch.cat((self.reduce3(l3), x, disp4), 1))
        x, disp2 = self._stage(2, torch.cat((self.reduce2(l2), x, disp3), 1))
        x, disp1 = self._stage(1, torch.cat((self.reduce1(l1), x, disp2), 1))
        return disp1, disp2, disp3, disp4


class PoseDecoder(nn.Module):
    """forward(features) -> (axis_angle [B,3], translation [B,3]), already x0.01."""

    def __init__(self, num_ch_enc):
        super().__init__()
        self.reduce = nn.Conv2d(num_ch_enc[-1], 256, 1)
        self.conv1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.conv2 = nn.Conv2d(256, 256, 3, 1, 1)
        self.conv3 = nn.Conv2d(256, 6, 1)
        self.relu = nn.ReLU()

    def forward(self, features):
        x = self.relu(self.reduce(features[-1]))
        x = self.relu(self.conv1(x))
        x = self.relu(self.conv2(x))
        x = 0.01 * self.conv3(x).mean(3).mean(2)
        return x[:, :3], x[:, 3:]


class AutoencoderDecoder(nn.Module):
    """FeatureNet decoder (no skips). forward(features) -> (rec at H, H/2, H/4, H/8)."""

    def __init__(self, num_ch_enc, num_output_channels: int = 3):
        super().__init__()
        ch = (16, 32, 64, 128, 256)
        self.upconv5 = ConvBlock(num_ch_enc[4], ch[4])
        self.upconv4 = ConvBlock(ch[4], ch[3])
        self.upconv3 = ConvBlock(ch[3], ch[2])
        self.upconv2 = ConvBlock(ch[2], ch[1])
        self.upconv1 = ConvBlock(ch[1], ch[0])
        for i in range(5):
            setattr(self, f"iconv{i + 1}", ConvBlock(ch[i], ch[i]))
        for i in range(4):
            setattr(self, f"disp{i + 1}", Conv3x3(ch[i], num_output_channels))
        self.sigmoid = nn.Sigmoid()

    def forward(self, features):
        x = features[4]
        stages = {}
        for level in (5, 4, 3, 2, 1):
            x = upsample2(getattr(self, f"upconv{level}")(x))
            x = getattr(self, f"iconv{level}")(x)
            stages[level] = x
        return tuple(self.sigmoid(getattr(self, f"disp{i}")(stages[i])) for i in (1, 2, 3, 4))


class Monodepth2Decoder(nn.Module):
    """U-Net decoder with skips; ModuleList order upconv(4,0),(4,1),...,(0,1), dispconv 0..3.

    forward(features) -> (disp at H, H/2, H/4, H/8).
    """

    def __init__(self, num_ch_enc):
        super().__init__()
        ch = (16, 32, 64, 128, 256)
        modules = []
        for i in range(4, -1, -1):
            modules.append(ConvBlock(num_ch_enc[-1] if i == 4 else ch[i + 1], ch[i]))
            modules.append(ConvBlock(ch[i] + (num_ch_enc[i - 1] if i > 0 else 0), ch[i]))
        modules.extend(Conv3x3(ch[s], 1) for s in range(4))
        self.decoder = nn.ModuleList(modules)

    def forward(self, features):
        x = features[-1]
        disps = {}
        for n, i in enumerate(range(4, -1, -1)):
            x = [upsample2(self.decoder[2 * n](x))]
            if i > 0:
                x.append(features[i - 1])
            x = self.decoder[2 * n + 1](torch.cat(x, 1))
            if i < 4:
                disps[i] = torch.sigmoid(self.decoder[10 + i](x))
        return tuple(disps[s] for s in range(4))


# ----------------------------------------------------------------------------------------------
# Whole-model wrappers whose state dicts look like the reference checkpoints


class FeatDepthModel(nn.Module):
    """mono_fm layout: DepthEncoder, DepthDecoder, PoseEncoder, PoseDecoder (+ frozen extractor)."""

    def __init__(
        self,
        depth_num_layers=50,
        pose_num_layers=18,
        with_extractor=False,
        decoder="featdepth",
        dropout=0.5,
    ):
        super().__init__()
        self.DepthEncoder = ResnetEncoder(depth_num_layers)
        if decoder == "featdepth":
            self.DepthDecoder = FeatDepthDecoder(self.DepthEncoder.num_ch_enc, dropout=dropout)
        else:
            self.DepthDecoder = Monodepth2Decoder(self.DepthEncoder.num_ch_enc)
        self.PoseEncoder = ResnetEncoder(pose_num_layers, num_input_images=2)
        self.PoseDecoder = PoseDecoder(self.PoseEncoder.num_ch_enc)
        if with_extractor:
            self.extractor = ResnetEncoder(depth_num_layers, normalize=False)

    def depth(self, images):
        return self.DepthDecoder(self.DepthEncoder(images))

    def pose(self, pair):
        return self.PoseDecoder(self.PoseEncoder(pair))


class AutoencoderModel(nn.Module):
    """mono_autoencoder layout: Encoder, Decoder. forward -> (features list, reconstructions)."""

    def __init__(self, num_layers=50):
        super().__init__()
        self.Encoder = ResnetEncoder(num_layers, normalize=False)
        self.Decoder = AutoencoderDecoder(self.Encoder.num_ch_enc)

    def forward(self, images):
        features = self.Encoder(images)
        return features, self.Decoder(features)


# ----------------------------------------------------------------------------------------------
# Making random weights well-conditioned and BatchNorm statistics non-trivial


@torch.no_grad()
def randomize_batchnorm_(model: nn.Module, calibration_input, *, seed: int = 0) -> None:
    """Give every BatchNorm random affine parameters and data-dependent, perturbed running stats.

    Running statistics are first set to the statistics of `calibration_input` (one train-mode pass
    with momentum 1, so that eval-mode activations stay O(1) through a deep ResNet instead of
    vanishing or exploding), then multiplied by random factors in [0.8, 1.25] and shifted, so that
    they differ from any batch's statistics; scale ~ U(0.5, 1.5), bias ~ N(0, 0.1).

    calibration_input: whatever `model(...)` takes (a tensor), or a callable run on the model.
    """
    gen = torch.Generator().manual_seed(seed)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [(m.momentum, m.training) for m in bns]
    for m in bns:
        m.momentum = 1.0
        m.train()
    calibration_input(model) if callable(calibration_input) else model(calibration_input)
    for m, (momentum, training) in zip(bns, saved):
        m.momentum = momentum
        m.train(training)
        c = m.num_features
        m.weight.copy_(0.5 + torch.rand(c, generator=gen))
        m.bias.copy_(0.1 * torch.randn(c, generator=gen))
        m.running_mean.mul_(0.8 + 0.45 * torch.rand(c, generator=gen)).add_(
            0.05 * torch.randn(c, generator=gen)
        )
        m.running_var.mul_(0.8 + 0.45 * torch.rand(c, generator=gen)).add_(1e-3)
        m.num_batches_tracked.fill_(int(torch.randint(1, 1000, (1,), generator=gen)))


def batchnorm_sample_counts(model: nn.Module, run) -> dict[str, int]:
    """Number of values per channel (N*H*W) each BatchNorm saw during `run(model)`.

    Needed to compare running variances: torch updates them with the unbiased batch variance
    (factor n/(n-1)), Flax with the biased one.
    """
    counts: dict[str, int] = {}
    hooks = []
    for name, m in model.named_modules():
        if isinstance(m, nn.BatchNorm2d):

            def hook(mod, inputs, output, name=name):
                x = inputs[0]
                counts[name] = x.numel() // x.shape[1]

            hooks.append(m.register_forward_hook(hook))
    try:
        run(model)
    finally:
        for h in hooks:
            h.remove()
    return counts


def to_nchw(x):
    """numpy NHWC -> torch NCHW float32."""
    return torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().float()


def to_nhwc(t):
    """torch NCHW -> numpy NHWC."""
    return t.detach().permute(0, 2, 3, 1).numpy()
