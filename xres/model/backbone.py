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
from xres.model.pooling import MaxPool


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


def _downsample(inplanes: int, outplanes: int, stride: int) -> nn.Module | None:
    if stride == 1 and inplanes == outplanes:
        return None
    return nn.Sequential(
        nn.Conv2d(inplanes, outplanes, 1, stride, bias=False), nn.BatchNorm2d(outplanes)
    )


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
        stem = [
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            MaxPool(3, 2, 1),  # torch's, faster on the CPU (pooling.py)
        ]
        widths = [64 * block.expansion, 128 * block.expansion, 256 * block.expansion]
        self.extractor_list = nn.ModuleList(
            [
                nn.Sequential(*stem, _layer(block, 64, 64, blocks[0], 1)),
                nn.Sequential(_layer(block, widths[0], 128, blocks[1], 2)),
                nn.Sequential(_layer(block, widths[1], 256, blocks[2], 2)),
            ]
        )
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
                merged = _merge(conv_in_bands(lateral, level), merged)
            coarse = self.coarse_layer_block(top)
            del levels, top
            return conv_in_bands(self.fine_layer_block, merged), coarse
        merged = levels[0]
        for lateral, level in zip(self.inner_block_list, levels[1:]):
            merged = _merge(conv_in_bands(lateral, level), merged)
        return conv_in_bands(self.last_layer_block, merged), levels[0]


BAND_BYTES = 8 << 20  # output per band of ``conv_in_bands``


def conv_in_bands(conv: nn.Conv2d, x: torch.Tensor, band_bytes: int = BAND_BYTES) -> torch.Tensor:
    """``conv(x)`` for a stride-1 convolution, computed a band of rows at a time (inference
    only): the full-size map is the output alone, not also the convolution's working copies
    of input and output, which at the fine level are the largest tensors of the backbone.
    Each output row sees the same input rows and zero padding, so the numbers are the same."""
    _, _, h, w = x.shape
    rows = max(1, band_bytes // max(1, conv.out_channels * w * x.element_size()))
    if torch.is_grad_enabled() or rows >= h or conv.stride != (1, 1):
        return conv(x)
    pad_h, pad_w = conv.padding
    out = x.new_empty(x.shape[0], conv.out_channels, h, w)
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        lo, hi = r0 - pad_h, r1 + pad_h
        band = x[:, :, max(lo, 0) : min(hi, h)]
        if lo < 0 or hi > h:
            band = F.pad(band, (0, 0, max(0, -lo), max(0, hi - h)))
        out[:, :, r0:r1] = F.conv2d(band, conv.weight, conv.bias, padding=(0, pad_w))
    return out


def _merge(lateral: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """lateral + bilinear up-sampling of the level above (in place when no grad is needed,
    which saves the full-size up-sampled map at the fine level)."""
    size = lateral.shape[-2:]
    if torch.is_grad_enabled():
        return lateral + F.interpolate(upper, size=size, mode="bilinear", align_corners=True)
    # a few channels at a time: each channel is up-sampled alone, so the numbers are the same
    # (in whole multiples of 64 channels: on small maps the kernel vectorises over channels)
    step = BAND_BYTES // max(1, size[0] * size[1] * lateral.element_size())
    step = max(64, step // 64 * 64)
    for c0 in range(0, lateral.shape[1], step):
        lateral[:, c0 : c0 + step].add_(
            F.interpolate(upper[:, c0 : c0 + step], size=size, mode="bilinear", align_corners=True)
        )
    return lateral
