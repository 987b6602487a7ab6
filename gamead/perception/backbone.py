"""Image backbone: ResNet-18/34/50 and an FPN, written here (SparseDrive's image side).

torchvision cannot be installed beside the CPU torch build, so the ResNet is written here with torchvision's parameter
names (`conv1`, `bn1`, `layer1.0.conv1`, ..., `layer2.0.downsample.0/1`). A torchvision or timm ImageNet checkpoint
(both use these names) therefore loads from a local file with `load_backbone_weights`; its `fc.*` classifier keys are
reported as unexpected and skipped.

SparseDrive-S: ResNet-50, input 256x704, FPN with 256 channels on C2-C5, strides 4/8/16/32, no extra levels.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from gamead.config import BackboneConfig
from gamead.device import memory_format_of
from gamead.outputs import ImageFeatures

IMAGENET_MEAN = (0.485, 0.456, 0.406)
"""Per-channel RGB mean of ImageNet for inputs in [0, 1] (what torchvision / timm weights expect)."""
IMAGENET_STD = (0.229, 0.224, 0.225)
"""Per-channel RGB standard deviation of ImageNet for inputs in [0, 1]."""

_BLOCKS = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)), 50: ("bottleneck", (3, 4, 6, 3))}
_STAGE_STRIDES = (4, 8, 16, 32)


def stage_strides(out_stages: Sequence[int]) -> tuple[int, ...]:
    """Pixel stride of each output level of the ResNet stages `out_stages` (1..4 = C2..C5)."""
    return tuple(_STAGE_STRIDES[s - 1] for s in out_stages)


class BasicBlock(nn.Module):
    """ResNet-18/34 block: two 3x3 convolutions and a shortcut."""

    expansion = 1

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_channels, channels * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """ResNet-50 block: 1x1, 3x3 (strided, torchvision's "v1.5"), 1x1 convolutions and a shortcut."""

    expansion = 4

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.conv3 = nn.Conv2d(channels, channels * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(channels * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_channels, channels * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


def _downsample(in_channels: int, out_channels: int, stride: int) -> nn.Sequential | None:
    """The projection shortcut `downsample.0` (1x1 conv) / `downsample.1` (BN), or None for an identity shortcut."""
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class ResNet(nn.Module):
    """ResNet trunk without the classifier; returns C2..C5 (strides 4, 8, 16, 32) for the requested stages."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        kind, counts = _BLOCKS[config.depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_channels = 64
        self.stage_channels: list[int] = []
        for i, count in enumerate(counts):
            channels = 64 * 2**i
            blocks = []
            for j in range(count):
                blocks.append(block(in_channels, channels, stride=2 if (j == 0 and i > 0) else 1))
                in_channels = channels * block.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            self.stage_channels.append(in_channels)
        self._init_weights()
        self._freeze()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _freeze(self) -> None:
        """Freeze the stem and the first `frozen_stages` stages; with frozen_bn also every BN's affine parameters."""
        frozen: list[nn.Module] = []
        if self.config.frozen_stages >= 0:
            frozen += [self.conv1, self.bn1]
        frozen += [getattr(self, f"layer{i}") for i in range(1, self.config.frozen_stages + 1)]
        for module in frozen:
            for p in module.parameters():
                p.requires_grad_(False)
        if self.config.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    for p in m.parameters():
                        p.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet:
        """Like nn.Module.train, but frozen BNs (and frozen stages) stay in eval mode."""
        super().train(mode)
        if mode and self.config.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        if mode and self.config.frozen_stages >= 0:
            self.bn1.eval()
            for i in range(1, self.config.frozen_stages + 1):
                getattr(self, f"layer{i}").eval()
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (B, 3, H, W) normalised -> one (B, C_s, H / stride, W / stride) per stage in config.out_stages."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outputs = []
        for i in range(1, max(self.config.out_stages) + 1):
            x = self._run_stage(getattr(self, f"layer{i}"), x)
            if i in self.config.out_stages:
                outputs.append(x)
        return outputs

    def _run_stage(self, stage: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        for block in stage:
            if self.config.grad_checkpoint and self.training and torch.is_grad_enabled():
                x = checkpoint(block, x, use_reentrant=False)
            else:
                x = block(x)
        return x


class FPN(nn.Module):
    """Feature pyramid: 1x1 lateral convs, nearest-neighbour top-down sum, 3x3 output convs; no extra levels."""

    def __init__(self, in_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:  # every conv here has one
                    nn.init.zeros_(m.bias)

    def forward(self, features: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """features: finest first, (B, C_i, H_i, W_i) -> the same number of (B, out_channels, H_i, W_i) maps."""
        if len(features) != len(self.lateral_convs):
            raise ValueError(f"FPN: expected {len(self.lateral_convs)} feature maps, got {len(features)}")
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, features)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:])
        return [conv(x) for conv, x in zip(self.fpn_convs, laterals)]


class ImageEncoder(nn.Module):
    """Multi-camera images -> multi-scale FPN features: ResNet trunk + FPN, cameras folded into the batch.

    The images take the memory layout of the first conv's weight: channels_last once `gamead.device.
    apply_channels_last` converted the weights (CUDA), plain contiguous otherwise (then the call copies nothing).

    Args:
        config: the ResNet's settings.
        embed_dim: output channels of every FPN level (C; 256 in the paper).
    """

    mean: torch.Tensor  # buffer (1, 3, 1, 1), ImageNet's channel means (not saved)
    std: torch.Tensor  # buffer (1, 3, 1, 1), ImageNet's channel standard deviations (not saved)

    def __init__(self, config: BackboneConfig, embed_dim: int) -> None:
        super().__init__()
        self.config = config
        self.backbone = ResNet(config)
        in_channels = [self.backbone.stage_channels[s - 1] for s in config.out_stages]
        self.neck = FPN(in_channels, embed_dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)  # (1, 3, 1, 1)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)  # (1, 3, 1, 1)

    def forward(self, images: torch.Tensor) -> ImageFeatures:
        """images (B, V, 3, H, W) RGB in [0, 1] -> ImageFeatures with levels (B, V, C, H / s, W / s)."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"ImageEncoder: expected images (B, V, 3, H, W), got {tuple(images.shape)}")
        b, v = images.shape[:2]
        x = images.flatten(0, 1)  # (B*V, 3, H, W)
        if self.config.normalize:
            x = (x - self.mean) / self.std
        x = x.contiguous(memory_format=memory_format_of(self.backbone.conv1.weight))  # NHWC where the weights are
        levels = self.neck(self.backbone(x))
        levels = [f.unflatten(0, (b, v)) for f in levels]  # (B, V, C, H_l, W_l)
        return ImageFeatures(levels=levels, strides=stage_strides(self.config.out_stages))


@dataclasses.dataclass
class LoadReport:
    """What `load_backbone_weights` did.

    Attributes:
        loaded: parameter / buffer names copied from the file.
        missing: names the model has but the file lacks (left at their initial values).
        unexpected: names in the file the model does not have (skipped), e.g. torchvision's `fc.weight`.
    """

    loaded: list[str]
    missing: list[str]
    unexpected: list[str]

    def summary(self) -> str:
        def head(names: list[str]) -> str:
            return ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")

        return (
            f"loaded {len(self.loaded)} tensors; missing {len(self.missing)} [{head(self.missing)}]; "
            f"unexpected {len(self.unexpected)} [{head(self.unexpected)}]"
        )


_STRIP_PREFIXES = ("module.", "backbone.", "img_backbone.", "model.")
_IGNORED_MISSING = ("num_batches_tracked",)


def _unwrap_state_dict(obj: object, path: str) -> dict[str, torch.Tensor]:
    """Accept a bare state dict or one nested under 'state_dict' / 'model'; strip DDP and wrapper prefixes."""
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: expected a state dict of tensors (optionally under 'state_dict' or 'model')")
    state = {}
    for name, value in obj.items():
        for prefix in _STRIP_PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix) :]
        state[name] = value
    return state


def load_backbone_weights(model: ResNet | ImageEncoder, path: str | os.PathLike, strict: bool = False) -> LoadReport:
    """Load a torchvision / timm ResNet checkpoint from a local file into `model`'s ResNet trunk.

    Names must match torchvision's (`conv1.weight`, `layer1.0.bn1.running_mean`, ...). A shape mismatch is an error
    naming the tensor. With `strict`, any missing key (other than BN's `num_batches_tracked`) is an error too;
    unexpected keys (the `fc` classifier) are always reported and skipped.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"load_backbone_weights: no such file {path!r}")
    trunk = model.backbone if isinstance(model, ImageEncoder) else model
    state = _unwrap_state_dict(torch.load(path, map_location="cpu", weights_only=True), path)
    own = trunk.state_dict()
    loaded, unexpected = [], []
    for name, value in state.items():
        if name not in own:
            unexpected.append(name)
            continue
        if own[name].shape != value.shape:
            raise ValueError(
                f"{path}: tensor {name!r} has shape {tuple(value.shape)}, the model expects {tuple(own[name].shape)} "
                f"(is the checkpoint a ResNet-{trunk.config.depth}?)"
            )
        loaded.append(name)
    missing = [n for n in own if n not in state and not n.endswith(_IGNORED_MISSING)]
    if strict and missing:
        raise ValueError(f"{path}: checkpoint lacks {len(missing)} tensors, first: {missing[:5]}")
    with torch.no_grad():
        for name in loaded:
            own[name].copy_(state[name])
    return LoadReport(loaded=loaded, missing=missing, unexpected=unexpected)
