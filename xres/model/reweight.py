"""DualRC re-weighting: the coarse correlation map of a query re-weights its fine correlation.

For a query at fine-grid position q (integer cell of the 1/4 map) in the source image:

1. coarse map: the 4D correlation sampled bilinearly at the query's coarse position ``q / 4``
   over the source axes (corner indices clamped to the grid; a query whose x or y is 0 is
   damped as in the official interpolator, to 0 when both are), giving one (hT, wT) map over
   the target's coarse cells; normalised to sum 1 (``/ (sum + 1e-15)``).
2. fine map: cosine similarity of the query's fine feature with every target fine feature.
3. product of the nearest-upsampled coarse map (each coarse cell covers ratio x ratio fine
   cells) and the fine map; its argmax is the match, its value the score.

Everything here is the straightforward dense reference; ``xres.model.fast`` computes the same
argmax and score without materialising what it does not need.
"""

from __future__ import annotations

import torch

ROW_EPS = 1e-15


def coarse_maps(
    corr: torch.Tensor, queries_fine: torch.Tensor, ratio: int, source_is_A: bool = True
) -> torch.Tensor:
    """Bilinear coarse maps of fine-grid queries, row-normalised.

    Args:
        corr: (1, 1, hA, wA, hB, wB) final 4D correlation.
        queries_fine: (N, 2) long, x y fine-grid cells in the source image.
        ratio: fine cells per coarse cell (4).
        source_is_A: queries in A (maps over B), else queries in B (maps over A).
    Returns:
        (N, hT, wT) float maps over the target's coarse cells, each summing to 1 (or all 0).
    """
    _, _, ha, wa, hb, wb = corr.shape
    if source_is_A:
        hs, ws, ht, wt = ha, wa, hb, wb
        table = corr.reshape(ha * wa, hb * wb)
    else:
        hs, ws, ht, wt = hb, wb, ha, wa
        table = corr.reshape(ha * wa, hb * wb).t()
    weights, cells = bilinear_corners(queries_fine, ratio, hs, ws)
    rows = table[cells.reshape(-1)].reshape(cells.shape[0], 4, ht * wt).float()
    maps = (rows * weights.unsqueeze(2)).sum(dim=1)
    return normalise_rows(maps).view(-1, ht, wt)


def bilinear_corners(
    queries_fine: torch.Tensor, ratio: int, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Corner cells and weights of the official bilinear sampler at ``q / ratio``.

    Returns:
        weights (N, 4) float32 and flat cell indices (N, 4) long, corner order
        (x0, y0), (x1, y0), (x0, y1), (x1, y1). Weights include the official damping of
        queries with a zero coordinate (factor = fraction of coordinates > 0).
    """
    pos = queries_fine.float() / ratio
    lower = torch.floor(pos).clamp(min=0)
    upper = torch.ceil(pos)
    upper = torch.minimum(upper, torch.tensor([width - 1.0, height - 1.0], device=pos.device))
    frac = pos - lower
    x0, y0, x1, y1 = lower[:, 0], lower[:, 1], upper[:, 0], upper[:, 1]
    wx1, wy1 = frac[:, 0], frac[:, 1]
    wx0, wy0 = 1 - wx1, 1 - wy1
    weights = torch.stack([wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1], dim=1)
    damping = (pos > 1e-10).float().mean(dim=1, keepdim=True)
    cells = torch.stack(
        [y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], dim=1
    ).long()
    return weights * damping, cells


def normalise_rows(maps: torch.Tensor) -> torch.Tensor:
    """Divide each row of (N, L) by its sum (+1e-15)."""
    return maps / (maps.sum(dim=1, keepdim=True) + ROW_EPS)


def fine_correlation(
    features_S: torch.Tensor, features_T: torch.Tensor, queries_fine: torch.Tensor
) -> torch.Tensor:
    """Cosine similarity of each query's fine feature with every target fine feature.

    Args:
        features_S: (1, C, HS, WS), features_T: (1, C, HT, WT), L2-normalised.
        queries_fine: (N, 2) long x y in the source fine grid.
    Returns:
        (N, HT * WT).
    """
    _, c, hs, ws = features_S.shape
    x = queries_fine[:, 0].clamp(max=ws - 1)
    y = queries_fine[:, 1].clamp(max=hs - 1)
    query_features = features_S.reshape(c, hs * ws)[:, y * ws + x]  # (C, N)
    return query_features.t() @ features_T.reshape(c, -1)


def reweighted_correlation(
    corr: torch.Tensor,
    features_S: torch.Tensor,
    features_T: torch.Tensor,
    queries_fine: torch.Tensor,
    ratio: int,
    source_is_A: bool = True,
) -> torch.Tensor:
    """The final DualRC map of each query over the target fine grid: (N, HT, WT)."""
    maps = coarse_maps(corr, queries_fine, ratio, source_is_A)
    up = maps.repeat_interleave(ratio, dim=1).repeat_interleave(ratio, dim=2)
    _, _, ht, wt = features_T.shape
    up = up[:, :ht, :wt]
    fine = fine_correlation(features_S, features_T, queries_fine).view(-1, ht, wt)
    return up * fine


def dense_best_matches(
    corr: torch.Tensor,
    features_S: torch.Tensor,
    features_T: torch.Tensor,
    queries_fine: torch.Tensor,
    ratio: int,
    source_is_A: bool = True,
    chunk: int = 1000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Argmax of the re-weighted map for each query (dense reference).

    Returns:
        matches (N, 2) long x y in the target fine grid, scores (N,) float.
    """
    wt = features_T.shape[3]
    matches, scores = [], []
    for start in range(0, queries_fine.shape[0], chunk):
        q = queries_fine[start : start + chunk]
        product = reweighted_correlation(corr, features_S, features_T, q, ratio, source_is_A)
        score, index = product.reshape(q.shape[0], -1).max(dim=1)
        matches.append(torch.stack([index % wt, index // wt], dim=1))
        scores.append(score)
    if not matches:
        empty = queries_fine.new_zeros((0, 2))
        return empty, features_T.new_zeros((0,))
    return torch.cat(matches), torch.cat(scores)
