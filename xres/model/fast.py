"""The memory-frugal, pruned path: the same matches and scores as the dense reference.

Coarse stage (``coarse_stats``): the filtered correlation ``C2 = MM(MM(C0))`` (XRCNet's
consensus is the identity) is never needed whole. Mutual matching only needs, for each pass,
the maximum of every A cell over B and of every B cell over A, so these maxima are computed
tile by tile over rows of A; any entry of C2 is then rebuilt on demand from the two coarse
feature vectors and the stored maxima. When the whole tensor fits the memory budget it is
built once and filtered in place instead (always so with learned consensus, whose 4D
convolutions need the whole tensor).

Alongside, each A cell keeps its row sum of C2, the K target cells of largest |C2| and the
(K+1)-th largest |C2| (a bound on all the others); each B cell the same for its column.

Fine stage (``fast_best_matches``): a query's coarse map is the bilinear mix of (up to) four
C2 rows divided by its sum; its value at a target cell bounds the score of the cell's fine
positions, because fine correlations are cosines (|cos| <= 1). Candidates are the union of the
corners' top-K cells; every other cell is bounded by ``sum_k w_k * bound_k / |sum|``. The
search evaluates the candidates with the largest |weight| first and stops as soon as the best
product beats every bound; queries it cannot settle (e.g. a query whose map is all zero) fall
back to the dense search. The argmax is therefore that of the dense search; ties go to the
lowest flat index, as ``torch.max`` does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from xres.model.mutual import MUTUAL_EPS
from xres.model.reweight import ROW_EPS, bilinear_corners

TOP_K = 16  # top cells kept per row / column of C2
GROUP_TOP = 4  # per corner row, cells shared by the queries of a source cell in step 1
QUERY_BATCH = 2048
BOUND_MARGIN = 1e-5  # relative; far above float32 rounding of the bounds
ORDERED_CELLS = 256  # cells visited in order before a query falls back to the dense product
DEFAULT_TILE_BYTES = 32 << 20  # temporaries per tile


@dataclass
class CoarseStats:
    """What the fine stage needs of the final 4D correlation, (A cells) x (B cells).

    Flat cell index = y * width + x. ``full`` is C2 (La, Lb) when it was kept whole.
    """

    coarse_A: torch.Tensor  # (La, C) normalised coarse features
    coarse_B: torch.Tensor  # (Lb, C)
    shape: tuple[int, int, int, int]  # hA, wA, hB, wB
    max0_row: torch.Tensor | None = None
    max0_col: torch.Tensor | None = None
    max1_row: torch.Tensor | None = None
    max1_col: torch.Tensor | None = None
    full: torch.Tensor | None = None
    max2_row: torch.Tensor | None = None  # per A cell: max over B of C2 (partial selection)
    row_sum: torch.Tensor | None = None
    row_top: torch.Tensor | None = None  # (La, K) B cells, by decreasing |C2|
    row_top_mag: torch.Tensor | None = None  # (La, K) their |C2|
    row_bound: torch.Tensor | None = None  # (La,)
    col_sum: torch.Tensor | None = None
    col_top: torch.Tensor | None = None  # (Lb, K) A cells
    col_top_mag: torch.Tensor | None = None
    col_bound: torch.Tensor | None = None
    info: dict = field(default_factory=dict)

    def to(self, device: torch.device) -> "CoarseStats":
        moved = {k: (v.to(device) if isinstance(v, torch.Tensor) else v)
                 for k, v in self.__dict__.items()}
        return CoarseStats(**moved)

    def nbytes(self) -> int:
        return sum(v.numel() * v.element_size() for v in self.__dict__.values()
                   if isinstance(v, torch.Tensor))


def mm_block(c: torch.Tensor, max_row: torch.Tensor, max_col: torch.Tensor) -> torch.Tensor:
    """Mutual matching of a block given the maxima of its rows (over B) and columns (over A);
    the same operations, in the same order, as ``mutual_matching``."""
    ratio_a = c / (max_row.unsqueeze(-1) + MUTUAL_EPS)
    ratio_b = c / (max_col.unsqueeze(-2) + MUTUAL_EPS)
    return c * (ratio_a * ratio_b)


def _flat(features: torch.Tensor) -> torch.Tensor:
    """(1, C, h, w) -> (h * w, C)."""
    return features[0].reshape(features.shape[1], -1).t().contiguous()


def coarse_stats(coarse_A: torch.Tensor, coarse_B: torch.Tensor, budget_bytes: int,
                 tile_bytes: int = DEFAULT_TILE_BYTES, filtered: torch.Tensor | None = None,
                 top_k: int = TOP_K) -> CoarseStats:
    """Statistics of ``C2 = MM(MM(coarse_A . coarse_B))`` within a memory budget.

    Args:
        coarse_A, coarse_B: (1, C, h, w) L2-normalised coarse features.
        budget_bytes: the most bytes of correlation to hold at once; the whole C2 is kept
            when it fits (with one tile of temporaries), else it is processed tile by tile.
        filtered: an already filtered C2 (e.g. after learned consensus), kept whole.
    """
    _, _, ha, wa = coarse_A.shape
    _, _, hb, wb = coarse_B.shape
    fa, fb = _flat(coarse_A), _flat(coarse_B)
    la, lb = fa.shape[0], fb.shape[0]
    stats = CoarseStats(fa, fb, (ha, wa, hb, wb))
    elem = fa.element_size()
    rows_per_tile = max(1, min(la, tile_bytes // max(1, 4 * lb * elem)))
    k = min(top_k, lb, la)
    if filtered is not None:
        stats.full = filtered.reshape(la, lb)
        stats.info["mode"] = "whole (given)"
    elif la * lb * elem + 4 * rows_per_tile * lb * elem <= budget_bytes:
        full = torch.bmm(fa.unsqueeze(0), fb.t().unsqueeze(0))[0]  # as correlation_4d
        for name in ("0", "1"):
            max_row, max_col = full.max(dim=1).values, full.max(dim=0).values
            setattr(stats, f"max{name}_row", max_row)
            setattr(stats, f"max{name}_col", max_col)
            for r0 in range(0, la, rows_per_tile):  # in place, one tile of temporaries
                r1 = min(la, r0 + rows_per_tile)
                full[r0:r1] = mm_block(full[r0:r1], max_row[r0:r1], max_col)
        stats.full = full
        stats.info["mode"] = "whole (in place)"
    else:
        stats.info["mode"] = f"tiled ({rows_per_tile} rows per tile)"
        for level in (0, 1):
            max_row = fa.new_empty(la)
            max_col = None
            for r0 in range(0, la, rows_per_tile):
                r1 = min(la, r0 + rows_per_tile)
                block = rows_block(stats, r0, r1, level)
                max_row[r0:r1] = block.max(dim=1).values
                tile_col = block.max(dim=0).values
                max_col = tile_col if max_col is None else torch.maximum(max_col, tile_col)
            setattr(stats, f"max{level}_row", max_row)
            setattr(stats, f"max{level}_col", max_col)
    _summaries(stats, rows_per_tile, k)
    stats.info.update(cells_A=la, cells_B=lb, tile_rows=rows_per_tile,
                      bytes=stats.nbytes())
    return stats


def rows_block(stats: CoarseStats, r0: int, r1: int, level: int = 2) -> torch.Tensor:
    """Rows r0:r1 (A cells) of C0, C1 or C2 against every B cell."""
    if stats.full is not None and level == 2:
        return stats.full[r0:r1]
    block = torch.mm(stats.coarse_A[r0:r1], stats.coarse_B.t())
    if level >= 1:
        block = mm_block(block, stats.max0_row[r0:r1], stats.max0_col)
    if level >= 2:
        block = mm_block(block, stats.max1_row[r0:r1], stats.max1_col)
    return block


def c2_block(stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor,
             source_is_A: bool = True) -> torch.Tensor:
    """C2 between each query's corner cells (nq, 4) and its target cells (nq, m): (nq, 4, m).

    With ``source_is_A`` corners are A cells and targets B cells, else the reverse. Rebuilt
    from the coarse features and the stored maxima when C2 is not kept whole.
    """
    nq, m = cells.shape
    a, b = (corners, cells) if source_is_A else (cells, corners)
    if stats.full is not None:
        lb = stats.full.shape[1]
        if source_is_A:
            flat = corners.unsqueeze(2) * lb + cells.unsqueeze(1)
        else:
            flat = cells.unsqueeze(1) * lb + corners.unsqueeze(2)
        return stats.full.view(-1).take(flat)
    src_feat = (stats.coarse_A if source_is_A else stats.coarse_B)[corners]  # (nq, 4, C)
    tgt_feat = (stats.coarse_B if source_is_A else stats.coarse_A)[cells]  # (nq, m, C)
    c = torch.bmm(src_feat, tgt_feat.transpose(1, 2))
    if source_is_A:
        rows, cols = (lambda v: v[corners].unsqueeze(2)), (lambda v: v[cells].unsqueeze(1))
    else:
        rows, cols = (lambda v: v[cells].unsqueeze(1)), (lambda v: v[corners].unsqueeze(2))
    for level in ("0", "1"):
        max_row = rows(getattr(stats, f"max{level}_row"))  # per A cell
        max_col = cols(getattr(stats, f"max{level}_col"))  # per B cell
        c = c * ((c / (max_row + MUTUAL_EPS)) * (c / (max_col + MUTUAL_EPS)))
    return c


def c2_rows(stats: CoarseStats, cells: torch.Tensor, source_is_A: bool = True) -> torch.Tensor:
    """Whole C2 rows (A cells, over B) or columns (B cells, over A) of the given cells."""
    if stats.full is not None:
        return stats.full[cells] if source_is_A else stats.full[:, cells].t()
    src = stats.coarse_A if source_is_A else stats.coarse_B
    tgt = stats.coarse_B if source_is_A else stats.coarse_A
    c = src[cells] @ tgt.t()
    for level in ("0", "1"):
        max_row, max_col = getattr(stats, f"max{level}_row"), getattr(stats, f"max{level}_col")
        if source_is_A:
            max_row, max_col = max_row[cells].unsqueeze(1), max_col.unsqueeze(0)
        else:
            max_row, max_col = max_row.unsqueeze(0), max_col[cells].unsqueeze(1)
        c = c * ((c / (max_row + MUTUAL_EPS)) * (c / (max_col + MUTUAL_EPS)))
    return c


def _full_maps(stats, corners, weights, source_is_A, total):
    """Coarse maps over every target cell, (nq, Lt), from whole C2 rows, divided by ``total``
    (the same per-query sum the other steps use, so values compare across steps)."""
    uniq, inv = torch.unique(corners, return_inverse=True)
    rows = c2_rows(stats, uniq, source_is_A).float()
    maps = rows[inv[:, 0]] * weights[:, :1]
    for k in range(1, 4):  # the same sum of four terms as the dense reference, term by term
        maps += rows[inv[:, k]] * weights[:, k:k + 1]
    return maps / total[:, None]


def _summaries(stats: CoarseStats, rows_per_tile: int, k: int) -> None:
    """Row/column sums, top-k cells and (k+1)-th |value| bounds, and the max per A cell."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    dev = stats.coarse_A.device
    stats.max2_row = torch.empty(la, device=dev)
    # sums in float64: a map whose values nearly cancel is normalised by an accurate sum
    stats.row_sum = torch.empty(la, dtype=torch.float64, device=dev)
    stats.row_top = torch.empty(la, k, dtype=torch.long, device=dev)
    stats.row_top_mag = torch.empty(la, k, device=dev)
    stats.row_bound = torch.zeros(la, device=dev)
    col_sum = torch.zeros(lb, dtype=torch.float64, device=dev)
    col_vals = col_idx = None
    for r0 in range(0, la, rows_per_tile):
        r1 = min(la, r0 + rows_per_tile)
        block = rows_block(stats, r0, r1).float()
        stats.max2_row[r0:r1] = block.max(dim=1).values
        stats.row_sum[r0:r1] = block.sum(dim=1, dtype=torch.float64)
        mag = block.abs()
        vals, idx = mag.topk(min(k + 1, lb), dim=1)
        stats.row_top[r0:r1] = idx[:, :k]
        stats.row_top_mag[r0:r1] = vals[:, :k]
        if lb > k:
            stats.row_bound[r0:r1] = vals[:, k]
        col_sum += block.sum(dim=0, dtype=torch.float64)
        tv, ti = mag.topk(min(k + 1, r1 - r0), dim=0)
        ti = ti + r0
        if col_vals is not None:
            tv, pos = torch.cat([col_vals, tv]).topk(min(k + 1, col_vals.shape[0] + tv.shape[0]), dim=0)
            ti = torch.gather(torch.cat([col_idx, ti]), 0, pos)
        col_vals, col_idx = tv, ti
    stats.col_sum = col_sum
    stats.col_top = col_idx[:k].t().contiguous()
    stats.col_top_mag = col_vals[:k].t().contiguous()
    stats.col_bound = col_vals[k] if la > k else torch.zeros(lb, device=dev)


