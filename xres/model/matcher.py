"""Two images -> matches, with an XRCNet model: the whole forward path for one pair.

images (native) -> resize -> features -> coarse 4D correlation -> mutual matching ->
queries -> DualRC re-weighting both ways -> mutual check -> top-N -> native pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xres.methods.base import Matches
from xres.model import extract, reweight
from xres.model.resize import to_network_input
from xres.model.xrcnet import XRCNet


@dataclass
class PairMatches:
    """Matches of one pair, in resized pixels and in native pixels."""

    matches_resized: np.ndarray  # (N, 4) xA yA xB yB
    scores: np.ndarray  # (N,)
    resized_A: tuple[int, int]  # (height, width)
    resized_B: tuple[int, int]
    native_A: tuple[int, int]
    native_B: tuple[int, int]

    def to_native(self) -> Matches:
        """x scaled by the width ratio, y by the height ratio, of each image."""
        m = self.matches_resized.astype(np.float64)
        sa = np.array([self.native_A[1] / self.resized_A[1], self.native_A[0] / self.resized_A[0]])
        sb = np.array([self.native_B[1] / self.resized_B[1], self.native_B[0] / self.resized_B[0]])
        return Matches(m[:, :2] * sa, m[:, 2:] * sb, self.scores.astype(np.float64))


@torch.no_grad()
def match_pair(model: XRCNet, image_A: np.ndarray, image_B: np.ndarray, resolution: int,
               top: int = 2000, selection: str = "partial",
               device: torch.device | str = "cpu", half: bool | None = None) -> PairMatches:
    """Match two uint8 RGB images at ``resolution`` (longer side) with the dense reference.

    ``half`` (default: on CUDA) computes the coarse correlation in fp16, as the official
    evaluation does; CPU stays fp32.
    """
    device = torch.device(device)
    if half is None:
        half = device.type == "cuda"
    cfg = model.config
    x_A = to_network_input(image_A, resolution, device)
    x_B = to_network_input(image_B, resolution, device)
    corr, fine_A, fine_B = model(x_A, x_B, half=half)

    def best(queries: torch.Tensor, source_is_A: bool):
        s, t = (fine_A, fine_B) if source_is_A else (fine_B, fine_A)
        return reweight.dense_best_matches(corr, s, t, queries.to(device), cfg.fine_coarse_ratio,
                                           source_is_A)

    queries = extract.select_queries(corr, tuple(fine_A.shape[-2:]), cfg.fine_coarse_ratio,
                                     selection).to(device)
    matches, scores = extract.mutual_matches(best, queries, top, cfg.fine_stride)
    return PairMatches(matches.cpu().numpy().astype(np.float32), scores.float().cpu().numpy(),
                       tuple(x_A.shape[-2:]), tuple(x_B.shape[-2:]),
                       tuple(image_A.shape[:2]), tuple(image_B.shape[:2]))
