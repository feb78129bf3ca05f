"""GroupNorm ResNet visual encoder (PIRLNav / habitat-baselines style), written in plain torch.

    rgb uint8 (N, H, W, 3)
      -> float in [0, 1], channels first, optional average-pool downsampling
      -> augmentation (training only): colour jitter + small random shifts
      -> RunningMeanAndVar input normalisation
      -> GroupNorm ResNet backbone (BasicBlock or Bottleneck)
      -> 3x3 conv compression (to about `compression_flat_size` numbers) + GroupNorm + ReLU
      -> flatten -> Linear(output_size) + ReLU

torchvision does not import beside the CPU torch build used here, so the augmentations are
implemented directly on tensors.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

# name -> (block, blocks per stage). `layers` in the config can override the stage list.
BACKBONES: dict[str, tuple[str, tuple[int, ...]]] = {
    "resnet10": ("basic", (1, 1, 1, 1)),
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
}


def _group_norm(groups: int, channels: int) -> nn.GroupNorm:
    if channels % groups != 0:
        raise ValueError(
            f"GroupNorm: {channels} channels are not divisible by groups={groups}; "
            f"choose policy.visual.groups dividing every stage width (base_planes * 2^k)"
        )
    return nn.GroupNorm(groups, channels)


def conv3x3(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, groups: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv3x3(inplanes, planes, stride)
        self.gn1 = _group_norm(groups, planes)
        self.conv2 = conv3x3(planes, planes)
        self.gn2 = _group_norm(groups, planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(conv1x1(inplanes, planes, stride), _group_norm(groups, planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.gn1(self.conv1(x)), inplace=True)
        out = self.gn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, groups: int, stride: int = 1):
        super().__init__()
        out_planes = planes * self.expansion
        self.conv1 = conv1x1(inplanes, planes)
        self.gn1 = _group_norm(groups, planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.gn2 = _group_norm(groups, planes)
        self.conv3 = conv1x1(planes, out_planes)
        self.gn3 = _group_norm(groups, out_planes)
        self.downsample = None
        if stride != 1 or inplanes != out_planes:
            self.downsample = nn.Sequential(conv1x1(inplanes, out_planes, stride), _group_norm(groups, out_planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.gn1(self.conv1(x)), inplace=True)
        out = F.relu(self.gn2(self.conv2(out)), inplace=True)
        out = self.gn3(self.conv3(out))
        return F.relu(out + identity, inplace=True)


class GroupNormResNet(nn.Module):
    """ResNet with GroupNorm. Stage k has width base_planes * 2^k (times the block expansion);
    the first stage keeps the resolution, every further stage halves it."""

    def __init__(
        self,
        in_channels: int,
        base_planes: int,
        groups: int,
        block: str,
        layers: tuple[int, ...] | list[int],
        stem_kernel: int = 7,
        stem_stride: int = 2,
        stem_pool: bool = True,
    ):
        super().__init__()
        blocks = {"basic": BasicBlock, "bottleneck": Bottleneck}
        if block not in blocks:
            raise ValueError(f"unknown ResNet block {block!r}; use one of {sorted(blocks)}")
        if not layers or any(int(n) < 1 for n in layers):
            raise ValueError(f"ResNet layers must be a non-empty list of positive ints, got {list(layers)}")
        block_cls = blocks[block]
        stem = [
            nn.Conv2d(in_channels, base_planes, stem_kernel, stride=stem_stride, padding=stem_kernel // 2, bias=False),
            _group_norm(groups, base_planes),
            nn.ReLU(inplace=True),
        ]
        if stem_pool:
            stem.append(nn.MaxPool2d(3, stride=2, padding=1))
        self.stem = nn.Sequential(*stem)

        inplanes = base_planes
        stages = []
        for k, n_blocks in enumerate(layers):
            planes = base_planes * 2**k
            stride = 1 if k == 0 else 2
            stage = []
            for i in range(int(n_blocks)):
                stage.append(block_cls(inplanes, planes, groups, stride if i == 0 else 1))
                inplanes = planes * block_cls.expansion
            stages.append(nn.Sequential(*stage))
        self.stages = nn.Sequential(*stages)
        self.final_channels = inplanes

        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


class RunningMeanAndVar(nn.Module):
    """Per-channel input normalisation with statistics accumulated over training batches
    (Chan et al. parallel variance update, as habitat-baselines). Frozen in eval mode."""

    def __init__(self, n_channels: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(1, n_channels, 1, 1))
        self.register_buffer("var", torch.zeros(1, n_channels, 1, 1))
        self.register_buffer("count", torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            with torch.no_grad():
                flat = x.detach().transpose(0, 1).reshape(x.size(1), -1).float()
                new_mean = flat.mean(-1).view(1, -1, 1, 1)
                new_var = flat.var(-1, unbiased=False).view(1, -1, 1, 1)
                n_new = torch.tensor(float(x.size(0)), device=x.device)
                total = self.count + n_new
                delta = new_mean - self.mean
                m2 = self.var * self.count + new_var * n_new + delta.pow(2) * self.count * n_new / total
                self.mean.copy_(self.mean + delta * n_new / total)
                self.var.copy_(m2 / total)
                self.count.copy_(total)
        inv_std = torch.rsqrt(torch.clamp(self.var, min=1e-2))
        return (x - self.mean) * inv_std


class ColorJitterShift(nn.Module):
    """PIRLNav's "jitter+shift" augmentation on float images (N, 3, H, W) in [0, 1].

    Colour jitter: brightness, contrast and saturation factors uniform in [1 - s, 1 + s] and a
    hue rotation uniform in [-hue, hue] (fraction of a turn, rotated in YIQ space), each drawn
    per image, applied in the order brightness, contrast, saturation, hue.
    Shift: replicate-pad by `shift` pixels and crop back at a random integer offset per image.
    Randomness comes from torch's global generator (seed it with torch.manual_seed)."""

    _RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])

    def __init__(self, brightness: float = 0.4, contrast: float = 0.4, saturation: float = 0.4,
                 hue: float = 0.1, shift: int = 4):
        super().__init__()
        for name, v in dict(brightness=brightness, contrast=contrast, saturation=saturation).items():
            if not 0.0 <= v < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {v}")
        if not 0.0 <= hue <= 0.5:
            raise ValueError(f"augment.hue must be in [0, 0.5], got {hue}")
        if shift < 0:
            raise ValueError(f"augment.shift must be >= 0 pixels, got {shift}")
        self.brightness, self.contrast, self.saturation, self.hue, self.shift = (
            brightness, contrast, saturation, hue, int(shift))
        self.register_buffer("rgb2yiq", self._RGB2YIQ.clone(), persistent=False)
        self.register_buffer("yiq2rgb", torch.linalg.inv(self._RGB2YIQ), persistent=False)

    def _factor(self, n: int, s: float, x: torch.Tensor) -> torch.Tensor:
        return (1.0 + (torch.rand(n, 1, 1, 1) * 2 - 1) * s).to(x)

    def jitter(self, x: torch.Tensor) -> torch.Tensor:
        # x' = clamp(m + (x - m) * f, 0, 1) per step, computed in place on one new tensor (the
        # same float operations in the same order: a frame batch is tens of MB, and every
        # fresh tensor of that size costs its page faults)
        n = x.size(0)
        gray_w = self.rgb2yiq[0].view(1, 3, 1, 1)
        if self.brightness > 0:
            x = x.mul(self._factor(n, self.brightness, x)).clamp_(0, 1)
        if self.contrast > 0:
            mean = (x * gray_w).sum(1, keepdim=True).mean((2, 3), keepdim=True)
            x = x.sub(mean).mul_(self._factor(n, self.contrast, x)).add_(mean).clamp_(0, 1)
        if self.saturation > 0:
            gray = (x * gray_w).sum(1, keepdim=True)
            x = x.sub(gray).mul_(self._factor(n, self.saturation, x)).add_(gray).clamp_(0, 1)
        if self.hue > 0:
            theta = ((torch.rand(n) * 2 - 1) * self.hue * 2 * math.pi).to(x)
            cos, sin = theta.cos(), theta.sin()
            rot = torch.zeros(n, 3, 3, dtype=x.dtype, device=x.device)
            rot[:, 0, 0] = 1
            rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
            m = self.yiq2rgb.to(x) @ rot @ self.rgb2yiq.to(x)  # (n, 3, 3)
            x = torch.einsum("nij,njhw->nihw", m, x).clamp(0, 1)
        return x

    def random_shift(self, x: torch.Tensor) -> torch.Tensor:
        p = self.shift
        if p == 0:
            return x
        n, c, h, w = x.shape
        padded = F.pad(x, (p, p, p, p), mode="replicate")
        dy = torch.randint(0, 2 * p + 1, (n,)).to(x.device)
        dx = torch.randint(0, 2 * p + 1, (n,)).to(x.device)
        rows = (dy[:, None] + torch.arange(h, device=x.device)[None]).view(n, 1, h, 1).expand(n, c, h, w + 2 * p)
        padded = padded.gather(2, rows)
        cols = (dx[:, None] + torch.arange(w, device=x.device)[None]).view(n, 1, 1, w).expand(n, c, h, w)
        return padded.gather(3, cols)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.random_shift(self.jitter(x))


