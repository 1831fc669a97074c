"""Match extraction, as the official evaluation: queries, both directions, mutual check, top-N.

- queries: ``full`` = every fine cell of A; ``partial`` = the ratio x ratio fine cells of the
  top 50% coarse cells of A ranked by their maximum in the final 4D correlation (equal
  maxima in cell order: every sort where a tie can decide is stable).
- A -> B best match per query, then B -> A from that match; keep the mutual ones.
- score = sum of both directions' scores; sort descending (equal scores in query order);
  keep ``top``. Given bounds on the pairs' scores, the backward pass skips the pairs that
  cannot reach the top (the same result, far less work).
- coordinates: fine cell + 0.5 (centre alignment), times the fine stride (4) -> resized pixels.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from xres.model.masks import all_along

BestMatches = Callable[..., tuple[torch.Tensor, torch.Tensor]]
PairBound = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

PARTIAL_FRACTION = 0.5
SELECTIONS = ("partial", "full")


def select_queries(
    corr: torch.Tensor,
    fine_shape_A: tuple[int, int],
    ratio: int,
    selection: str = "partial",
    coarse_max: torch.Tensor | None = None,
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
    # stable: fp16 maxima tie a lot, and the cut at count must not depend on tie order
    order = torch.sort(coarse_max.float(), descending=True, stable=True).indices[:count].cpu()
    cx, cy = order % wa, order // wa
    cells = [
        torch.stack([cx * ratio + dx, cy * ratio + dy], dim=1)
        for dy in range(ratio)
        for dx in range(ratio)
    ]
    return torch.cat(cells)


def mutual_matches(
    best: BestMatches,
    queries: torch.Tensor,
    top: int,
    ratio: int,
    pair_bound: PairBound | None = None,
    staged: Callable[[torch.Tensor], Any] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bidirectional matching with a mutual check.

    Args:
        best: ``best(queries, source_is_A) -> (matches, scores)`` in fine cells.
        queries: (N, 2) long fine cells of A.
        pair_bound: ``pair_bound(queries, to_B, score_AB) -> (N,)``, an upper bound on each
            pair's final score should the pair be mutual. With it the backward pass runs
            only on the pairs that can still reach the top ``top`` (``_pruned_backward``);
            the result is the same.
        staged: with ``pair_bound``, ``staged(queries)`` -> a forward search in two steps
            (``fast.StagedSearch``): the pairs its first step settles give a threshold
            before its second step, which then leaves out the queries whose pair cannot
            reach it. The result is the same.
    Returns:
        matches (M, 4) float xA yA xB yB in resized-image pixels, scores (M,), best first
        (equal scores in query order).
    """
    if pair_bound is None or top <= 0:
        to_B, score_AB = best(queries, True)
        back_to_A, score_BA = best(to_B, False)
        mutual = all_along(back_to_A == queries, 1)
    elif staged is None:
        to_B, score_AB = best(queries, True)
        mutual, score_BA, _ = _pruned_backward(
            best, queries, to_B, score_AB, pair_bound(queries, to_B, score_AB), top
        )
    else:
        to_B, score_AB, mutual, score_BA = _staged_mutual(
            best, queries, top, pair_bound, staged(queries)
        )
    pairs = torch.cat([queries, to_B], dim=1)[mutual].float()
    scores = (score_BA + score_AB)[mutual]
    # stable: dropping pairs that cannot reach the top leaves the others' order as it was
    scores, order = torch.sort(scores, descending=True, stable=True)
    pairs = pairs[order][:top]
    scores = scores[:top]
    return (pairs + 0.5) * ratio, scores


STAGED_SHARE = 0.05  # below this share of queries open after step 1, no staging


