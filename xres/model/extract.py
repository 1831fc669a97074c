"""Match extraction, as the official evaluation: queries, both directions, mutual check, top-N.

- queries: ``full`` = every fine cell of A; ``partial`` = the ratio x ratio fine cells of the
  top 50% coarse cells of A ranked by their maximum in the final 4D correlation.
- A -> B best match per query, then B -> A from that match; keep the mutual ones.
- score = sum of both directions' scores; sort descending (equal scores in query order);
  keep ``top``. Given bounds on the backward scores, the backward pass skips the pairs that
  cannot reach the top (the same result, far less work at high resolution).
- coordinates: fine cell + 0.5 (centre alignment), times the fine stride (4) -> resized pixels.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

BestMatches = Callable[..., tuple[torch.Tensor, torch.Tensor]]
BackwardBound = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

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


def mutual_matches(best: BestMatches, queries: torch.Tensor, top: int, ratio: int,
                   backward_bound: BackwardBound | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Bidirectional matching with a mutual check.

    Args:
        best: ``best(queries, source_is_A) -> (matches, scores)`` in fine cells.
        queries: (N, 2) long fine cells of A.
        backward_bound: ``backward_bound(cells_B) -> (bound, group)``: an upper bound on
            each B cell's B -> A score (N,) and the group (N,) long its backward search
            shares work with (its coarse cell). With it the backward pass runs only where a
            pair could still reach the top ``top`` (``_pruned_backward``); the result is the
            same.
    Returns:
        matches (M, 4) float xA yA xB yB in resized-image pixels, scores (M,), best first
        (equal scores in query order).
    """
    to_B, score_AB = best(queries, True)
    if backward_bound is None:
        back_to_A, score_BA = best(to_B, False)
        mutual = (back_to_A == queries).all(dim=1)
    else:
        mutual, score_BA = _pruned_backward(best, queries, to_B, score_AB,
                                            *backward_bound(to_B), top)
    pairs = torch.cat([queries, to_B], dim=1)[mutual].float()
    scores = (score_BA + score_AB)[mutual]
    # stable: dropping pairs that cannot reach the top leaves the others' order as it was
    scores, order = torch.sort(scores, descending=True, stable=True)
    pairs = pairs[order][:top]
    scores = scores[:top]
    return (pairs + 0.5) * ratio, scores


BACKWARD_CHUNK = 4096  # pairs per backward pass of ``_pruned_backward`` (whole groups)


def _pruned_backward(best: BestMatches, queries, to_B, score_AB, bound_BA, group, top: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """The mutual check and backward scores of the pairs that can reach the top ``top``.

    A pair's final score is at most ``upper = score_AB + bound_BA`` (float addition is
    monotonic, so this bounds the computed sum too). The backward pass runs a chunk of
    groups at a time, by decreasing largest ``upper`` of their pairs (a group's pairs are
    searched together: they share most of the work). Once ``top`` mutual pairs are known,
    a group whose largest ``upper`` is below the ``top``-th best of their scores cannot
    reach the top, and neither can any later one: their pairs stay non-mutual. Returns
    mutual (N,) and the backward scores (N,) (0 where not computed)."""
    upper = score_AB + bound_BA
    _, group = torch.unique(group, return_inverse=True)
    group_upper = upper.new_full((int(group.max()) + 1 if group.numel() else 0,),
                                 float("-inf")).scatter_reduce(0, group, upper, "amax")
    # by decreasing group bound, a group's pairs together (in query order)
    order = torch.argsort(group, stable=True)
    order = order[torch.argsort(-group_upper[group[order]], stable=True)]
    ends = torch.unique_consecutive(group[order], return_counts=True)[1].cumsum(0).tolist()
    mutual = torch.zeros(queries.shape[0], dtype=torch.bool, device=queries.device)
    score_BA = torch.zeros_like(score_AB)
    found = score_AB.new_empty(0)  # scores of the mutual pairs so far
    start = 0
    for end in ends:
        if end - start < BACKWARD_CHUNK and end < ends[-1]:
            continue  # whole groups, about BACKWARD_CHUNK pairs a pass
        if found.numel() >= top > 0:
            threshold = found.topk(top).values[-1]
            bound = group_upper[group[order[start]]]
            if threshold > bound + bound.abs() * 1e-5:  # a margin, though none is needed
                break
        chunk = order[start:end]
        back, score = best(to_B[chunk], False)
        hit = (back == queries[chunk]).all(dim=1)
        mutual[chunk], score_BA[chunk] = hit, score
        found = torch.cat([found, (score + score_AB[chunk])[hit]])
        start = end
    return mutual, score_BA