class ResNetEncoder(nn.Module):
    """rgb uint8 (N, H, W, 3) -> visual features (N, output_size)."""

    def __init__(
        self,
        image_size: tuple[int, int] | list[int],
        backbone: str = "resnet50",
        layers: list[int] | None = None,
        base_planes: int = 32,
        groups: int = 16,
        stem_kernel: int = 7,
        stem_stride: int = 2,
        stem_pool: bool = True,
        downsample: int = 1,
        compression_flat_size: int = 2048,
        output_size: int = 512,
        normalize_inputs: bool = True,
        augment: dict | None = None,
    ):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"unknown policy.visual.backbone {backbone!r}; use one of {sorted(BACKBONES)}")
        if len(image_size) != 2 or min(image_size) < 1:
            raise ValueError(f"image_size must be [height, width], got {list(image_size)}")
        if downsample < 1:
            raise ValueError(f"policy.visual.downsample must be an integer >= 1, got {downsample}")
        block, default_layers = BACKBONES[backbone]
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.downsample = int(downsample)
        self.augment = ColorJitterShift(**augment) if augment else None
        self.normalize = RunningMeanAndVar(3) if normalize_inputs else nn.Identity()
        self.backbone = GroupNormResNet(3, base_planes, groups, block, layers or default_layers,
                                        stem_kernel, stem_stride, stem_pool)

        h, w = self.image_size[0] // self.downsample, self.image_size[1] // self.downsample
        if h < 1 or w < 1:
            raise ValueError(f"downsample={downsample} leaves no pixels of image_size {list(image_size)}")
        with torch.no_grad():
            fh, fw = self.backbone(torch.zeros(1, 3, h, w)).shape[-2:]
        compression_channels = max(1, round(compression_flat_size / (fh * fw)))
        # GroupNorm(1, C) normalises the compressed map whatever its width (habitat-baselines).
        self.compression = nn.Sequential(
            conv3x3(self.backbone.final_channels, compression_channels),
            nn.GroupNorm(1, compression_channels),
            nn.ReLU(inplace=True),
        )
        self.feature_map_shape = (compression_channels, int(fh), int(fw))
        self.fc = nn.Linear(compression_channels * fh * fw, output_size)
        self.output_size = output_size

    def preprocess(self, rgb: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float (N, 3, h, w) in [0, 1], augmented in training mode."""
        if rgb.dim() != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be (N, H, W, 3), got shape {tuple(rgb.shape)}")
        if tuple(rgb.shape[1:3]) != self.image_size:
            raise ValueError(
                f"rgb frames are {tuple(rgb.shape[1:3])} but the encoder was built for image_size "
                f"{list(self.image_size)}; set policy.image_size to the sim.image_size used for the demos")
        x = rgb.permute(0, 3, 1, 2).float() / 255.0
        if self.downsample > 1:
            x = F.avg_pool2d(x, self.downsample)
        if self.training and self.augment is not None:
            # channels-first in memory: the jitter's per-image ops run ~2x faster than on the
            # permuted (channels-last) view, with the same values (the shift's output is
            # contiguous either way, so the convolutions see what they saw before)
            x = self.augment(x.contiguous())
        return x

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = self.normalize(self.preprocess(rgb))
        x = self.compression(self.backbone(x))
        return F.relu(self.fc(x.flatten(1)), inplace=True)
