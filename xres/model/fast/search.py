"""Fine stage: the exact argmax and score of the DualRC map of each query, with pruning.

A query's coarse map is the bilinear mix of (up to) four C2 rows divided by its sum; its value
at a target cell bounds the score of the cell's fine positions (``bounds``: why this is
exact). Read in the order it runs:

``fast_best_matches`` -> ``StagedSearch``: queries grouped by source coarse cell (``_Groups``),
then

1. ``_group_search``: the queries of one source cell share their four corner rows, hence one
   candidate list (the union of the rows' top-K cells); every other cell is bounded by
   ``sum_k w_k * bound_k / |sum|``. Round by round (``_rounds``), each group scores the few
   candidates of largest |weight| that one of its queries still needs, in one matrix product;
   a query is settled as soon as its own best product beats all its remaining bounds.
2. ``_full_search``, for the queries left open (flat or broad maps), a chunk of groups at a
   time, through six pruning stages:
   a. ``_prune_strips``: whole strips of target cells, from the corner rows' strip maxima;
   b. ``_prune_cells``: the cells of the strips left, from the corner rows' exact values;
   c. ``_needed_by_weight``: per query, the cells whose |map value| its best does not beat;
   d. ``_Relevance.reachable`` (with a top-N threshold): the queries whose pair cannot
      reach it;
   e. ``_tighten_by_cosine``: where many cells are left, the cosine bound from each cell's
      mean fine feature (its projection on a few principal directions of the means) and
      radius;
   then ``_needed_cells`` scores what is left, a block of queries in one matrix product over
   the union of their cells. Where that union is large (a flat map), each query first probes
   its cells of largest estimate (map value times the cosine with the cell's mean), and
   where the union is still large after that,
   f. the bound from the cells' projection on a few principal directions of the target's
      fine features (``bounds.CellProjection``), per fine position, and a second probe of
      each query's cells of largest bound.

The argmax is therefore that of the dense search; ties go to the lowest flat index, as
``torch.max`` does. On the CPU in float32 the per-cell steps of stages c to e and of the
probes run as numba passes (``search_kernels``), with the torch steps' bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xres.model.fast import knobs
from xres.model.fast.bounds import (
    BOUND_MARGIN,
    TINY,
    _beats,
    _kept,
    _map_totals,
    _reach,
    _Relevance,
    bound_margin,
    unit_roundoff,
)
from xres.model.fast.coarse import CoarseStats, SharedRows, c2_block, fused_on_cpu, strip_cells
from xres.model.fast.gemm import gemm_rows
from xres.model.fast.grid import FineGrid
from xres.model.masks import all_along, any_along
from xres.model.reweight import bilinear_corners

NO_INDEX = 1 << 62  # the flat index of "no best yet": above every real one, so it loses ties


@dataclass
class SearchCounts:
    """How many queries each step answered (for tests and benchmarks; never read by the
    search itself)."""

    group: int = 0  # settled by step 1
    full: int = 0  # went to step 2
    dropped: int = 0  # left out of step 2: their pair cannot reach the top-N threshold

    def publish(self, out: dict | None) -> None:
        """Copy the counts into a plain dict by name (callers that pass one)."""
        if out is not None:
            out.update(group=self.group, full=self.full, dropped=self.dropped)


def fast_best_matches(
    stats: CoarseStats,
    features_S,
    features_T,
    queries_fine: torch.Tensor,
    ratio: int,
    source_is_A: bool = True,
    counts: SearchCounts | dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact argmax and score of the DualRC map for each query, with pruning.

    Same contract as ``reweight.dense_best_matches``: matches (N, 2) long x y in the target
    fine grid, scores (N,). The features are (1, C, H, W) tensors or ``FineGrid`` s (pass
    grids to build each image's layout once for both directions). ``counts`` (optional): a
    ``SearchCounts`` (or a dict, by name) that receives how many queries each step answered.
    """
    search = StagedSearch(stats, features_S, features_T, queries_fine, ratio, source_is_A, counts)
    search.first()
    matches, scores, _ = search.finish()
    return matches, scores