def fast_best_matches(stats: CoarseStats, features_S: torch.Tensor, features_T: torch.Tensor,
                      queries_fine: torch.Tensor, ratio: int, source_is_A: bool = True,
                      counters: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact argmax and score of the DualRC map for each query, with pruning.

    Same contract as ``reweight.dense_best_matches``: matches (N, 2) long x y in the target
    fine grid, scores (N,). ``counters`` (optional) receives how many queries each step settled.

    Steps, each only for the queries the previous ones left open:
    1. group: queries of one source coarse cell share the union of their corner rows' top
       ``GROUP_TOP`` cells, scored in one matrix product per group;
    2. candidates: each query's corner rows' top ``TOP_K`` cells;
    3. ordered: the whole map, cells by decreasing |weight| (dense product for flat maps).
    """
    n = queries_fine.shape[0]
    dev = features_T.device
    if n == 0:
        return queries_fine.new_zeros((0, 2)), features_T.new_zeros((0,))
    uniq, inverse = torch.unique(queries_fine.to(dev), dim=0, return_inverse=True)
    ha, wa, hb, wb = stats.shape
    hs, ws, ht, wt = (ha, wa, hb, wb) if source_is_A else (hb, wb, ha, wa)
    side = _Side(stats, source_is_A, ratio, hs, ws, ht, wt, features_S, features_T)
    count = counters if counters is not None else {}
    best_idx = torch.empty(uniq.shape[0], dtype=torch.long, device=dev)
    best_val = torch.empty(uniq.shape[0], device=dev)
    for start in range(0, uniq.shape[0], QUERY_BATCH):
        q = uniq[start:start + QUERY_BATCH]
        weights, corners = bilinear_corners(q, ratio, hs, ws)  # (nq, 4)
        total = ((weights.double() * side.sums[corners]).sum(dim=1) + ROW_EPS).float()
        qfeat = side.query_features(q)
        tick = time.perf_counter()
        val, idx, bound = _group_step(side, q, weights, corners, total, qfeat)
        count["t_group"] = count.get("t_group", 0.0) + time.perf_counter() - tick
        tick = time.perf_counter()
        todo = (~_beats(val, bound)).nonzero().squeeze(1)
        count["group"] = count.get("group", 0) + q.shape[0] - todo.numel()
        if todo.numel():
            v, i, settled = _candidate_step(side, weights[todo], corners[todo], total[todo],
                                            qfeat[todo], val[todo], idx[todo])
            val[todo], idx[todo] = v, i
            count["candidates"] = count.get("candidates", 0) + int(settled.sum())
            todo = todo[~settled]
        count["t_candidates"] = count.get("t_candidates", 0.0) + time.perf_counter() - tick
        tick = time.perf_counter()
        if todo.numel():
            count["ordered"] = count.get("ordered", 0) + int(todo.numel())
            val[todo], idx[todo] = _ordered(stats, qfeat[todo], q[todo], total[todo],
                                            val[todo], idx[todo], side)
        count["t_ordered"] = count.get("t_ordered", 0.0) + time.perf_counter() - tick
        best_val[start:start + q.shape[0]] = val
        best_idx[start:start + q.shape[0]] = idx
    matches = torch.stack([best_idx % side.wf, best_idx // side.wf], dim=1)
    return matches[inverse], best_val[inverse]


def _beats(value: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """value > bound with a relative margin: a product that only ties a bound (up to rounding)
    is not settled, so exact ties with unvisited cells are resolved like the dense argmax."""
    return value > bound * (1 + BOUND_MARGIN) + 1e-30


class _Side:
    """One search direction: which statistics, grids and features play source and target."""

    def __init__(self, stats, source_is_A, ratio, hs, ws, ht, wt, features_S, features_T):
        self.stats, self.source_is_A, self.ratio = stats, source_is_A, ratio
        self.hs, self.ws, self.ht, self.wt = hs, ws, ht, wt
        self.top = stats.row_top if source_is_A else stats.col_top
        self.top_mag = stats.row_top_mag if source_is_A else stats.col_top_mag
        self.bound = stats.row_bound if source_is_A else stats.col_bound
        self.sums = stats.row_sum if source_is_A else stats.col_sum
        _, c, self.hf, self.wf = features_T.shape
        self.hfs, self.wfs = features_S.shape[2:]
        self.fs = features_S[0].reshape(c, -1)
        # (Lf + 1, C): rows gather fast; the extra zero row stands for "no cell"
        self.ft_rows = torch.cat([features_T[0].reshape(c, -1).t(),
                                  features_T.new_zeros(1, c)]).contiguous()
        self.no_cell = ht * wt
        self.features_T = features_T
        self._cell_bounds = None

    def cell_bounds(self):
        """(mean, radius) of the target's fine features per coarse cell, computed once."""
        if self._cell_bounds is None:
            self._cell_bounds = cell_bounds(self.features_T, self.ratio)
        return self._cell_bounds

    def query_features(self, q):
        flat = q[:, 1].clamp(max=self.hfs - 1) * self.wfs + q[:, 0].clamp(max=self.wfs - 1)
        return self.fs[:, flat].t()

    def weights_at(self, corners, weights, total, cells):
        """Normalised map values at cells (nq, m); ``no_cell`` entries give 0 and mag -1."""
        missing = cells >= self.no_cell
        w = _map_values(self.stats, corners, weights, cells.clamp(max=self.no_cell - 1),
                        self.source_is_A) / total[:, None]
        w = w.masked_fill(missing, 0.0)
        return w, w.abs().masked_fill(missing, -1.0)


def _group_step(side: _Side, q, weights, corners, total, qfeat):
    """Score every query of a source coarse cell against the union of the top ``GROUP_TOP``
    cells of that cell's four corner rows. Returns value, index and the bound on the rest."""
    r, ws = side.ratio, side.ws
    gid = (q[:, 1] // r) * ws + q[:, 0] // r
    slot = (q[:, 1] % r) * r + q[:, 0] % r
    groups, ginv = torch.unique(gid, return_inverse=True)
    gx, gy = groups % ws, groups // ws
    gx1, gy1 = (gx + 1).clamp(max=ws - 1), (gy + 1).clamp(max=side.hs - 1)
    gcorners = torch.stack([gy * ws + gx, gy * ws + gx1, gy1 * ws + gx, gy1 * ws + gx1], 1)
    t = min(GROUP_TOP, side.top.shape[1])
    cells = _compact_unique(side.top[gcorners][:, :, :t].reshape(groups.shape[0], -1),
                            side.no_cell)  # (ng, U)
    nq, ng, u = q.shape[0], groups.shape[0], cells.shape[1]
    qcells = cells[ginv]  # (nq, U)
    w, mag = side.weights_at(corners, weights, total, qcells)
    # one product per group: its (up to r*r) queries against the fine cells of its cells
    flat_g = _fine_cells(cells, side.wt, r, side.wf, side.no_cell, side.ft_rows.shape[0] - 1)  # (ng, U*r*r)
    feats = torch.index_select(side.ft_rows, 0, flat_g.reshape(-1)).view(ng, u * r * r, -1)
    qg = qfeat.new_zeros(ng, r * r, qfeat.shape[1])
    qg[ginv, slot] = qfeat
    cos = torch.bmm(qg, feats.transpose(1, 2))[ginv, slot]  # (nq, U*r*r)
    val, idx = _best(cos.view(nq, u, r * r), w, mag, flat_g[ginv])
    # any other cell is outside each corner's top t: |C2| <= the corner's t-th... (t+1)-th value
    if t < side.top.shape[1]:
        rest = side.top_mag[corners][:, :, t]
    else:
        rest = side.bound[corners]
    bound = (weights * rest).sum(dim=1) / total.abs()
    return val, idx, bound


def _candidate_step(side: _Side, weights, corners, total, qfeat, val, idx, chunk: int = 4,
                    most: int = 16):
    """Each query against the union of its corners' top ``TOP_K`` cells, visited by decreasing
    |weight| ``chunk`` cells at a time, at most ``most`` cells (flatter maps go on to the
    ordered step). Returns value, index and whether it is settled."""
    cells = _compact_unique(side.top[corners].reshape(corners.shape[0], -1), side.no_cell)
    w, mag = side.weights_at(corners, weights, total, cells)
    mag, order = mag.sort(dim=1, descending=True)
    cells, w = torch.gather(cells, 1, order), torch.gather(w, 1, order)
    outside = (weights * side.bound[corners]).sum(dim=1) / total.abs()
    live = torch.arange(cells.shape[0], device=cells.device)
    settled = torch.zeros(cells.shape[0], dtype=torch.bool, device=cells.device)
    for lo in range(0, min(most, cells.shape[1]), chunk):
        hi = min(cells.shape[1], lo + chunk)
        v, i = _score_cells_chunked(qfeat[live], cells[live, lo:hi].clamp(max=side.no_cell - 1),
                                    w[live, lo:hi], mag[live, lo:hi], side.ft_rows, side.wt,
                                    side.ratio, side.wf)
        better = (v > val[live]) | ((v == val[live]) & (i < idx[live]))
        val[live] = torch.where(better, v, val[live])
        idx[live] = torch.where(better, i, idx[live])
        nxt = mag[live, hi] if hi < cells.shape[1] else torch.full_like(v, -1.0)
        ok = _beats(val[live], torch.maximum(nxt, outside[live]))
        settled[live[ok]] = True
        live = live[~ok]
        if live.numel() == 0:
            break
    return val, idx, settled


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


def _fine_cells(cells, wt, ratio, wf, lt, missing):
    """Flat fine indices of the ratio x ratio fine cells of coarse cells (n, m) -> (n, m*r*r);
    a cell index >= ``lt`` (no cell) maps to ``missing``."""
    n, m = cells.shape
    offsets = (torch.arange(ratio, device=cells.device).repeat_interleave(ratio) * wf
               + torch.arange(ratio, device=cells.device).repeat(ratio))
    base = (cells // wt) * (ratio * wf) + (cells % wt) * ratio
    flat = base.unsqueeze(2) + offsets
    flat = torch.where((cells >= lt).unsqueeze(2), missing, flat)
    return flat.reshape(n, m * ratio * ratio)


def _best(cos, weight, mag, flat):
    """Max over cells x fine positions of weight * cos; lowest flat index among ties.

    cos (nq, m, r*r), weight and mag (nq, m) (mag < 0 = ignore), flat (nq, m*r*r)."""
    nq, m, r2 = cos.shape
    prod = (cos * weight.unsqueeze(2)).masked_fill((mag < 0).unsqueeze(2), float("-inf"))
    prod = prod.view(nq, m * r2)
    v, arg = prod.max(dim=1)
    i = flat.gather(1, arg.unsqueeze(1)).squeeze(1)
    runner_up = prod.scatter(1, arg.unsqueeze(1), float("-inf")).max(dim=1).values
    ties = runner_up == v
    if ties.any():  # lowest flat index among equal maxima, like the dense argmax
        t = ties.nonzero().squeeze(1)
        big = torch.full_like(flat[t], 1 << 62)
        i[t] = torch.where(prod[t] == v[t].unsqueeze(1), flat[t], big).min(dim=1).values
    return v, i


def _map_values(stats, corners, weights, cells, source_is_A):
    """Unnormalised coarse map (sum_k w_k C2 row_k) at target cells (nq, m)."""
    vals = c2_block(stats, corners, cells, source_is_A)
    return (vals.float() * weights.unsqueeze(2)).sum(dim=1)


def _score_cells_chunked(qfeat, cells, weight, mag, ft_rows, wt, ratio, wf,
                         chunk_bytes=DEFAULT_TILE_BYTES // 2):
    """``_score_cells`` over query chunks that keep the gathered features within a budget."""
    per_query = cells.shape[1] * ratio * ratio * ft_rows.shape[1] * ft_rows.element_size()
    step = max(1, chunk_bytes // max(1, per_query))
    parts = [_score_cells(qfeat[i:i + step], cells[i:i + step], weight[i:i + step],
                          mag[i:i + step], ft_rows, wt, ratio, wf)
             for i in range(0, cells.shape[0], step)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def _score_cells(qfeat, cells, weight, mag, ft_rows, wt, ratio, wf):
    """Best product over the fine positions of the given coarse cells: (value, flat index).

    Cells with ``mag < 0`` (repeats) are ignored.
    """
    nq, m = cells.shape
    flat = _fine_cells(cells, wt, ratio, wf, 1 << 62, 0)  # every cell is a real one here
    feats = torch.index_select(ft_rows, 0, flat.reshape(-1)).view(nq, m * ratio * ratio, -1)
    cos = torch.bmm(feats, qfeat.unsqueeze(2)).view(nq, m, ratio * ratio)
    return _best(cos, weight, mag, flat)


def _dense_rows(maps, qfeat, ft_rows, ratio, ht, wt):
    """Dense argmax of normalised maps (nq, Lt) times the full fine correlation."""
    up = maps.view(-1, ht, wt).repeat_interleave(ratio, 1).repeat_interleave(ratio, 2)
    lf = ht * ratio * wt * ratio  # ft_rows may carry an extra zero row
    prod = up.reshape(maps.shape[0], -1) * (qfeat @ ft_rows[:lf].t())
    return prod.max(dim=1)


def cell_bounds(features: torch.Tensor, ratio: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean fine feature of each coarse cell (Lt, C) and the largest distance of the cell's
    fine features from it (Lt,): for a unit query q, ``|q . f| <= |q . mean| + radius``."""
    _, c, hf, wf = features.shape
    blocks = features[0].reshape(c, hf // ratio, ratio, wf // ratio, ratio)
    blocks = blocks.permute(1, 3, 2, 4, 0).reshape(-1, ratio * ratio, c)  # (Lt, r*r, C)
    mean = blocks.mean(dim=1)
    radius = (blocks - mean.unsqueeze(1)).norm(dim=2).max(dim=1).values
    return mean, radius


def _ordered(stats, qfeat, q, total, val, idx, side, step_cells: int = 32):
    """Exact search over the whole coarse map for the queries the candidates left open.

    Each target cell's products are bounded by ``|weight| * min(1, |q . mean| + radius)``
    (``cell_bounds``); cells are visited by decreasing bound, ``step_cells`` at a time, until
    the best product beats the next bound. A query still open after ``ORDERED_CELLS`` cells
    (a flat map) gets the dense product, cheaper from there.
    """
    ratio, ht, wt = side.ratio, side.ht, side.wt
    lt = ht * wt
    visit = min(lt, ORDERED_CELLS)
    mean, radius = side.cell_bounds()
    per_query = lt * 4 * 16 + ht * wt * ratio * ratio * 8  # corner rows, maps, dense product
    step = max(1, DEFAULT_TILE_BYTES // per_query)
    out_v, out_i = val.clone(), idx.clone()
    for s0 in range(0, q.shape[0], step):
        sl = slice(s0, s0 + step)
        weights, corners = bilinear_corners(q[sl], side.ratio, side.hs, side.ws)
        maps = _full_maps(stats, corners, weights, side.source_is_A, total[sl])
        qf = qfeat[sl]
        cos_bound = ((qf @ mean.t()).abs() + radius).clamp(max=1.0)
        bound = maps.abs() * cos_bound
        bound_sorted, order = bound.topk(min(lt, visit + 1), dim=1)
        v, i = out_v[sl].clone(), out_i[sl].clone()
        live = torch.arange(weights.shape[0], device=q.device)
        for lo in range(0, visit, step_cells):
            hi = min(visit, lo + step_cells)
            cells = order[live, lo:hi]
            cv, ci = _score_cells(qf[live], cells, torch.gather(maps[live], 1, cells),
                                  bound_sorted[live, lo:hi], side.ft_rows, wt, ratio, side.wf)
            better = (cv > v[live]) | ((cv == v[live]) & (ci < i[live]))
            v[live] = torch.where(better, cv, v[live])
            i[live] = torch.where(better, ci, i[live])
            if hi == lt:  # every cell visited
                live = live[:0]
                break
            live = live[~_beats(v[live], bound_sorted[live, hi])]
            if live.numel() == 0:
                break
        if live.numel():
            v[live], i[live] = _dense_rows(maps[live], qf[live], side.ft_rows, ratio, ht, wt)
        out_v[sl], out_i[sl] = v, i
    return out_v, out_i
