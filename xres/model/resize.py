"""Resize and normalise an image for the network, as the official evaluation does.

RGB 0..255 -> /255 -> ImageNet mean/std -> bilinear resize (align_corners=False) so that the
longer side is ``resolution`` and each side is floored to a multiple of 16 (the coarse stride).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from xres.errors import XresError

STRIDE = 16  # image pixels per coarse cell
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resized_shape(
    height: int, width: int, resolution: int, multiple: int = STRIDE
) -> tuple[int, int]:
    """(height, width) after resizing the longer side to ``resolution``, each side floored to
    a multiple of ``multiple`` (16, the coarse stride, for XRCNet and SIFT; other matchers
    have their own)."""
    scale = resolution / max(height, width)
    h = int(np.floor(height * scale / multiple)) * multiple
    w = int(np.floor(width * scale / multiple)) * multiple
    if h < multiple or w < multiple:
        raise XresError(
            f"resolution {resolution} is too small for a {width}x{height} image: each side "
            f"must reach at least {multiple} px after resizing (try "
            f"{min_resolution(height, width, multiple)} or more)"
        )
    return h, w


def min_resolution(height: int, width: int, multiple: int = STRIDE) -> int:
    """The smallest resolution whose resized image has both sides >= ``multiple`` px."""
    return int(np.ceil(multiple * max(height, width) / min(height, width)))


def round_resolution(resolution: int) -> int:
    """Resolutions are multiples of 16 (the longer side is floored like every side)."""
    return int(resolution) // STRIDE * STRIDE


def to_network_input(
    image: np.ndarray, resolution: int, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """uint8 RGB (H, W, 3) -> normalised, resized float32 tensor (1, 3, h, w)."""
    height, width = image.shape[:2]
    h, w = resized_shape(height, width, resolution)
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    x = x.permute(2, 0, 1).unsqueeze(0).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    x = (x - mean) / std
    return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