class StagedSearch:
    """``fast_best_matches`` in two calls: ``first()`` runs step 1 for every query (exact
    answers for the queries it settles); ``finish(threshold)`` runs step 2 for the others,
    except those whose pair cannot reach a final (forward + backward) score of
    ``threshold`` should it be mutual (``bounds._Relevance``): a mutual check with a top N
    needs no more (``extract.mutual_matches``).

    Queries are batched fullest source cell first, so that the groups of a batch have
    similar numbers of queries.
    """

    def __init__(
        self,
        stats: CoarseStats,
        features_S,
        features_T,
        queries_fine: torch.Tensor,
        ratio: int,
        source_is_A: bool = True,
        counts: SearchCounts | dict | None = None,
    ):
        source, target = FineGrid.of(features_S, ratio), FineGrid.of(features_T, ratio)
        self.target, self.ratio = target, ratio
        dev = target.device
        self.side = _Side(stats, source_is_A, ratio, source, target)
        self.counts = counts if isinstance(counts, SearchCounts) else SearchCounts()
        self._counts_dict = counts if isinstance(counts, dict) else None
        uniq, inverse = _unique_by_cell(queries_fine.to(dev), ratio, source.w)
        # fullest cells first, so a batch's groups have similar sizes (uniq is sorted by cell)
        _, cell_of, per_cell = torch.unique_consecutive(
            (uniq[:, 1] // ratio) * source.w + uniq[:, 0] // ratio,
            return_inverse=True,
            return_counts=True,
        )
        by_fill = torch.argsort(-per_cell[cell_of], stable=True)
        self.uniq, self.inverse = uniq[by_fill], torch.argsort(by_fill)[inverse]
        self.best_idx = torch.empty(uniq.shape[0], dtype=torch.long, device=dev)
        self.best_val = torch.empty(uniq.shape[0], dtype=_score_dtype(target), device=dev)
        self.open = torch.zeros(uniq.shape[0], dtype=torch.bool, device=dev)
        self.dropped = torch.zeros_like(self.open)
        self.pending = []  # per batch: (open queries' positions in uniq, weights, total)

    def first(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step 1. Returns matches, scores and open (N,): True where step 2 is still due
        (match and score are then the best found so far)."""
        side, source = self.side, self.side.source
        for start in range(0, self.uniq.shape[0], knobs.QUERY_BATCH):
            q = self.uniq[start : start + knobs.QUERY_BATCH]
            weights, corners = bilinear_corners(q, self.ratio, source.h, source.w)  # (nq, 4)
            total = _map_totals(weights, side.sums[corners])
            val, idx, settled = _group_search(side, q, weights, corners, total)
            todo = (~settled).nonzero().squeeze(1)
            self.counts.group += q.shape[0] - todo.numel()
            self.best_val[start : start + q.shape[0]] = val
            self.best_idx[start : start + q.shape[0]] = idx
            if todo.numel():
                self.open[start + todo] = True
                self.pending.append((start + todo, weights[todo], total[todo]))
        self.counts.publish(self._counts_dict)
        return self._answers(self.open)

    def finish(
        self, threshold: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step 2 for the open queries. Returns matches, scores (exact) and dropped (N,):
        True for the queries left out because their pair cannot reach ``threshold``
        (their match and score are then not the argmax's)."""
        side = self.side
        relevance = (
            _Relevance(side, threshold)  # its tables only where step 2 has work
            if threshold is not None and self.pending
            else None
        )
        for pos, weights, total in self.pending:
            self.counts.full += int(pos.numel())
            val, idx, dropped = _full_search(
                side,
                self.uniq[pos],
                weights,
                total,
                self.best_val[pos],
                self.best_idx[pos],
                relevance,
            )
            self.best_val[pos], self.best_idx[pos], self.dropped[pos] = val, idx, dropped
        self.pending = []
        self.counts.dropped = int(self.dropped.sum())
        self.counts.publish(self._counts_dict)
        return self._answers(self.dropped)

    def _answers(self, mask: torch.Tensor):
        matches = torch.stack(
            [self.best_idx % self.target.wf, self.best_idx // self.target.wf], dim=1
        )
        return matches[self.inverse], self.best_val[self.inverse], mask[self.inverse]


class _Side:
    """One search direction: the statistics seen from its source (``stats``, transposed for
    a search from B) and which grids play source and target."""

    def __init__(
        self, stats: CoarseStats, source_is_A: bool, ratio: int, source: FineGrid, target: FineGrid
    ):
        self.stats = stats if source_is_A else stats.transposed()
        self.source_is_A, self.ratio = source_is_A, ratio
        self.source, self.target = source, target
        self.top, self.bound = self.stats.row_top, self.stats.row_bound
        self.sums, self.strips = self.stats.row_sum, self.stats.row_strip
        # the precision of this search's products sets the margin of every bound test
        self.margin = bound_margin(stats.coarse_A, source.cells, target.cells)
        self.no_cell = target.no_cell
        self.shared: SharedRows | None = None  # the last chunks' C2 rows (``_full_search``)


def _unique_by_cell(
    queries: torch.Tensor, ratio: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct queries ordered by source coarse cell, then position in it, and the inverse.

    The order keeps each cell's queries together, so a batch holds whole groups; a key on one
    integer is also far cheaper than ``torch.unique(dim=0)``."""
    x, y = queries[:, 0], queries[:, 1]
    if x.numel():  # queries beyond the grid's last whole cell widen the key
        width = max(width, int(x.max()) // ratio + 1)
    key = ((y // ratio) * width + x // ratio) * (ratio * ratio) + (y % ratio) * ratio + x % ratio
    keys, inverse = torch.unique(key, return_inverse=True)
    cell, slot = keys // (ratio * ratio), keys % (ratio * ratio)
    uniq = torch.stack(
        [(cell % width) * ratio + slot % ratio, (cell // width) * ratio + slot // ratio], dim=1
    )
    return uniq, inverse


class _Groups:
    """The queries of a batch grouped by source coarse cell (up to r*r per group). Per-query
    values are kept in (group, slot, ...) layout, with as many slots as the fullest group
    has queries (sparse groups, as in the B -> A direction, waste no work on empty slots)."""

    def __init__(self, side: _Side, q, weights, total):
        r, src = side.ratio, side.source
        gid = (q[:, 1] // r) * src.w + q[:, 0] // r
        self.ids, self.inverse, counts = torch.unique(gid, return_inverse=True, return_counts=True)
        self.count, self.slots = self.ids.shape[0], int(counts.max())
        order = torch.argsort(self.inverse, stable=True)
        first = torch.cumsum(counts, 0) - counts
        self.slot = torch.empty_like(self.inverse)
        self.slot[order] = torch.arange(q.shape[0], device=q.device) - first[self.inverse[order]]
        gx, gy = self.ids % src.w, self.ids // src.w
        gx1, gy1 = (gx + 1).clamp(max=src.w - 1), (gy + 1).clamp(max=src.h - 1)
        # a query's own corners are these, or repeat one of them where its weight is 0
        self.corners = torch.stack(
            [gy * src.w + gx, gy * src.w + gx1, gy1 * src.w + gx, gy1 * src.w + gx1], 1
        )
        self.present = self.padded(torch.ones_like(self.slot, dtype=torch.bool), False)
        self.weights = self.padded(weights, 0.0)  # (ng, slots, 4)
        self.total = self.padded(total, 1.0)  # (ng, slots)
        cell_slot = (q[:, 1] % r) * r + q[:, 0] % r
        # (ng, max(slots, GEMM_ROWS), C)
        self.features = gemm_rows(self.padded(src.cells[gid, cell_slot], 0.0))

    def padded(self, values: torch.Tensor, fill) -> torch.Tensor:
        """Per query (nq, ...) -> (ng, slots, ...), ``fill`` where a slot has no query."""
        out = values.new_full((self.count, self.slots) + tuple(values.shape[1:]), fill)
        out[self.inverse, self.slot] = values
        return out

    def subset(self, groups: slice) -> _Groups:
        part = object.__new__(_Groups)
        part.slots = self.slots
        for name in ("ids", "corners", "present", "weights", "total", "features"):
            setattr(part, name, getattr(self, name)[groups])
        part.count = part.ids.shape[0]
        return part

    def per_query(self, values: torch.Tensor) -> torch.Tensor:
        return values[self.inverse, self.slot]

    def maps(self, rows: torch.Tensor) -> torch.Tensor:
        """Normalised map values (ng, slots, m) of every query from its group's corner rows of
        C2 (ng, 4, m): the four terms summed in order, as the dense reference, / total."""
        rows = rows.float()
        maps = rows[:, None, 0] * self.weights[:, :, 0, None]
        term = torch.empty_like(maps)  # one buffer for the other terms: no page faults
        for k in range(1, 4):
            maps += torch.mul(rows[:, None, k], self.weights[:, :, k, None], out=term)
        return maps.div_(self.total.unsqueeze(2))


# -- step 1: the group search -----------------------------------------------------------------
def _group_search(side: _Side, q, weights, corners, total):
    """Step 1. The queries of a group share their four corner rows, hence one candidate list:
    the union of those rows' top ``TOP_K`` cells. Any other cell's |map value| is at most
    ``outside = sum_k w_k bound_k / |total|``. Returns value, flat index and settled, per
    query (in the order of ``q``)."""
    groups = _Groups(side, q, weights, total)
    cand = _compact_unique(side.top[groups.corners].reshape(groups.count, -1), side.no_cell)
    rows = c2_block(side.stats, groups.corners, cand.clamp(max=side.no_cell - 1))
    w = groups.maps(rows)  # (ng, slots, U)
    keep = (cand < side.no_cell).unsqueeze(1) & groups.present.unsqueeze(2)
    mag = w.abs().masked_fill(~keep, -1.0)
    outside = groups.padded((weights * side.bound[corners]).sum(dim=1) / total.abs(), 0.0)
    val = w.new_full((groups.count, groups.slots), float("-inf"), dtype=_score_dtype(side.source))
    idx = torch.full_like(val, NO_INDEX, dtype=torch.long)
    settled = _rounds(
        side, groups, cand, w, mag, outside, val, idx, knobs.GROUP_ROUNDS, knobs.GROUP_CELLS
    )
    return groups.per_query(val), groups.per_query(idx), groups.per_query(settled)


def _compact_unique(cells: torch.Tensor, fill: int) -> torch.Tensor:
    """Per row, the distinct values of (n, m) sorted, padded with ``fill`` to a common width."""
    srt, _ = torch.sort(cells, dim=1)
    dup = torch.zeros_like(srt, dtype=torch.bool)
    dup[:, 1:] = srt[:, 1:] == srt[:, :-1]
    pos = torch.cumsum(~dup, dim=1) - 1
    width = int(pos[:, -1].max()) + 1 if srt.numel() else 0
    out = torch.full((srt.shape[0], srt.shape[1] + 1), fill, dtype=srt.dtype, device=srt.device)
    out.scatter_(1, torch.where(dup, srt.shape[1], pos), srt)
    return out[:, :width]


def _rounds(
    side: _Side, groups: _Groups, cand, w, bound, outside, val, idx, rounds: int, per_round: int
) -> torch.Tensor:
    """Step 1's scoring loop, updating ``val`` and ``idx`` (ng, slots) in place.

    cand (ng, U) candidate cells of each group; w, bound (ng, slots, U) each query's map value
    there and a bound on its products there (< 0: not a candidate; ``bound`` is consumed);
    outside (ng, slots) a bound on every other cell. Each round, a group scores the
    ``per_round`` unscored candidates of largest bound that one of its queries still needs
    (bound not beaten by its best), in one matrix product of the group's fine features
    against those cells'. Returns settled (ng, slots): nothing needed any more and the best
    beats ``outside``.
    """
    slots, r2, u = groups.slots, side.ratio**2, cand.shape[1]
    dev = cand.device
    # a candidate is needed while reach >= best; reach < 0 for non-candidates, and scored
    # cells get -1
    reach = _reach(bound, side.margin)
    held = torch.arange(groups.count, device=dev)  # groups of the compacted arrays
    feats, cands, ws = groups.features, cand, w
    live = held  # positions in the compacted arrays of the groups still going
    slot_ix = torch.arange(slots, device=dev).view(1, -1, 1)
    for round_ in range(rounds + 1):
        if live.numel() < held.numel() // 2:  # compact, so the bookkeeping shrinks too
            held, feats, cands, ws, reach = (
                held[live],
                feats[live],
                cands[live],
                ws[live],
                reach[live],
            )
            live = torch.arange(held.numel(), device=dev)
        g = held[live]
        r = reach if live.numel() == held.numel() else reach[live]
        needed = torch.where(r >= val[g].unsqueeze(2), r, -1.0)
        if round_ == rounds:  # the last pass only finds which queries are still open
            open_ = torch.zeros_like(groups.present)
            open_[g] = needed.amax(dim=2) >= 0
            return ~open_ & _beats(val, outside, side.margin)
        top, pick = needed.amax(dim=1).topk(min(per_round, u), dim=1)
        on = top >= 0
        going = any_along(on, 1)
        live, g, pick, on = live[going], g[going], pick[going], on[going]
        if live.numel() == 0:
            break
        rows3 = live.view(-1, 1, 1)
        pick3 = pick.unsqueeze(1)
        w_pick = ws[rows3, slot_ix, pick3]  # (n, slots, m)
        ignore = (reach[rows3, slot_ix, pick3] < 0) | ~on.unsqueeze(1)
        reach[rows3, slot_ix, pick3] = -1.0  # scored: never needed again
        cells = torch.gather(cands[live], 1, pick).masked_fill(~on, side.no_cell)
        m = cells.shape[1]
        f = feats if live.numel() == feats.shape[0] else feats[live]
        cos = torch.bmm(f, side.target.gather(cells).transpose(1, 2))
        cos = cos[:, :slots].contiguous() if cos.shape[1] > slots else cos
        origins = side.target.origins(cells).repeat_interleave(slots, dim=0)
        v, i = _best(
            cos.view(-1, m, r2),
            w_pick.view(-1, m),
            ignore.view(-1, m),
            origins,
            side.target.offsets,
        )
        val[g], idx[g] = _better(v.view(-1, slots), i.view(-1, slots), val[g], idx[g])
    return _beats(val, outside, side.margin)  # no candidate is needed any more


# -- step 2: the full search ------------------------------------------------------------------
def _full_search(side: _Side, q, weights, total, val, idx, relevance: _Relevance | None = None):
    """Step 2, for the queries step 1 left open (flat maps), a chunk of ``FULL_CHUNK_GROUPS``
    groups at a time: every cell whose bound is not beaten by the query's best so far is
    scored (``_needed_cells``), from the exact values of the query's coarse map there, after
    the six pruning stages of the module docstring.

    With ``relevance``, a query whose pair cannot reach its threshold is left out (dropped,
    returned True) before any scoring."""
    groups = _Groups(side, q, weights, total)
    val, idx = groups.padded(val, float("-inf")), groups.padded(idx, NO_INDEX)
    dropped = torch.zeros_like(groups.present)
    step = knobs.FULL_CHUNK_GROUPS
    span = step * max(1, knobs.SHARED_ROW_CHUNKS)
    for g0 in range(0, groups.count, step):
        if g0 % span == 0:  # the C2 rows of the next chunks' corners, rebuilt in one product
            # (those the last chunks rebuilt copied, even from the last batch's search)
            side.shared = SharedRows(side.stats, groups.corners[g0 : g0 + span], side.shared)
            shared = side.shared
        part = groups.subset(slice(g0, g0 + step))
        # every query j of a group has |map_j(t)| <= beta * max_k |C2_k(t)|, with
        # beta = max_j sum_k w_jk / |total_j|: a cell where that is beaten by the group's
        # lowest best is dropped for all of its queries
        beta = (part.weights.sum(dim=2) / part.total.abs()).amax(dim=1)  # (ng,)
        beta = (beta * (1 + side.margin)).unsqueeze(1)
        lowest = val[g0 : g0 + step].masked_fill(~part.present, float("inf")).amin(dim=1)
        lowest = lowest.unsqueeze(1)
        cells = _prune_strips(side, part, beta, lowest)
        if cells.numel() == 0:
            continue
        cells, rows, kept = _prune_cells(side, shared, part, beta, lowest, cells)
        if cells.numel() == 0:
            continue
        g, s = part.present.nonzero().unbind(1)
        v, i = val[g0 + g, s], idx[g0 + g, s]  # present queries only
        own = part.corners[:, 0]  # each group's own source cell
        reverse = None if relevance is None else relevance.reverse(shared, own, cells)
        w, bound, need, reach = _needed_by_weight(side, part, rows, kept, g, s, v, reverse)
        if relevance is not None:  # stage d
            reach = relevance.reachable(side, shared, reach, need, v, i, own[g])
            need[~reach] = False
            dropped[g0 + g, s] = ~reach
        feats = part.features[g, s]
        bound, need, qmean = _tighten_by_cosine(side, feats, cells, w, v, bound, need)
        for b0 in range(0, g.numel(), knobs.NEEDED_BLOCK):  # neighbours share most cells
            b = slice(b0, b0 + knobs.NEEDED_BLOCK)
            v[b], i[b] = _needed_cells(
                w[b],
                bound[b],
                need[b],
                cells,
                feats[b],
                v[b],
                i[b],
                side.target,
                None if qmean is None else qmean[b],
                side.margin,
            )
        val[g0 + g, s], idx[g0 + g, s] = v, i
    return groups.per_query(val), groups.per_query(idx), groups.per_query(dropped)


def _prune_strips(side: _Side, part: _Groups, beta, lowest) -> torch.Tensor:
    """Stage a: the target cells (m,) of the strips whose stored maximum, times ``beta``, some
    group's lowest best does not beat."""
    strips = side.strips[part.corners].amax(dim=1).mul_(beta)  # (ng, strips)
    return strip_cells(_kept(lowest, strips, side.margin), side.target.no_cell)


def _prune_cells(side: _Side, shared: SharedRows, part: _Groups, beta, lowest, cells):
    """Stage b: of ``cells``, those whose corner-row maximum, times ``beta``, some group's
    lowest best does not beat (``shared``: the chunk's C2 rows). Returns those cells (m,),
    the groups' corner rows of C2 there (ng, 4, m) and which group keeps which (ng, m)."""
    rows = shared.block(part.corners, cells).float()  # (ng, 4, m)
    kept = ~_beats(lowest, rows.abs().amax(dim=1).mul_(beta), side.margin)  # (ng, m)
    used = any_along(kept, 0)
    if not all_along(used):
        cells, rows, kept = cells[used], rows[:, :, used], kept[:, used]
    return cells, rows, kept


def _needed_by_weight(side: _Side, part: _Groups, rows, kept, g, s, val, reverse):
    """Stage c, for the present queries (groups ``g``, slots ``s``, their bests ``val``
    (n,)): their exact map values (n, m) from the groups' corner rows (ng, 4, m), the bound
    |map value| (cos <= 1), and the cells each needs: kept for its group (``kept``
    (ng, m)) and not beaten by its best at that bound. With ``reverse`` (ng, m)
    (``_Relevance.reverse``, else None), also the sum that stage d bounds a pair by: per
    query, the largest ``|map value| + reverse`` over its needed cells (n,). Returns maps,
    bound, need and that (None without ``reverse``). On the CPU in float32 one fused pass
    (``search_kernels.needs``), with the same bits."""
    n, m = g.numel(), rows.shape[2]
    if _fused(side.target) and rows.dtype == torch.float32:
        from xres.model import jit
        from xres.model.fast import search_kernels

        maps, bound = rows.new_empty(n, m), rows.new_empty(n, m)
        need = torch.empty(n, m, dtype=torch.bool)
        reach = rows.new_empty(n)
        arrays = [rows, part.weights, part.total, g, s, val, kept]
        arrays.append(rows.new_empty(0, 0) if reverse is None else reverse)
        search_kernels.needs(
            *(jit.as_numpy(t.contiguous()) for t in arrays),
            np.float32(1 + side.margin),
            np.float32(TINY),
            *(jit.as_numpy(t) for t in (maps, bound, need, reach)),
        )
        return maps, bound, need, None if reverse is None else reach
    maps = part.maps(rows)[g, s]
    bound = maps.abs()
    need = ~_beats(val.unsqueeze(1), bound, side.margin) & kept[g]
    if reverse is None:
        return maps, bound, need, None
    reach = (bound + reverse[g]).masked_fill_(~need, float("-inf")).amax(dim=1)
    return maps, bound, need, reach


def _tighten_by_cosine(side: _Side, feats, cells, maps, val, bound, need):
    """Stage e: where |map value| leaves more than ``TIGHTEN_SHARE`` of the target's cells,
    the bound ``|weight| * min(1, |q . mean| + radius)`` (``FineGrid.bounds``), with
    |q . mean| bounded from the means' projection (``FineGrid.mean_cosines``). Returns
    bound, need and q . mean or its estimate (n, m) (None where not computed): the first
    probe's order. On the CPU in float32 one pass (``search_kernels.tighten``)."""
    grid = side.target
    if any_along(need, 0).sum() <= grid.no_cell * knobs.TIGHTEN_SHARE:
        return bound, need, None
    radius = grid.bounds()[1]
    mean = grid.mean_cosines(feats, cells, unit_roundoff(feats, grid.cells))
    if _fused(grid) and mean.estimate.dtype == torch.float32:  # the same bits
        from xres.model import jit
        from xres.model.fast import search_kernels

        bound = torch.empty_like(maps)
        arrays = (mean.estimate, mean.query_residual, mean.cell_residual, radius[cells])
        search_kernels.tighten(
            *(jit.as_numpy(t.contiguous()) for t in arrays + (maps, val)),
            np.float32(mean.slack),
            jit.as_numpy(need),
            np.float32(1 + side.margin),
            np.float32(TINY),
            jit.as_numpy(bound),
        )
        return bound, need, mean.estimate
    bound = mean.magnitude().add_(radius[cells]).clamp_(max=1.0).mul_(maps).abs_()
    return bound, need & ~_beats(val.unsqueeze(1), bound, side.margin), mean.estimate


def _needed_cells(
    maps,
    bound,
    need,
    cells,
    qfeat,
    val,
    idx,
    grid: FineGrid,
    qmean=None,
    margin: float = BOUND_MARGIN,
):
    """Score, for queries (n,), every one of ``cells`` (m,) that they ``need`` (n, m): whose
    bound (n, m) their best so far does not beat (``maps`` (n, m) are their map values
    there), in one matrix product over the union of those cells (a plain dense product where
    that union is the whole map, as for a flat map over a textureless region).

    Where that union is large (a flat map), each query first scores its ``PROBE_CELLS``
    needed cells of largest estimate ``w * (q . cell mean)`` (``qmean``: q . cell mean
    (n, m), if known): in a flat map the best product is set by the cosines, so a best found
    this way prunes far more of the union than the |w| order would. Only where the union is
    still large after that are the bounds tightened by the cells' projection on
    ``PROJECTION_DIMS`` principal directions (``bounds.CellProjection``, stage f), and each
    query probes its cells of largest such bound: features that are all alike (a random
    network's) leave a few cells after the first probe, and neither the projection nor its
    screen is paid for there. Where the first probe seldom leaves a small union on this
    target (``FineGrid.cheap_probe_pays``: a trained model's broad maps), stage f comes
    first. Either order scores every cell that can hold the best: the same answers."""
    n, rows = qfeat.shape[0], gemm_rows(qfeat)
    used = any_along(need, 0).nonzero().squeeze(1)
    large = used.numel() > knobs.PROBE_UNION
    unit = unit_roundoff(qfeat, grid.cells) if large else None  # only stage f reads it
    projection = None
    if large and not grid.cheap_probe_pays():  # it seldom resolved this grid's unions
        projection = grid.projection(knobs.PROJECTION_DIMS, unit)  # None: stage f is off
    if large and projection is None:
        if qmean is None:
            cosine, columns = grid.mean_cosines(qfeat, cells[used], unit).estimate, None
        else:
            cosine, columns = qmean, used
        probe = _cheap_probe_cells(grid, cosine, columns, maps, need, used)
        val, idx = _probe(rows, probe, maps, bound, need, cells, val, idx, grid, margin)
        used = _still_needed(grid, need, bound, val, margin)
        large = used.numel() > knobs.PROBE_UNION
        grid.record_cheap_probe(resolved=not large)
        if large:
            projection = grid.projection(knobs.PROJECTION_DIMS, unit)
    if large and projection is not None:  # stage f; its bound is also this probe's order
        estimate = projection.cell_bounds(qfeat, cells[used], maps[:, used])
        bound[:, used] = torch.minimum(bound[:, used], estimate)
        need[:, used] &= ~_beats(val.unsqueeze(1), estimate, margin)
        probe = _top_needed(estimate, need, used)
        val, idx = _probe(rows, probe, maps, bound, need, cells, val, idx, grid, margin)
        used = _still_needed(grid, need, bound, val, margin)
    if used.numel() == 0:
        return val, idx
    v, i = _score_cells(rows, n, cells[used], maps[:, used], grid)
    return _better(v, i, val, idx)


def _cheap_probe_cells(grid: FineGrid, cosine, columns, maps, need, used):
    """The first probe's cells (p,) (positions in the block's cells): each query's
    ``PROBE_CELLS`` needed cells of ``used`` (u,) of largest estimate ``w * (q . mean)``,
    with ``cosine`` its q . mean (or estimate) at ``used`` ((n, u), ``columns`` None) or at
    every cell (n, m) (``columns``: ``used``). On the CPU in float32 one pass
    (``search_kernels.probe_top``), with no (n, u) temporaries; equal estimates may pick
    other cells than torch's ``topk``, which changes only the order of the work."""
    k = min(knobs.PROBE_CELLS, used.numel())
    if _fused(grid) and cosine.dtype == torch.float32 and maps.dtype == torch.float32:
        from xres.model import jit
        from xres.model.fast import search_kernels

        if columns is None:
            columns = torch.arange(used.numel())
        picks = torch.empty(need.shape[0], k, dtype=torch.long)
        arrays = (cosine, columns, maps, need, used)
        search_kernels.probe_top(*(jit.as_numpy(t.contiguous()) for t in arrays), picks.numpy())
        return used[torch.unique(picks[picks >= 0])]
    cosine = cosine if columns is None else cosine[:, columns]
    return _top_needed(cosine.mul(maps[:, used]), need, used)


def _top_needed(estimate, need, used):
    """The cells of ``used`` (u,) that are some query's ``PROBE_CELLS`` needed cells of
    largest ``estimate`` (n, u)."""
    estimate = estimate.masked_fill(~need[:, used], float("-inf"))
    top, pick = estimate.topk(min(knobs.PROBE_CELLS, used.numel()), dim=1)
    return used[torch.unique(pick[top > float("-inf")])]


def _probe(rows, probe, maps, bound, need, cells, val, idx, grid, margin):
    """The queries score the cells ``probe`` (p,) (positions in ``cells``); those cells are
    then no longer needed (``need`` updated in place). Returns the new best (val, idx)."""
    if probe.numel() == 0:  # the bound left no cell needed
        return val, idx
    v, i = _score_cells(rows, need.shape[0], cells[probe], maps[:, probe], grid)
    need[:, probe] = False
    return _better(v, i, val, idx)


def _still_needed(grid: FineGrid, need, bound, val, margin) -> torch.Tensor:
    """After a probe: the cells whose ``bound`` (n, m) the queries' new bests beat are no
    longer needed (``need`` in place); returns the cells (u,) some query still needs. On the
    CPU in float32 one pass (``search_kernels.prune_needs``), the same bits."""
    if _fused(grid) and bound.dtype == torch.float32 and val.dtype == torch.float32:
        from xres.model import jit
        from xres.model.fast import search_kernels

        union = torch.empty(need.shape[1], dtype=torch.bool)
        search_kernels.prune_needs(
            jit.as_numpy(need),
            jit.as_numpy(bound.contiguous()),
            jit.as_numpy(val.contiguous()),
            np.float32(1 + margin),
            np.float32(TINY),
            jit.as_numpy(union),
        )
        return union.nonzero().squeeze(1)
    need &= ~_beats(val.unsqueeze(1), bound, margin)
    return any_along(need, 0).nonzero().squeeze(1)


def _score_cells(rows, n, ids, maps, grid: FineGrid):
    """Best product ``map * cos`` of each of n queries (fine features ``rows``, padded to at
    least ``GEMM_ROWS``) over every fine position of the cells ``ids`` (m,), their map
    values ``maps`` (n, m); the lowest flat index among equal products (``_best``). A cell
    that the query did not need may be among them: its bound is beaten by the query's best,
    so it cannot win the merge."""
    r2, m = grid.ratio**2, ids.shape[0]
    panel = grid.cells.view(grid.cells.shape[0], -1).index_select(0, ids)
    cos = (rows @ panel.view(m * r2, -1).t())[:n].view(n, m, r2)
    return _best(cos, maps, None, grid.origins(ids), grid.offsets)


# -- shared by both steps -----------------------------------------------------------------------
def _best(cos, weight, ignore, origins, offsets):
    """Max over cells x fine positions of weight * cos; lowest flat index among ties.

    cos (nq, m, r*r) (overwritten), weight and ignore (nq, m) (True: leave out; None: none),
    origins (nq, m) (or broadcastable) the cells' first flat indices, offsets (r*r,) their
    positions'. The maximum needs no indices (cheaper); only the few cells that reach a
    query's best are searched for the position: inside a cell row-major order is flat order,
    so its first position of the best product, then the lowest of those over the cells."""
    products = cos.mul_(weight.unsqueeze(2))
    cell_best = products.amax(dim=2)  # (nq, m)
    if ignore is not None:
        cell_best.masked_fill_(ignore, float("-inf"))
    v = cell_best.amax(dim=1)
    query, cell = ((cell_best == v.unsqueeze(1)) & (v > float("-inf")).unsqueeze(1)).nonzero(
        as_tuple=True
    )
    position = (products[query, cell] == v[query].unsqueeze(1)).byte().argmax(dim=1)
    flat = origins.expand_as(cell_best)[query, cell] + offsets[position]
    i = torch.full_like(v, NO_INDEX, dtype=torch.long)
    return v, i.scatter_reduce_(0, query, flat, "amin")


def _better(v, i, val, idx):
    """The better of two (value, flat index) answers per query: the larger value, and on
    equal values the lower index, as the dense argmax."""
    better = (v > val) | ((v == val) & (i < idx))
    return torch.where(better, v, val), torch.where(better, i, idx)


def _fused(grid: FineGrid) -> bool:
    """Whether the full search's per-cell tests run fused (``search_kernels``), by the coarse
    passes' rule (``coarse.fused_on_cpu``: CPU, float32, ``knobs.CPU_KERNELS``), else as torch
    steps (a GPU, fp16 features)."""
    return fused_on_cpu(grid.cells)


def _score_dtype(grid: FineGrid) -> torch.dtype:
    """Products of float32 map values and fine cosines, as in the dense reference."""
    return torch.promote_types(torch.float32, grid.cells.dtype)
