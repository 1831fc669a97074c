"""Soft mutual matching (parameter-free) and neighbourhood consensus (4D convolutions)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

MUTUAL_EPS = 1e-5


def mutual_matching(corr: torch.Tensor) -> torch.Tensor:
    """Soft mutual nearest-neighbour filtering of a 4D correlation.

    Each cell is multiplied by its ratio to the max over all A cells (for its B cell) and to
    the max over all B cells (for its A cell): ``c * ((c / max_A) * (c / max_B))``.

    Args:
        corr: (B, 1, hA, wA, hB, wB).
    """
    b, _, ha, wa, hb, wb = corr.shape
    by_b = corr.view(b, ha * wa, hb, wb)
    by_a = corr.view(b, ha, wa, hb * wb)
    ratio_b = by_b / (by_b.max(dim=1, keepdim=True).values + MUTUAL_EPS)
    ratio_a = by_a / (by_a.max(dim=3, keepdim=True).values + MUTUAL_EPS)
    # the bracket keeps the product symmetric in A and B, as in the official code
    return corr * (ratio_a.view_as(corr) * ratio_b.view_as(corr))


def swap_ab(corr: torch.Tensor) -> torch.Tensor:
    """(B, C, hA, wA, hB, wB) -> (B, C, hB, wB, hA, wA)."""
    return corr.permute(0, 1, 4, 5, 2, 3)


class Conv4d(nn.Module):
    """4D convolution with zero padding that keeps the size (odd kernels, stride 1).

    The weight is stored PRE-PERMUTED as in the official checkpoints: shape
    ``(k, out, in, k, k, k)``, the first kernel axis in front. The first spatial axis is
    convolved as a sum of 3D convolutions over its kernel offsets.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool = True):
        super().__init__()
        k = kernel_size
        self.kernel_size = k
        self.weight = nn.Parameter(torch.empty(k, out_channels, in_channels, k, k, k))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * k**4
        nn.init.uniform_(self.weight, -(fan_in**-0.5), fan_in**-0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w, d, t = x.shape
        k = self.kernel_size
        pad = k // 2
        padded = F.pad(x, (0, 0, 0, 0, 0, 0, pad, pad))  # zero-pad the first spatial axis
        out = None
        for p in range(k):
            # slices i+p of the padded axis, all i at once, as a batch of 3D volumes
            part = padded[:, :, p : p + h].permute(0, 2, 1, 3, 4, 5).reshape(b * h, c, w, d, t)
            y = F.conv3d(part, self.weight[p], bias=self.bias if p == pad else None, padding=pad)
            out = y if out is None else out + y
        return out.view(b, h, -1, w, d, t).permute(0, 2, 1, 3, 4, 5)


class NeighConsensus(nn.Module):
    """Learned neighbourhood consensus (Conv4d + ReLU stack), applied symmetrically:
    ``conv(C) + swap(conv(swap(C)))``. Weight names ``conv.0``, ``conv.2``, ... as official."""

    def __init__(self, kernel_sizes=(3, 3), channels=(16, 1)):
        super().__init__()
        layers: list[nn.Module] = []
        ch_in = 1
        for k, ch_out in zip(kernel_sizes, channels):
            layers += [Conv4d(ch_in, ch_out, k), nn.ReLU(inplace=True)]
            ch_in = ch_out
        self.conv = nn.Sequential(*layers)

    def forward(self, corr: torch.Tensor) -> torch.Tensor:
        return self.conv(corr) + swap_ab(self.conv(swap_ab(corr)))
