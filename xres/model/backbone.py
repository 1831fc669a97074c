"""ResNet + FPN feature extractors under their official names, with official weight names.

``resnet18fpn_3_256_4`` (XRCNet) and ``resnet101fpn_3_256_4``: ResNet truncated after layer3,
1x1 lateral convs (``inner_block_list``, top-down from layer3), bilinear (align_corners=True)
top-down merge, a 3x3 conv on the layer3 level (``coarse_layer_block``, 1/16) and on the layer1
level (``fine_layer_block``, 1/4).

``resnet101fpn_3_1024_4`` (DualRC-Net): the raw layer3 output is the coarse map (1024 ch); two
1x1 laterals (layer2, layer1) and one 3x3 conv on the merged fine level (``last_layer_block``).

Weight names follow the official ``FeatureExtraction``: ``extractor_list.0`` is
``Sequential(conv1, bn1, relu, maxpool, layer1)``, ``extractor_list.1`` is ``Sequential(layer2)``,
``extractor_list.2`` is ``Sequential(layer3)``; inside, torchvision's block naming.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from xres.errors import XresError


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(inplanes, planes * self.expansion, stride)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """torchvision's ResNet v1.5 bottleneck: the stride sits on the 3x3 conv."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(inplanes, planes * self.expansion, stride)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


def _downsample(inplanes: int, outplanes: int, stride: int) -> nn.Module | None:
    if stride == 1 and inplanes == outplanes:
        return None
    return nn.Sequential(nn.Conv2d(inplanes, outplanes, 1, stride, bias=False),
                         nn.BatchNorm2d(outplanes))


def _layer(block, inplanes: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [block(inplanes, planes, stride)]
    layers += [block(planes * block.expansion, planes) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


# name -> (block, blocks per layer1..3, FPN channels, layout)
BACKBONES = {
    "resnet18fpn_3_256_4": (BasicBlock, (2, 2, 2), 256, "fine_coarse"),
    "resnet101fpn_3_256_4": (Bottleneck, (3, 4, 23), 256, "fine_coarse"),
    "resnet101fpn_3_1024_4": (Bottleneck, (3, 4, 23), 1024, "last_layer"),
}


class FeatureExtraction(nn.Module):
    """ResNet (to layer3) + FPN. ``forward(image) -> (fine, coarse)``, not normalised."""

    def __init__(self, backbone: str = "resnet18fpn_3_256_4"):
        super().__init__()
        if backbone not in BACKBONES:
            raise XresError(f"unknown backbone {backbone!r}: not in {{{', '.join(BACKBONES)}}}")
        block, blocks, out_ch, layout = BACKBONES[backbone]
        self.backbone = backbone
        self.layout = layout
        stem = [nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
                nn.MaxPool2d(3, 2, 1)]
        widths = [64 * block.expansion, 128 * block.expansion, 256 * block.expansion]
        self.extractor_list = nn.ModuleList([
            nn.Sequential(*stem, _layer(block, 64, 64, blocks[0], 1)),
            nn.Sequential(_layer(block, widths[0], 128, blocks[1], 2)),
            nn.Sequential(_layer(block, widths[1], 256, blocks[2], 2)),
        ])
        top_down = widths[::-1]  # layer3, layer2, layer1
        if layout == "fine_coarse":
            self.inner_block_list = nn.ModuleList(nn.Conv2d(c, out_ch, 1) for c in top_down)
            self.coarse_layer_block = nn.Conv2d(out_ch, out_ch, 3, padding=1)
            self.fine_layer_block = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        else:
            self.inner_block_list = nn.ModuleList(nn.Conv2d(c, out_ch, 1) for c in top_down[1:])
            self.last_layer_block = nn.Conv2d(out_ch, out_ch, 3, padding=1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        levels = []  # layer1, layer2, layer3 outputs
        x = image
        for extractor in self.extractor_list:
            x = extractor(x)
            levels.append(x)
        levels.reverse()  # top-down: layer3 first
        del x
        if self.layout == "fine_coarse":
            top = self.inner_block_list[0](levels[0])
            merged = top
            for lateral, level in zip(self.inner_block_list[1:], levels[1:]):
                merged = _merge(lateral(level), merged)
            coarse = self.coarse_layer_block(top)
            return self.fine_layer_block(merged), coarse
        merged = levels[0]
        for lateral, level in zip(self.inner_block_list, levels[1:]):
            merged = _merge(lateral(level), merged)
        return self.last_layer_block(merged), levels[0]


def _merge(lateral: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """lateral + bilinear up-sampling of the level above (in place when no grad is needed,
    which saves one full-size map at the fine level)."""
    up = F.interpolate(upper, size=lateral.shape[-2:], mode="bilinear", align_corners=True)
    if torch.is_grad_enabled():
        return lateral + up
    return lateral.add_(up)
