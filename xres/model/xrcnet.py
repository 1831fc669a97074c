"""The XRCNet network: features of both images, coarse 4D correlation filtered by mutual
matching (and learned consensus when the checkpoint has it).

Its state-dict names are the official ones (``FeatureExtraction.*``, ``NeighConsensus.conv.*``).
"""

from __future__ import annotations

import torch
from torch import nn

from xres.config import ModelConfig
from xres.model.backbone import FeatureExtraction
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.mutual import NeighConsensus, mutual_matching


class XRCNet(nn.Module):
    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        config = ModelConfig() if config is None else config
        self.config = config
        self.FeatureExtraction = FeatureExtraction(config.backbone)
        if config.nc_learned:
            self.NeighConsensus = NeighConsensus(config.nc_kernel_sizes, config.nc_channels)
        else:
            self.NeighConsensus = None

    def features(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, 3, H, W) -> L2-normalised (fine 1/4, coarse 1/16) features."""
        fine, coarse = self.FeatureExtraction(image)
        inplace = not torch.is_grad_enabled()  # the raw maps are not needed after
        return l2_normalise(fine, inplace=inplace), l2_normalise(coarse, inplace=inplace)

    def filter_correlation(self, corr: torch.Tensor) -> torch.Tensor:
        """Mutual matching, consensus, mutual matching."""
        corr = mutual_matching(corr)
        if self.NeighConsensus is not None:
            corr = self.NeighConsensus(corr.to(self.NeighConsensus.conv[0].weight.dtype))
        return mutual_matching(corr)

    def forward(
        self, image_A: torch.Tensor, image_B: torch.Tensor, half: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (final 4D correlation, fine features A, fine features B)."""
        fine_A, coarse_A = self.features(image_A)
        fine_B, coarse_B = self.features(image_B)
        if half:  # fp16 correlation on CUDA, as the official evaluation
            coarse_A, coarse_B = coarse_A.half(), coarse_B.half()
        corr = self.filter_correlation(correlation_4d(coarse_A, coarse_B))
        return corr, fine_A, fine_B
