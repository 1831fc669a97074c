"""Match extraction, as the official evaluation: queries, both directions, mutual check, top-N.

- queries: ``full`` = every fine cell of A; ``partial`` = the ratio x ratio fine cells of the
  top 50% coarse cells of A ranked by their maximum in the final 4D correlation.
- A -> B best match per query, then B -> A from that match; keep the mutual ones.
- score = sum of both directions' scores; sort descending; keep ``top``.
- coordinates: fine cell + 0.5 (centre alignment), times the fine stride (4) -> resized pixels.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

BestMatches = Callable[..., tuple[torch.Tensor, torch.Tensor]]

PARTIAL_FRACTION = 0.5
SELECTIONS = ("partial", "full")


def select_queries(corr: torch.Tensor, fine_shape_A: tuple[int, int], ratio: int,
                   selection: str = "partial", coarse_max: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """Fine-grid query cells of image A, (N, 2) long x y, in the official order.

    ``coarse_max`` (hA * wA,) may be passed when the caller already knows the maximum of each
    A cell over B (the memory-frugal path never holds ``corr``).
    """
    if selection == "full":
        h, w = fine_shape_A
        xs = torch.arange(w).repeat_interleave(h)  # x-major order, as the official grid
        ys = torch.arange(h).repeat(w)
        return torch.stack([xs, ys], dim=1)
    if selection != "partial":
        raise ValueError(f"unknown selection {selection!r}: not in {SELECTIONS}")
    if coarse_max is None:
        _, _, ha, wa, hb, wb = corr.shape
        coarse_max = corr.reshape(ha * wa, hb * wb).max(dim=1).values
    wa = fine_shape_A[1] // ratio
    count = int(coarse_max.numel() * PARTIAL_FRACTION)
    order = torch.sort(coarse_max.float(), descending=True).indices[:count].cpu()
    cx, cy = order % wa, order // wa
    cells = [torch.stack([cx * ratio + dx, cy * ratio + dy], dim=1)
             for dy in range(ratio) for dx in range(ratio)]
    return torch.cat(cells)


def mutual_matches(best: BestMatches, queries: torch.Tensor, top: int, ratio: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Bidirectional matching with a mutual check.

    Args:
        best: ``best(queries, source_is_A) -> (matches, scores)`` in fine cells.
        queries: (N, 2) long fine cells of A.
    Returns:
        matches (M, 4) float xA yA xB yB in resized-image pixels, scores (M,), best first.
    """
    to_B, score_AB = best(queries, True)
    back_to_A, score_BA = best(to_B, False)
    mutual = (back_to_A == queries).all(dim=1)
    pairs = torch.cat([queries, to_B], dim=1)[mutual].float()
    scores = (score_BA + score_AB)[mutual]
    scores, order = torch.sort(scores, descending=True)
    pairs = pairs[order][:top]
    scores = scores[:top]
    return (pairs + 0.5) * ratio, scores
