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


@dataclass
class ImageFeatures:
    """One image's features at one resolution, computed once and used in every pair the
    image is in (HPatches: image 1 of a sequence is in five pairs; InLoc: a query against
    its cutouts).

    Attributes:
        fine: the fine map as the search ``layout`` laid it out; coarse: (1, C, h, w);
        fine_shape: (hf, wf); resized: (height, width) of the network input;
        resolution, layout_name: what they were computed for (``match_pair`` checks them).
    """

    fine: Any
    coarse: torch.Tensor
    fine_shape: tuple[int, int]
    resized: tuple[int, int]
    resolution: int
    layout_name: str

    def check(self, resolution: int, layout_name: str) -> None:
        """Refuse features made for another resolution or search."""
        if (self.resolution, self.layout_name) != (int(resolution), layout_name):
            raise ValueError(
                f"features of {self.resolution} px ({self.layout_name} path) given to a match "
                f"at {resolution} px ({layout_name} path); extract them at the match's settings"
            )


def image_features(
    model: XRCNet,
    image: np.ndarray | torch.Tensor,
    resolution: int,
    device: torch.device | str = "cpu",
    layout: Callable[[torch.Tensor], Any] | None = None,
    layout_name: str = "fast",
) -> ImageFeatures:
    """One image resized (longer side ``resolution``) and through the backbone on ``device``.
    ``image`` is uint8 RGB, or its network input already (made ahead by a loader thread).

    Raises:
        XresError: the network gave NaN or infinite features (damaged weights).
    """
    x = image if isinstance(image, torch.Tensor) else to_network_input(image, resolution, device)
    fine, coarse, shape = _image_features(model, x, resolution, layout)
    return ImageFeatures(fine, coarse, shape, tuple(x.shape[-2:]), int(resolution), layout_name)


def pair_features(
    model: XRCNet,
    image_A: np.ndarray,
    image_B: np.ndarray,
    resolution: int,
    device: torch.device | str = "cpu",
    layout: Callable[[torch.Tensor], Any] | None = None,
    layout_name: str = "fast",
    given_A: ImageFeatures | None = None,
    given_B: ImageFeatures | None = None,
) -> PairFeatures:
    """Resize both images (longer side ``resolution``) and run the backbone on ``device``;
    an image whose features are ``given`` (made by :func:`image_features` for the same
    resolution and layout) is not run again.

    Args:
        layout: applied to each fine map as soon as it exists (``FastSearch.layout`` stores
            it cell by cell, so the raw map is freed before the next image's pass).

    Raises:
        XresError: the network gave NaN or infinite features (damaged weights).
    """
    model.FeatureExtraction.to(device)
    A = given_A or image_features(model, image_A, resolution, device, layout, layout_name)
    B = given_B or image_features(model, image_B, resolution, device, layout, layout_name)
    for one in (A, B):
        one.check(resolution, layout_name)
    return PairFeatures(
        A.fine, B.fine, A.coarse, B.coarse, A.fine_shape, B.fine_shape, A.resized, B.resized
    )


def _image_features(model: XRCNet, x: torch.Tensor, resolution: int, layout):
    fine, coarse = model.features(x)
    if not (_all_finite(coarse) and _all_finite(fine)):
        # NaN/inf would make every later argmax meaningless (or an IndexError)
        raise XresError(
            f"the network gave non-finite (NaN or infinite) features at "
            f"{resolution} px; the checkpoint's weights are damaged or do "
            f"not fit this input"
        )
    shape = tuple(fine.shape[-2:])
    return (fine if layout is None else layout(fine)), coarse, shape


def _all_finite(features: torch.Tensor) -> bool:
    """Whether every value is finite, from one sum: the features are L2-normalised (each value
    in [-1, 1]), so the float32 sum of finite ones cannot overflow, and a NaN or infinity
    anywhere makes it non-finite. One read pass, where ``isfinite(x).all()`` writes a bool
    map of the whole size first (40x slower at 2400 px)."""
    return bool(torch.isfinite(features.sum(dtype=torch.float32)))
