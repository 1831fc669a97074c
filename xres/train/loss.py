"""The strong (sparse ground-truth) loss of DualRC-Net / XRCNet.

For each ground-truth correspondence (query q in the source S, point p in the target T):

- target: ``p`` in target fine-grid coordinates ``u = p / 4 - 0.5`` (the cell-centre
  convention of the match extraction); its 4 nearest fine cells weighted bilinearly (lower
  corner clamped to 0, upper to the last cell, weights added), then a 3x3 Gaussian
  ``[[1,2,1],[2,4,2],[1,2,1]] / 16`` with zero padding (the official ``gauss_size`` 3,
  ``mode`` 1). Away from the border it sums to 1.
- prediction: the re-weighted correlation of the query over the target fine grid
  (:func:`xres.model.reweight.reweighted_correlation`): the coarse map bilinearly sampled at
  the query and normalised per row to sum 1, nearest-upsampled, times the fine cosine map.
  The query is the fine cell that contains q, sampled exactly as the evaluation samples it
  (the official code takes ``round(q / 4)`` for the fine feature and ``q / 16`` for the
  coarse map, half a cell away from the cell-centre convention of its own evaluation).
- ``meanfnorm`` loss: per query the L2 norm of (prediction - target) over the target grid,
  averaged over the pair's queries; both directions (S = A, T = B and back) summed; mean over
  the batch. The official orthogonal and weak terms are off in its XRCNet config
  (``weight_loss`` [0, 1, 0], loss ``meanfnorm``) and not implemented.

An optional term that is not the official one (``contrast`` > 0, xres's demo model): the
cross-entropy of the softmax of the query's fine cosines over the whole target grid
(temperature ``CONTRAST_TEMPERATURE``) against the same target distribution. Why: the
``meanfnorm`` prediction is the coarse probability times the cosine, and with a flat coarse
stage a coarse probability is about 1 / (coarse cells), so the loss is mostly the target's
own norm; on a cosine its gradient is a push down of the same weak size at every position
(the coarse value squared) and a push up at the target: a weak contrast, which features
that are all alike already nearly satisfy (measured values: docs/training.md section 9).
A second optional term
(``coarse_contrast`` > 0) is the cross-entropy of the query's normalised coarse map against
the target summed per coarse cell: measured on the demo model, the maps' largest value is
about 1 / (coarse cells), a flat coarse stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from xres.model.reweight import coarse_maps, fine_correlation, reweighted_correlation

CONTRAST_TEMPERATURE = 0.05  # default: cosines / 0.05, a softmax that separates cosines 0.1 apart


@dataclass(frozen=True)
class LossTerms:
    """The weights of the terms added to the official loss (all 0: the official loss)."""

    fine_contrast: float = 0.0  # weight of the fine contrast term (``contrast_loss``)
    temperature: float = CONTRAST_TEMPERATURE  # its softmax's
    coarse_contrast: float = 0.0  # weight of the coarse one (``coarse_contrast_loss``)


OFFICIAL = LossTerms()
GAUSS_3 = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]]) / 16.0


def bilinear_target(points: torch.Tensor, height: int, width: int, stride: int = 4) -> torch.Tensor:
    """4-nearest-cell bilinear weights of target pixels on the fine grid.

    Args:
        points: (N, 2) float x y pixels in the target image.
        height, width: fine-grid size; stride: pixels per fine cell.
    Returns:
        (N, height, width), each map summing to 1.
    """
    u = points.float() / stride - 0.5
    limit = torch.tensor([width - 1.0, height - 1.0], device=u.device)
    lower = torch.floor(u).clamp(min=0)
    upper = torch.minimum(torch.ceil(u), limit)
    frac = u - lower  # weight of the upper corner, as the official get_4nn
    wx = torch.stack([1 - frac[:, 0], frac[:, 0]], dim=1)
    wy = torch.stack([1 - frac[:, 1], frac[:, 1]], dim=1)
    xs = torch.stack([lower[:, 0], upper[:, 0]], dim=1).long()
    ys = torch.stack([lower[:, 1], upper[:, 1]], dim=1).long()
    index = (ys[:, :, None] * width + xs[:, None, :]).reshape(-1, 4)
    weight = (wy[:, :, None] * wx[:, None, :]).reshape(-1, 4)
    maps = torch.zeros(points.shape[0], height * width, device=u.device)
    maps.scatter_add_(1, index, weight)  # coinciding corners add up (the official overwrites)
    return maps.view(-1, height, width)


def target_distribution(
    points: torch.Tensor, height: int, width: int, stride: int = 4, gauss: bool = True
) -> torch.Tensor:
    """The supervision of each query: bilinear 4-NN, then the 3x3 Gaussian. (N, H, W)."""
    maps = bilinear_target(points, height, width, stride)
    if not gauss:
        return maps
    kernel = GAUSS_3.to(maps.device).view(1, 1, 3, 3)
    return F.conv2d(maps.unsqueeze(1), kernel, padding=1).squeeze(1)


def query_cells(points: torch.Tensor, height: int, width: int, stride: int = 4) -> torch.Tensor:
    """The fine cell containing each source pixel, (N, 2) long x y, clamped to the grid."""
    cells = torch.floor(points.float() / stride).long()
    cells[:, 0] = cells[:, 0].clamp(0, width - 1)
    cells[:, 1] = cells[:, 1].clamp(0, height - 1)
    return cells


def direction_loss(
    corr: torch.Tensor,
    fine_S: torch.Tensor,
    fine_T: torch.Tensor,
    queries: torch.Tensor,
    targets: torch.Tensor,
    ratio: int,
    stride: int,
    source_is_A: bool,
    terms: LossTerms = OFFICIAL,
) -> torch.Tensor:
    """Mean F-norm between prediction and target over one pair's queries, one direction,
    plus the fine and coarse contrast terms at their ``terms`` weights (module docstring).

    Args:
        corr: (1, 1, hA, wA, hB, wB); fine_S, fine_T: (1, C, H, W) L2-normalised.
        queries, targets: (N, 2) float pixels in S and T.
    """
    hs, ws = fine_S.shape[-2:]
    ht, wt = fine_T.shape[-2:]
    cells = query_cells(queries, hs, ws, stride)
    pred = reweighted_correlation(corr, fine_S, fine_T, cells, ratio, source_is_A)
    target = target_distribution(targets.to(pred.device), ht, wt, stride)
    loss = (pred - target).reshape(pred.shape[0], -1).norm(dim=1).mean()
    if terms.fine_contrast > 0:
        fine = contrast_loss(fine_S, fine_T, cells, target, terms.temperature)
        loss = loss + terms.fine_contrast * fine
    if terms.coarse_contrast > 0:
        maps = coarse_maps(corr, cells, ratio, source_is_A)
        loss = loss + terms.coarse_contrast * coarse_contrast_loss(maps, target, ratio)
    return loss


def coarse_contrast_loss(maps: torch.Tensor, target: torch.Tensor, ratio: int) -> torch.Tensor:
    """Cross-entropy of the queries' normalised coarse maps (N, hT, wT) against the fine
    target (N, HT, WT) summed over each coarse cell's ratio x ratio fine cells (the cells
    that the re-weighting's nearest up-sampling gives that coarse value). A map value is a
    mutual-matching product that may be negative or 0: clamped to ``1e-8`` for the log."""
    n, ht, wt = maps.shape
    pooled = target[:, : ht * ratio, : wt * ratio].reshape(n, ht, ratio, wt, ratio)
    pooled = pooled.sum(dim=(2, 4))
    log_q = torch.log(maps.clamp(min=1e-8))
    return -(pooled * log_q).sum(dim=(1, 2)).mean()


def contrast_loss(
    fine_S: torch.Tensor,
    fine_T: torch.Tensor,
    cells: torch.Tensor,
    target: torch.Tensor,
    temperature: float = CONTRAST_TEMPERATURE,
) -> torch.Tensor:
    """Cross-entropy of softmax(cos / ``temperature``) over the target fine grid against
    ``target`` (N, HT, WT), mean over the queries (fine cells ``cells`` (N, 2))."""
    cos = fine_correlation(fine_S, fine_T, cells)  # (N, HT * WT)
    log_p = torch.log_softmax(cos / temperature, dim=1)
    return -(target.reshape(target.shape[0], -1) * log_p).sum(dim=1).mean()


def strong_loss(
    corr: torch.Tensor,
    fine_A: torch.Tensor,
    fine_B: torch.Tensor,
    correspondences: list[tuple[torch.Tensor, ...]],
    ratio: int = 4,
    stride: int = 4,
    terms: LossTerms = OFFICIAL,
) -> torch.Tensor:
    """Both directions, mean over the batch (``terms``: the weights of the added terms).

    Args:
        corr: (B, 1, hA, wA, hB, wB); fine_A, fine_B: (B, C, H, W).
        correspondences: per pair ``(queries_A, targets_B, queries_B, targets_A)`` pixels.
    """
    losses = []
    for b, (qA, tB, qB, tA) in enumerate(correspondences):
        c = corr[b : b + 1]
        fa, fb = fine_A[b : b + 1], fine_B[b : b + 1]
        losses.append(
            direction_loss(c, fa, fb, qA, tB, ratio, stride, True, terms)
            + direction_loss(c, fb, fa, qB, tA, ratio, stride, False, terms)
        )
    return torch.stack(losses).mean()
