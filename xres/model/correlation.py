"""Feature normalisation and the dense 4D correlation of coarse features."""

from __future__ import annotations

import torch


def l2_normalise(features: torch.Tensor, eps: float = 1e-6, inplace: bool = False) -> torch.Tensor:
    """Unit-norm feature vectors per position: (B, C, H, W) / sqrt(sum_c f^2 + eps).

    ``inplace`` divides ``features`` itself (the same numbers, one full-size map less)."""
    norm = torch.sqrt(torch.sum(features * features, dim=1, keepdim=True) + eps)
    return features.div_(norm) if inplace else features / norm


def correlation_4d(
    features_A: torch.Tensor, features_B: torch.Tensor, out: torch.Tensor | None = None
) -> torch.Tensor:
    """Cosine similarities of every A position with every B position.

    Args:
        features_A: (B, C, hA, wA), features_B: (B, C, hB, wB), both L2-normalised.
        out: a contiguous tensor of B * hA * wA * hB * wB elements to write the product
            into (``xres.model.workspace``); the same product, the same bits.
    Returns:
        (B, 1, hA, wA, hB, wB): ``corr[b, 0, i, j, k, l] = <fA[:, i, j], fB[:, k, l]>``.
    """
    b, c, ha, wa = features_A.shape
    _, _, hb, wb = features_B.shape
    if out is not None:
        out = out.view(b, ha * wa, hb * wb)
    corr = torch.bmm(
        features_A.reshape(b, c, ha * wa).transpose(1, 2),
        features_B.reshape(b, c, hb * wb),
        out=out,
    )
    return corr.view(b, 1, ha, wa, hb, wb)