def _staged_mutual(best: BestMatches, queries, top: int, pair_bound: PairBound, search):
    """The forward search in two steps around a first backward pass: the pairs settled by
    step 1 (``search.first()``) give ``top`` mutual pairs, whose ``top``-th best score is a
    threshold that no left-out pair can reach (``search.finish(threshold)``). Where step 1
    leaves few queries open, the backward pass runs once, after the whole forward search
    (two passes would split it for little gain). Returns to_B, score_AB, mutual, score_BA
    (N,)."""
    to_B, score_AB, open_ = search.first()
    if open_.sum() < STAGED_SHARE * queries.shape[0]:  # little to leave out: one pass each
        to_B, score_AB, _ = search.finish()
        mutual, score_BA, _ = _pruned_backward(
            best, queries, to_B, score_AB, pair_bound(queries, to_B, score_AB), top
        )
        return to_B, score_AB, mutual, score_BA
    mutual = torch.zeros(queries.shape[0], dtype=torch.bool, device=queries.device)
    score_BA = torch.zeros_like(score_AB)
    settled = (~open_).nonzero().squeeze(1)
    m, s, found = _pruned_backward(
        best,
        queries[settled],
        to_B[settled],
        score_AB[settled],
        pair_bound(queries[settled], to_B[settled], score_AB[settled]),
        top,
    )
    mutual[settled], score_BA[settled] = m, s
    threshold = found.topk(top).values[-1] if found.numel() >= top else None
    to_B, score_AB, dropped = search.finish(None if threshold is None else float(threshold))
    rest = (open_ & ~dropped).nonzero().squeeze(1)
    m, s, _ = _pruned_backward(
        best,
        queries[rest],
        to_B[rest],
        score_AB[rest],
        pair_bound(queries[rest], to_B[rest], score_AB[rest]),
        top,
        found,
    )
    mutual[rest], score_BA[rest] = m, s
    return to_B, score_AB, mutual, score_BA


# speed knobs of the backward pass's bands (they never change a result)
BAND_MIN = 256  # fewest pairs per band: a band's queries share most of their target cells
BAND_SLACK = 1.25  # a band: the pairs the mutual rate so far says are needed, and a quarter
BAND_GROWTH = 2  # at most this times the last band (the rate varies along the order)
ONE_PASS_SHARE = 1.5  # all the rest in one pass once, at the rate so far, all pairs would
# give fewer than this times the mutual pairs still needed
RATE_FLOOR = 1e-3  # the least mutual rate a band's size assumes (no division by zero)
# safety margin: pairs whose bound is within this (relative) of the threshold are searched;
# ``upper`` already allows for rounding (``fast.pair_bounds``), this is for the threshold's
THRESHOLD_MARGIN = 1e-6


def _pruned_backward(
    best: BestMatches, queries, to_B, score_AB, upper, top: int, found: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The mutual check and backward scores of the pairs that can reach the top ``top``.

    ``upper`` bounds each pair's final score if it is mutual. The pairs are searched by
    decreasing ``upper``, in bands: ``top`` pairs, then as many as the rate of mutual pairs
    so far says are still needed, and a quarter more (at most twice the last band). Once
    ``top``
    mutual pairs are known, the ``top``-th best of their scores is a threshold: a pair whose
    ``upper`` is below it is either not mutual or ranked below ``top`` others, and stays
    non-mutual; every other pair is searched in one last pass. Where the mutual pairs are
    so rare that about all pairs will be needed, the rest go in one pass. Few, large passes
    keep the queries of one target cell mostly together (they share most of the search).
    ``found``: the scores of mutual pairs known before (other pairs'). Returns mutual (N,),
    the backward scores (N,) (0 where not computed) and the scores of all mutual pairs
    known."""
    n = queries.shape[0]
    order = torch.argsort(upper, descending=True, stable=True)
    mutual = torch.zeros(n, dtype=torch.bool, device=queries.device)
    score_BA = torch.zeros_like(score_AB)
    found = score_AB.new_empty(0) if found is None else found  # mutual pairs' scores
    known = found.numel()
    start, band, last = 0, max(top - known, 1), False
    while start < n and not last:
        rate = (found.numel() - known) / max(start, 1)  # mutual pairs per pair searched
        if 0 < top <= found.numel():
            threshold = found.topk(top).values[-1]
            level = threshold - threshold.abs() * THRESHOLD_MARGIN
            end = start + int((upper[order[start:]] >= level).sum())  # sorted: a prefix
            last = True
        elif start >= max(top, BAND_MIN) and rate * n < ONE_PASS_SHARE * (top - known):
            end = n  # at this rate of mutual pairs, about all will be needed: one pass
        else:
            if start:  # enough pairs at the rate of mutual ones so far (and a quarter more),
                # at most twice the last band (the rate varies along the order)
                need = BAND_SLACK * (top - found.numel()) / max(rate, RATE_FLOOR)
                band = max(BAND_MIN, min(BAND_GROWTH * band, int(need)))
            end = min(n, start + band)
        chunk = order[start:end]
        if chunk.numel():
            back, score = best(to_B[chunk], False)
            hit = all_along(back == queries[chunk], 1)
            mutual[chunk], score_BA[chunk] = hit, score
            found = torch.cat([found, (score + score_AB[chunk])[hit]])
        start = end
    return mutual, score_BA, found
