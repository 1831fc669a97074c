"""Stage 1 of matching a pair: both images resized and through the backbone.

images (native, uint8 RGB) -> resize (longer side = resolution, sides floored to multiples
of 16, :mod:`xres.model.resize`) -> backbone -> L2-normalised fine (1/4) and coarse (1/16)
features of each image, checked to be finite. :func:`xres.model.matcher.match_pair` and
``xres heatmap`` start here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from xres.errors import XresError
from xres.model.resize import to_network_input
from xres.model.xrcnet import XRCNet


@dataclass
class PairFeatures:
    """Both images' features at one resolution.

    Attributes:
        fine_A, fine_B: fine (1/4) features, (1, C, hf, wf) tensors or as a search laid them
            out (``xres.model.fast.FineGrid``).
        coarse_A, coarse_B: coarse (1/16) features, (1, C, h, w).
        fine_shape_A, fine_shape_B: (hf, wf) of the fine maps.
        resized_A, resized_B: (height, width) of the network inputs.
    """

    fine_A: Any
    fine_B: Any
    coarse_A: torch.Tensor
    coarse_B: torch.Tensor
    fine_shape_A: tuple[int, int]
    fine_shape_B: tuple[int, int]
    resized_A: tuple[int, int]
    resized_B: tuple[int, int]

    def replace(self, **changes: Any) -> PairFeatures:
        """A copy with some fields changed (the same features on another device, in fp16)."""
        return dataclasses.replace(self, **changes)


def pair_features(
    model: XRCNet,
    image_A: np.ndarray,
    image_B: np.ndarray,
    resolution: int,
    device: torch.device | str = "cpu",
    layout: Callable[[torch.Tensor], Any] | None = None,
) -> PairFeatures:
    """Resize both images (longer side ``resolution``) and run the backbone on ``device``.

    Args:
        layout: applied to each fine map as soon as it exists (``FastSearch.layout`` stores
            it cell by cell, so the raw map is freed before the next image's pass).

    Raises:
        XresError: the network gave NaN or infinite features (damaged weights).
    """
    model.FeatureExtraction.to(device)
    x_A = to_network_input(image_A, resolution, device)
    x_B = to_network_input(image_B, resolution, device)
    fine_A, coarse_A, shape_A = _image_features(model, x_A, resolution, layout)
    fine_B, coarse_B, shape_B = _image_features(model, x_B, resolution, layout)
    return PairFeatures(
        fine_A,
        fine_B,
        coarse_A,
        coarse_B,
        shape_A,
        shape_B,
        tuple(x_A.shape[-2:]),
        tuple(x_B.shape[-2:]),
    )


def _image_features(model: XRCNet, x: torch.Tensor, resolution: int, layout):
    fine, coarse = model.features(x)
    if not (bool(torch.isfinite(coarse).all()) and bool(torch.isfinite(fine).all())):
        # NaN/inf would make every later argmax meaningless (or an IndexError)
        raise XresError(
            f"the network gave non-finite (NaN or infinite) features at "
            f"{resolution} px; the checkpoint's weights are damaged or do "
            f"not fit this input"
        )
    shape = tuple(fine.shape[-2:])
    return (fine if layout is None else layout(fine)), coarse, shape
