"""The memory-frugal, pruned path: the same matches and scores as the dense reference.

Coarse stage (``coarse_stats``): the filtered correlation ``C2 = MM(MM(C0))`` (XRCNet's
consensus is the identity) is never needed whole. Mutual matching only needs, for each pass,
the maximum of every A cell over B and of every B cell over A, so these maxima are computed
tile by tile over rows of A; any entry of C2 is then rebuilt on demand from the two coarse
feature vectors and the stored maxima. When the whole tensor fits the memory budget it is
built once and filtered in place instead (always so with learned consensus, whose 4D
convolutions need the whole tensor).

Alongside, each A cell keeps its row sum of C2, the K target cells of largest |C2|, the
(K+1)-th largest |C2| (a bound on all the others) and the max |C2| over each strip of
``STRIP`` consecutive B cells; each B cell the same for its column.

Fine stage (``fast_best_matches``): a query's coarse map is the bilinear mix of (up to) four
C2 rows divided by its sum; its value at a target cell bounds the score of the cell's fine
positions, because fine correlations are cosines (|cos| <= 1). Each image's fine features are
laid out cell by cell (``FineGrid``), so a cell's r x r features are one block to gather.

1. group search: the queries of one source coarse cell share their four corner rows, hence
   one candidate list (the union of the rows' top-K cells); every other cell is bounded by
   ``sum_k w_k * bound_k / |sum|``. Round by round, each group scores the few candidates of
   largest |weight| that one of its queries still needs, in one matrix product; a query is
   settled as soon as its own best product beats all its remaining bounds.
2. full search, for the queries left open (flat or broad maps): whole strips, then cells,
   are pruned per group from the corner rows' strip maxima and values alone; the exact map
   values of the cells left are computed. Where a block of queries needs many cells, each
   query first scores its few needed cells of largest estimate ``weight * (q . cell mean)``
   (in a flat map the cosines decide, so this finds a high best early); then every cell
   whose bound (|weight|, or |weight| times a cosine bound from the cell's mean fine feature
   and radius) its best does not beat is scored, a block of queries in one matrix product
   over the union of their cells.

The argmax is therefore that of the dense search; ties go to the lowest flat index, as
``torch.max`` does (a cell that only ties a bound, within a margin above float32 rounding,
is scored).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from xres.model.mutual import MUTUAL_EPS
from xres.model.reweight import ROW_EPS, bilinear_corners

TOP_K = 32  # top cells kept per row / column of C2
GROUP_CELLS = 3  # candidate cells a group scores per round in step 1
GROUP_ROUNDS = 8  # rounds of step 1 before the open queries go to step 2 (full search)
TIGHTEN_SHARE = 1 / 8  # step 2: the cosine bound too when |weight| leaves more cells
FULL_CHUNK_GROUPS = 8  # step 2: groups at a time (few: their cells' union stays small)
STRIP = 16  # consecutive target cells (flat order) whose max |C2| is kept per row / column
NEEDED_BLOCK = 64  # step 2: queries scored together over the union of their needed cells
PROBE_UNION = 512  # step 2: a union of more needed cells than this is first probed (flat maps)
PROBE_CELLS = 4  # step 2: cells per query in that probe
QUERY_BATCH = 4096
BOUND_MARGIN = 1e-5  # relative; far above float32 rounding of the bounds
# the margin in units of the coarsest rounding of the operands (fp16 or TF32 products):
# C2 = C0 (C0 / max) (C0 / max) rounds about 5 times, and two computations of one entry
# (a tile's and a rebuilt one) may each round the other way
MARGIN_UNITS = 16
TF32_UNIT = 2.0**-11  # unit roundoff of TF32's 10-bit mantissa
DEFAULT_TILE_BYTES = 32 << 20  # temporaries per tile
# fine cosines come from matrix products of at least this many rows: products of fewer rows
# take another kernel, whose last bits differ from the reference's (which breaks near-ties)
GEMM_ROWS = 16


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
    row_bound: torch.Tensor | None = None  # (La,)
    col_sum: torch.Tensor | None = None
    col_top: torch.Tensor | None = None  # (Lb, K) A cells
    col_bound: torch.Tensor | None = None
    row_strip: torch.Tensor | None = None  # (La, ceil(Lb / STRIP)) max |C2| per strip of B
    col_strip: torch.Tensor | None = None  # (Lb, ceil(La / STRIP)) max |C2| per strip of A
    info: dict = field(default_factory=dict)

    def to(self, device: torch.device) -> CoarseStats:
        moved = {
            k: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for k, v in self.__dict__.items()
        }
        return CoarseStats(**moved)

    def nbytes(self) -> int:
        return sum(
            v.numel() * v.element_size()
            for v in self.__dict__.values()
            if isinstance(v, torch.Tensor)
        )


def unit_roundoff(*tensors: torch.Tensor) -> float:
    """The largest unit roundoff of products of these tensors: their dtype's (fp16 2^-11,
    bf16 2^-8, fp32 2^-24), or TF32's where fp32 CUDA products may use it."""
    unit = max(torch.finfo(t.dtype).eps / 2 for t in tensors)
    if (
        any(t.is_cuda and t.dtype == torch.float32 for t in tensors)
        and torch.backends.cuda.matmul.allow_tf32
    ):
        unit = max(unit, TF32_UNIT)
    return unit


def bound_margin(*tensors: torch.Tensor) -> float:
    """The relative margin by which a product must beat a bound (``_beats``), for products
    of ``tensors`` (coarse features, fine features): ``BOUND_MARGIN`` in fp32 (unchanged on
    the CPU), ``MARGIN_UNITS`` roundoffs of fp16 or TF32 where those are active (a cosine
    of unit vectors then exceeds 1, and two computations of one C2 entry differ, by a few
    of their roundoffs)."""
    return max(BOUND_MARGIN, MARGIN_UNITS * unit_roundoff(*tensors))


def mm_block(c: torch.Tensor, max_row: torch.Tensor, max_col: torch.Tensor) -> torch.Tensor:
    """Mutual matching of a block given the maxima of its rows (over B) and columns (over A);
    the same operations, in the same order, as ``mutual_matching``."""
    ratio_a = c / (max_row.unsqueeze(-1) + MUTUAL_EPS)
    ratio_b = c / (max_col.unsqueeze(-2) + MUTUAL_EPS)
    return c * (ratio_a * ratio_b)


def _flat(features: torch.Tensor) -> torch.Tensor:
    """(1, C, h, w) -> (h * w, C)."""
    return features[0].reshape(features.shape[1], -1).t().contiguous()


def coarse_stats(
    coarse_A: torch.Tensor,
    coarse_B: torch.Tensor,
    budget_bytes: int,
    tile_bytes: int = DEFAULT_TILE_BYTES,
    filtered: torch.Tensor | None = None,
    top_k: int | None = None,
) -> CoarseStats:
    """Statistics of ``C2 = MM(MM(coarse_A . coarse_B))`` within a memory budget.

    Args:
        coarse_A, coarse_B: (1, C, h, w) L2-normalised coarse features.
        budget_bytes: the most bytes of correlation to hold at once; the whole C2 is kept
            when it fits (with one tile of temporaries), else it is processed tile by tile.
            The strip maxima (1/8 of C2's size in float32) are kept in either case.
        filtered: an already filtered C2 (e.g. after learned consensus), kept whole.
    """
    _, _, ha, wa = coarse_A.shape
    _, _, hb, wb = coarse_B.shape
    fa, fb = _flat(coarse_A), _flat(coarse_B)
    la, lb = fa.shape[0], fb.shape[0]
    stats = CoarseStats(fa, fb, (ha, wa, hb, wb))
    elem = fa.element_size()
    rows_per_tile = max(1, min(la, tile_bytes // max(1, 4 * lb * elem)))
    k = min(top_k or TOP_K, lb, la)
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
    stats.info.update(cells_A=la, cells_B=lb, tile_rows=rows_per_tile, bytes=stats.nbytes())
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


def c2_block(
    stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor, source_is_A: bool = True
) -> torch.Tensor:
    """C2 between each query's corner cells (nq, 4) and its target cells (nq, m): (nq, 4, m).

    With ``source_is_A`` corners are A cells and targets B cells, else the reverse. Rebuilt
    from the coarse features and the stored maxima when C2 is not kept whole.
    """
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


def c2_shared(
    stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor, source_is_A: bool = True
) -> torch.Tensor:
    """C2 between groups' corner cells (ng, 4) and the same target cells (m,) for all:
    (ng, 4, m). Neighbouring groups share corners, so with C2 kept whole each distinct corner
    is read once (the reads are scattered over a large tensor: they are the cost)."""
    if stats.full is None:
        return c2_block(stats, corners, cells.expand(corners.shape[0], -1), source_is_A)
    lb = stats.full.shape[1]
    distinct, inverse = torch.unique(corners, return_inverse=True)
    if source_is_A:
        flat = distinct.unsqueeze(1) * lb + cells.unsqueeze(0)
    else:
        flat = cells.unsqueeze(0) * lb + distinct.unsqueeze(1)
    return stats.full.view(-1).take(flat)[inverse]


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


def _summaries(stats: CoarseStats, rows_per_tile: int, k: int) -> None:
    """Row/column sums, top-k cells and (k+1)-th |value| bounds, strip maxima of |value|,
    and the max per A cell."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    dev = stats.coarse_A.device
    stats.max2_row = torch.empty(la, device=dev)
    # sums in float64: a map whose values nearly cancel is normalised by an accurate sum
    stats.row_sum = torch.empty(la, dtype=torch.float64, device=dev)
    stats.row_top = torch.empty(la, k, dtype=torch.long, device=dev)
    stats.row_bound = torch.zeros(la, device=dev)
    stats.row_strip = torch.empty(la, -(-lb // STRIP), device=dev)
    stats.col_strip = col_strip = torch.zeros(lb, -(-la // STRIP), device=dev)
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
        if lb > k:
            stats.row_bound[r0:r1] = vals[:, k]
        stats.row_strip[r0:r1] = strip_max(mag, 1)
        # the tile's rows by strips of A; its first rows may end a strip the previous tile began
        _merge_strips(col_strip, r0 // STRIP, strip_max(mag[: min(-r0 % STRIP, r1 - r0)], 0))
        _merge_strips(col_strip, -(-r0 // STRIP), strip_max(mag[-r0 % STRIP :], 0))
        col_sum += block.sum(dim=0, dtype=torch.float64)
        tv, ti = mag.topk(min(k + 1, r1 - r0), dim=0)
        ti = ti + r0
        if col_vals is not None:
            tv, pos = torch.cat([col_vals, tv]).topk(
                min(k + 1, col_vals.shape[0] + tv.shape[0]), dim=0
            )
            ti = torch.gather(torch.cat([col_idx, ti]), 0, pos)
        col_vals, col_idx = tv, ti
    stats.col_sum = col_sum
    stats.col_top = col_idx[:k].t().contiguous()
    stats.col_bound = col_vals[k] if la > k else torch.zeros(lb, device=dev)


def strip_max(mag: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of (n, m) values over consecutive runs of ``STRIP`` along ``dim`` (the last run may
    be shorter); no copy of ``mag``."""
    size = mag.shape[dim]
    whole = size // STRIP * STRIP
    parts = []
    if whole:
        parts.append(mag.narrow(dim, 0, whole).unflatten(dim, (-1, STRIP)).amax(dim=dim + 1))
    if whole < size:
        parts.append(mag.narrow(dim, whole, size - whole).amax(dim=dim, keepdim=True))
    if not parts:  # no values: no strips
        return mag.narrow(dim, 0, 0)
    return torch.cat(parts, dim=dim) if len(parts) > 1 else parts[0]


def _merge_strips(strips: torch.Tensor, first: int, part: torch.Tensor) -> None:
    """strips[:, first:first + k] = max(strips[:, first:...], part.t()) for part (k, m)."""
    if part.shape[0]:
        done = strips[:, first : first + part.shape[0]]
        torch.maximum(done, part.t(), out=done)


def strip_cells(strips: torch.Tensor, count: int) -> torch.Tensor:
    """The cells (< count) of the given strips (m,), in order."""
    cells = (strips.unsqueeze(1) * STRIP + torch.arange(STRIP, device=strips.device)).reshape(-1)
    return cells[cells < count]


class FineGrid:
    """A fine feature map stored cell by cell: ``cells`` (L + 1, r*r, C), the r x r fine
    features of each coarse cell one contiguous block (row-major inside the cell), and an
    extra all-zero block standing for "no cell". Built once per image, used both ways."""

    def __init__(self, features: torch.Tensor, ratio: int):
        _, c, hf, wf = features.shape
        self.ratio, self.hf, self.wf = ratio, hf, wf
        self.h, self.w = hf // ratio, wf // ratio
        self.no_cell = self.h * self.w
        self.cells = features.new_zeros(self.no_cell + 1, ratio * ratio, c)
        self.cells[:-1].view(self.h, self.w, ratio, ratio, c).copy_(
            features[0].view(c, self.h, ratio, self.w, ratio).permute(1, 3, 2, 4, 0)
        )
        # (r*r,) flat offsets of a cell's positions from its origin, row-major
        positions = torch.arange(ratio, device=features.device)
        self.offsets = positions.repeat_interleave(ratio) * wf + positions.repeat(ratio)
        self._bounds = None

    def to(self, device: torch.device) -> FineGrid:
        moved = object.__new__(FineGrid)
        moved.__dict__.update(
            self.__dict__,
            cells=self.cells.to(device),
            offsets=self.offsets.to(device),
            _bounds=None,
        )
        return moved

    def nbytes(self) -> int:
        return self.cells.numel() * self.cells.element_size()

    @classmethod
    def of(cls, features, ratio: int) -> FineGrid:
        return features if isinstance(features, cls) else cls(features, ratio)

    @property
    def device(self) -> torch.device:
        return self.cells.device

    def gather(self, cells: torch.Tensor) -> torch.Tensor:
        """The fine features of coarse cells (n, m) -> (n, m * r * r, C)."""
        n, m = cells.shape
        flat = self.cells.view(self.cells.shape[0], -1)
        return torch.index_select(flat, 0, cells.reshape(-1)).view(n, m * self.ratio**2, -1)

    def flat_indices(self, cells: torch.Tensor) -> torch.Tensor:
        """Row-major flat fine indices of the r x r positions of cells (n, m) -> (n, m*r*r)."""
        return (self.origins(cells).unsqueeze(-1) + self.offsets).flatten(-2)

    def origins(self, cells: torch.Tensor) -> torch.Tensor:
        """Flat fine index of each cell's first (top-left) position, same shape as cells."""
        r = self.ratio
        return (cells // self.w) * (r * self.wf) + (cells % self.w) * r

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean fine feature of each cell (L, C) and the largest distance of the cell's fine
        features from it (L,): for a unit query q, ``|q . f| <= |q . mean| + radius``."""
        if self._bounds is None:
            blocks = self.cells[:-1]
            mean = blocks.mean(dim=1)
            # |f - m|^2 = |f|^2 - 2 f.m + |m|^2, without a temporary of the cells' size; the
            # expansion loses ~1e-6 absolute to rounding, so a margin keeps the bound safe
            f2 = torch.linalg.vector_norm(blocks, dim=2) ** 2
            m2 = torch.linalg.vector_norm(mean, dim=1, keepdim=True) ** 2
            fm = torch.bmm(blocks, mean.unsqueeze(2)).squeeze(2)
            d2 = (f2 - 2 * fm + m2).amax(dim=1)
            scale = f2.amax(dim=1) + m2.squeeze(1)
            radius = (d2.clamp(min=0) + 1e-5 * scale).sqrt()
            self._bounds = mean, radius
        return self._bounds


def fast_best_matches(
    stats: CoarseStats,
    features_S,
    features_T,
    queries_fine: torch.Tensor,
    ratio: int,
    source_is_A: bool = True,
    counters: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact argmax and score of the DualRC map for each query, with pruning.

    Same contract as ``reweight.dense_best_matches``: matches (N, 2) long x y in the target
    fine grid, scores (N,). The features are (1, C, H, W) tensors or ``FineGrid`` s (pass
    grids to build each image's layout once for both directions). ``counters`` (optional)
    receives how many queries each step settled and its seconds.

    Steps (module docstring): 1. ``_group_search``, 2. ``_full_search`` for the queries
    step 1 left open (``StagedSearch``, which can also hold step 2 back).
    """
    search = StagedSearch(stats, features_S, features_T, queries_fine, ratio, source_is_A, counters)
    search.first()
    matches, scores, _ = search.finish()
    return matches, scores


class StagedSearch:
    """``fast_best_matches`` in two calls: ``first()`` runs step 1 for every query (exact
    answers for the queries it settles); ``finish(threshold)`` runs step 2 for the others,
    except those whose pair cannot reach a final (forward + backward) score of
    ``threshold`` should it be mutual (``_Relevance``): a mutual check with a top N needs
    no more (``extract.mutual_matches``).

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
        counters: dict | None = None,
    ):
        source, target = FineGrid.of(features_S, ratio), FineGrid.of(features_T, ratio)
        self.target, self.ratio = target, ratio
        dev = target.device
        self.side = _Side(stats, source_is_A, ratio, source, target)
        self.count = counters if counters is not None else {}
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

    def _answers(self, mask: torch.Tensor):
        matches = torch.stack(
            [self.best_idx % self.target.wf, self.best_idx // self.target.wf], dim=1
        )
        return matches[self.inverse], self.best_val[self.inverse], mask[self.inverse]

    def first(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step 1. Returns matches, scores and open (N,): True where step 2 is still due
        (match and score are then the best found so far)."""
        side, count, source = self.side, self.count, self.side.source
        for start in range(0, self.uniq.shape[0], QUERY_BATCH):
            q = self.uniq[start : start + QUERY_BATCH]
            weights, corners = bilinear_corners(q, self.ratio, source.h, source.w)  # (nq, 4)
            total = _map_totals(weights, side.sums[corners])
            tick = time.perf_counter()
            val, idx, settled = _group_search(side, q, weights, corners, total)
            todo = (~settled).nonzero().squeeze(1)
            count["group"] = count.get("group", 0) + q.shape[0] - todo.numel()
            count["t_group"] = count.get("t_group", 0.0) + time.perf_counter() - tick
            self.best_val[start : start + q.shape[0]] = val
            self.best_idx[start : start + q.shape[0]] = idx
            if todo.numel():
                self.open[start + todo] = True
                self.pending.append((start + todo, weights[todo], total[todo]))
        return self._answers(self.open)

    def finish(
        self, threshold: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step 2 for the open queries. Returns matches, scores (exact) and dropped (N,):
        True for the queries left out because their pair cannot reach ``threshold``
        (their match and score are then not the argmax's)."""
        side, count = self.side, self.count
        relevance = (
            _Relevance(side, threshold)  # its tables only where step 2 has work
            if threshold is not None and self.pending
            else None
        )
        tick = time.perf_counter()
        for pos, weights, total in self.pending:
            count["full"] = count.get("full", 0) + int(pos.numel())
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
        count["dropped"] = count.get("dropped", 0) + int(self.dropped.sum())
        count["t_full"] = count.get("t_full", 0.0) + time.perf_counter() - tick
        return self._answers(self.dropped)


class _Relevance:
    """Which open queries of step 2 can still reach a final score of ``threshold``.

    Should query a's pair (a, b) be mutual, its backward score is b's coarse map at a's own
    cell times the same cosine (``pair_bounds``), and b lies in a target cell t that a still
    needs. For b in t that map value is at most ``beta_t * max_k |C2[cell a, t_k]|``, over the
    four cells t_k that b's bilinear corners can be (t, its right, lower and lower-right
    neighbours), ``beta_t`` = the largest ``sum_k w_k / |total|`` of t's fine positions. So
    the final score is at most ``max_t (|map_a(t)| + that)`` over a's needed cells."""

    def __init__(self, side: _Side, threshold: float):
        self.threshold = threshold
        stats, t, r = side.stats, side.target, side.ratio
        self.ratio = r
        sums = stats.col_sum if side.source_is_A else stats.row_sum
        ys, xs = torch.meshgrid(
            torch.arange(t.h * r, device=t.device),
            torch.arange(t.w * r, device=t.device),
            indexing="ij",
        )
        fine = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)
        weights, corners = bilinear_corners(fine, r, t.h, t.w)
        total = _map_totals(weights, sums.to(t.device)[corners])
        cell = (fine[:, 1] // r) * t.w + fine[:, 0] // r
        self.beta = torch.zeros(t.no_cell, device=t.device).scatter_reduce(
            0, cell, weights.sum(dim=1) / total.abs(), "amax"
        )
        cx, cy = (
            torch.arange(t.no_cell, device=t.device) % t.w,
            torch.arange(t.no_cell, device=t.device) // t.w,
        )
        x1, y1 = (cx + 1).clamp(max=t.w - 1), (cy + 1).clamp(max=t.h - 1)
        self.corners = torch.stack(
            [cy * t.w + cx, cy * t.w + x1, y1 * t.w + cx, y1 * t.w + x1], dim=1
        )  # (L, 4)

    def reverse(self, side: _Side, own: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(ng, m): the bound on b's map at each group's own cell ``own`` (ng,), for b in
        each of ``cells`` (m,)."""
        m = cells.shape[0]
        values = c2_shared(
            side.stats, own.unsqueeze(1), self.corners[cells].reshape(-1), side.source_is_A
        ).float()  # (ng, 1, 4 m)
        return values.abs().view(-1, m, 4).amax(dim=2).mul_(self.beta[cells])

    def reachable(self, side: _Side, maps, reverse, need, val, idx, own) -> torch.Tensor:
        """(n,) queries that may reach the threshold: ``|map| + reverse`` over their needed
        cells (maps, reverse, need (n, m)), or their best so far (val, flat index idx) plus
        its cell's reverse bound (own (n,): their own source cells), reaches it (with a
        margin far above the rounding of the map values and cosines). A query that needs
        no cell is answered: it is kept."""
        t = side.target
        best_cell = ((idx // t.wf // self.ratio) * t.w + (idx % t.wf) // self.ratio).clamp(
            max=t.no_cell - 1
        )  # (a query with no best yet has val -inf)
        at_best = (
            c2_block(side.stats, own.unsqueeze(1), self.corners[best_cell], side.source_is_A)
            .float()
            .abs()
            .amax(dim=2)
            .squeeze(1)
        )
        bound = (maps.abs() + reverse).masked_fill_(~need, float("-inf")).amax(dim=1)
        bound = torch.maximum(bound, val + at_best * self.beta[best_cell])
        margin = max(1e-4, side.margin)
        return (bound + bound.abs() * margin + 1e-30 >= self.threshold) | ~need.any(dim=1)


def pair_bounds(
    stats: CoarseStats,
    queries: torch.Tensor,
    to_B: torch.Tensor,
    score_AB: torch.Tensor,
    ratio: int,
    grid,
) -> torch.Tensor:
    """An upper bound on the final score of each pair (a, b) (forward + backward score)
    should it be mutual (N,); for ``extract.mutual_matches``.

    If a is the argmax of b's backward map, the backward score is b's coarse map at a's
    cell times the cosine of the two fine features, which the forward score already holds:
    ``score_AB = map_a(cell of b) * cosine``. Both map values are rebuilt from C2 (four
    entries each); the bound allows for their rounding (scaled by how much the four terms
    cancel) and for the cosine's, which the backward product sums in another order.
    ``grid``: a ``FineGrid`` or fine features (their channels and dtype set the cosine's
    rounding)."""
    ha, wa, hb, wb = stats.shape
    dev = score_AB.device
    queries, to_B = queries.to(dev), to_B.to(dev)
    weights_a, corners_a = bilinear_corners(queries, ratio, ha, wa)
    weights_b, corners_b = bilinear_corners(to_B, ratio, hb, wb)
    cell_a = (queries[:, 1] // ratio) * wa + queries[:, 0] // ratio
    cell_b = (to_B[:, 1] // ratio) * wb + to_B[:, 0] // ratio
    sums_a = stats.row_sum.to(dev)[corners_a]
    sums_b = stats.col_sum.to(dev)[corners_b]
    coarse_unit = 2 * unit_roundoff(stats.coarse_A)  # an fp16 C2 entry's own rounding
    map_a, err_a = _map_value(
        c2_block(stats, corners_a, cell_b[:, None])[:, :, 0], weights_a, sums_a, coarse_unit
    )
    map_b, err_b = _map_value(
        c2_block(stats, cell_a[:, None], corners_b)[:, 0, :], weights_b, sums_b, coarse_unit
    )
    cells = grid.cells if isinstance(grid, FineGrid) else grid
    channels = cells.shape[-1] if isinstance(grid, FineGrid) else cells.shape[1]
    unit = max(
        torch.finfo(torch.promote_types(torch.float32, cells.dtype)).eps, 2 * unit_roundoff(cells)
    )
    cos_error = 2 * channels * unit  # two float dot products of unit vectors
    reliable = map_a.abs() > 2 * err_a
    cosine = torch.where(
        reliable, score_AB.abs() / (map_a.abs() - err_a).clamp(min=1e-30), torch.ones_like(score_AB)
    )
    cosine = (cosine * (1 + 4 * unit) + cos_error).clamp(
        max=1 + bound_margin(stats.coarse_A, cells)
    )
    return score_AB + (map_b.abs() + err_b) * (1 + 4 * unit) * cosine


def _map_totals(weights: torch.Tensor, sums: torch.Tensor) -> torch.Tensor:
    """The normaliser of coarse maps (N,) from their bilinear weights and corner rows' sums
    (N, 4): summed in float64 (a map whose values nearly cancel gets an accurate sum), as
    every search and bound here computes it."""
    return ((weights.double() * sums).sum(dim=1) + ROW_EPS).float()


def _map_value(
    rows: torch.Tensor, weights: torch.Tensor, sums: torch.Tensor, entry_unit: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A coarse map's value from its four C2 entries (N, 4), bilinear weights (N, 4) and the
    corner rows' sums (N, 4) (as ``_Groups.maps``), and a bound on its rounding error
    (``entry_unit``: the relative rounding of the entries themselves, e.g. fp16's)."""
    rows = rows.float()
    total = _map_totals(weights, sums)
    value = (rows * weights).sum(dim=1) / total
    unit = max(torch.finfo(torch.float32).eps, entry_unit)
    error = 16 * unit * (rows.abs() * weights).sum(dim=1) / total.abs() + 1e-30
    return value, error


def _score_dtype(grid: FineGrid) -> torch.dtype:
    """Products of float32 map values and fine cosines, as in the dense reference."""
    return torch.promote_types(torch.float32, grid.cells.dtype)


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


def _beats(value: torch.Tensor, bound: torch.Tensor, margin: float = BOUND_MARGIN) -> torch.Tensor:
    """value > bound with a relative margin (``bound_margin``): a product that only ties a
    bound (up to rounding) is not settled, so exact ties with unvisited cells are resolved
    like the dense argmax."""
    return value > bound * (1 + margin) + 1e-30


class _Side:
    """One search direction: which statistics and grids play source and target."""

    def __init__(
        self, stats: CoarseStats, source_is_A: bool, ratio: int, source: FineGrid, target: FineGrid
    ):
        self.stats, self.source_is_A, self.ratio = stats, source_is_A, ratio
        self.source, self.target = source, target
        self.top = stats.row_top if source_is_A else stats.col_top
        self.bound = stats.row_bound if source_is_A else stats.col_bound
        self.sums = stats.row_sum if source_is_A else stats.col_sum
        self.strips = stats.row_strip if source_is_A else stats.col_strip
        # the precision of this search's products sets the margin of every bound test
        self.margin = bound_margin(stats.coarse_A, source.cells, target.cells)
        self.no_cell = target.no_cell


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
        self.features = _gemm_rows(self.padded(src.cells[gid, cell_slot], 0.0))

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


def _group_search(side: _Side, q, weights, corners, total):
    """Step 1. The queries of a group share their four corner rows, hence one candidate list:
    the union of those rows' top ``TOP_K`` cells. Any other cell's |map value| is at most
    ``outside = sum_k w_k bound_k / |total|``. Returns value, flat index and settled, per
    query (in the order of ``q``)."""
    groups = _Groups(side, q, weights, total)
    cand = _compact_unique(side.top[groups.corners].reshape(groups.count, -1), side.no_cell)
    rows = c2_block(side.stats, groups.corners, cand.clamp(max=side.no_cell - 1), side.source_is_A)
    w = groups.maps(rows)  # (ng, slots, U)
    keep = (cand < side.no_cell).unsqueeze(1) & groups.present.unsqueeze(2)
    mag = w.abs().masked_fill(~keep, -1.0)
    outside = groups.padded((weights * side.bound[corners]).sum(dim=1) / total.abs(), 0.0)
    val = w.new_full((groups.count, groups.slots), float("-inf"), dtype=_score_dtype(side.source))
    idx = torch.full_like(val, 1 << 62, dtype=torch.long)
    settled = _rounds(side, groups, cand, w, mag, outside, val, idx, GROUP_ROUNDS, GROUP_CELLS)
    return groups.per_query(val), groups.per_query(idx), groups.per_query(settled)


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
    # reach = bound with the margin of ``_beats``: a candidate is needed while
    # reach >= best; it is < 0 for non-candidates, and scored cells get -1
    reach = bound.mul_(1 + side.margin).add_(1e-30)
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
        going = on.any(dim=1)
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


def _full_search(side: _Side, q, weights, total, val, idx, relevance: _Relevance | None = None):
    """Step 2, for the queries step 1 left open (flat maps), a chunk of groups at a time:
    every cell whose bound is not beaten by the query's best so far is scored
    (``_needed_cells``), from the exact values of the query's coarse map there.

    Cells are first pruned per group, from its four corner rows alone: every query j of the
    group has ``|map_j(t)| <= beta * max_k |C2_k(t)|``, ``beta = max_j sum_k w_jk / |total_j|``,
    so a cell where that is beaten by the group's lowest best is dropped for all of them;
    first whole strips of ``STRIP`` cells from the stored strip maxima, then the cells of
    the strips left from their exact values. The bound of the cells left is |weight|
    (cos <= 1), or where that leaves many cells, the tighter
    ``|weight| * min(1, |q . mean| + radius)`` (``FineGrid.bounds``).

    With ``relevance``, a query whose pair cannot reach its threshold is left out (dropped,
    returned True) before any scoring."""
    grid, lt = side.target, side.target.no_cell
    groups = _Groups(side, q, weights, total)
    val, idx = groups.padded(val, float("-inf")), groups.padded(idx, 1 << 62)
    dropped = torch.zeros_like(groups.present)
    step = FULL_CHUNK_GROUPS
    for g0 in range(0, groups.count, step):
        part = groups.subset(slice(g0, g0 + step))
        beta = (part.weights.sum(dim=2) / part.total.abs()).amax(dim=1)  # (ng,)
        beta = (beta * (1 + side.margin)).unsqueeze(1)
        lowest = val[g0 : g0 + step].masked_fill(~part.present, float("inf")).amin(dim=1)
        lowest = lowest.unsqueeze(1)
        strips = side.strips[part.corners].amax(dim=1).mul_(beta)  # (ng, strips)
        cells = strip_cells(_kept(lowest, strips, side.margin), lt)
        if cells.numel() == 0:
            continue
        rows = c2_shared(side.stats, part.corners, cells, side.source_is_A).float()  # (ng, 4, m)
        kept = ~_beats(lowest, rows.abs().amax(dim=1).mul_(beta), side.margin)  # (ng, m)
        used = kept.any(dim=0)
        if not used.all():
            cells, rows, kept = cells[used], rows[:, :, used], kept[:, used]
        if cells.numel() == 0:
            continue
        w = part.maps(rows)  # (ng, slots, m) exact map values
        g, s = part.present.nonzero().unbind(1)
        w, v, i = w[g, s], val[g0 + g, s], idx[g0 + g, s]  # present queries only
        bound = w.abs()
        kept = kept[g]
        need = ~_beats(v.unsqueeze(1), bound, side.margin) & kept
        if relevance is not None:
            own = part.corners[:, 0]  # each group's own source cell
            reach = relevance.reachable(
                side, w, relevance.reverse(side, own, cells)[g], need, v, i, own[g]
            )
            need &= reach.unsqueeze(1)
            dropped[g0 + g, s] = ~reach
        feats, qmean = part.features[g, s], None
        if need.any(dim=0).sum() > lt * TIGHTEN_SHARE:
            mean, radius = grid.bounds()
            qmean = feats @ mean[cells].t()
            bound = qmean.abs().add_(radius[cells]).clamp_(max=1.0).mul_(w).abs_()
            need &= ~_beats(v.unsqueeze(1), bound, side.margin)
        for b0 in range(0, g.numel(), NEEDED_BLOCK):  # neighbours share most needed cells
            b = slice(b0, b0 + NEEDED_BLOCK)
            v[b], i[b] = _needed_cells(
                w[b],
                bound[b],
                need[b],
                cells,
                feats[b],
                v[b],
                i[b],
                grid,
                None if qmean is None else qmean[b],
                side.margin,
            )
        val[g0 + g, s], idx[g0 + g, s] = v, i
    return groups.per_query(val), groups.per_query(idx), groups.per_query(dropped)


def _gemm_rows(features: torch.Tensor) -> torch.Tensor:
    """(..., n, C) with zero rows added up to ``GEMM_ROWS``: every matrix product of fine
    features then takes the kernel of the reference's large products, hence its bits."""
    n = features.shape[-2]
    return features if n >= GEMM_ROWS else F.pad(features, (0, 0, 0, GEMM_ROWS - n))


def _kept(lowest: torch.Tensor, bounds: torch.Tensor, margin: float = BOUND_MARGIN) -> torch.Tensor:
    """Indices of the columns of bounds (ng, m) that some group's lowest best (ng, 1) does
    not beat."""
    return (~_beats(lowest, bounds, margin)).any(dim=0).nonzero().squeeze(1)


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
    i = torch.full_like(v, 1 << 62, dtype=torch.long)
    return v, i.scatter_reduce_(0, query, flat, "amin")


def _better(v, i, val, idx):
    """The better of two (value, flat index) answers per query: the larger value, and on
    equal values the lower index, as the dense argmax."""
    better = (v > val) | ((v == val) & (i < idx))
    return torch.where(better, v, val), torch.where(better, i, idx)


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

    Where that union is large, each query first scores its ``PROBE_CELLS`` needed cells of
    largest estimate ``w * (q . cell mean)`` (``qmean``: q . cell mean (n, m), if known): in
    a flat map the best product is set by the cosines, so a best found this way prunes far
    more of the union than the |w| order would."""
    used = need.any(dim=0).nonzero().squeeze(1)
    n, rows = qfeat.shape[0], _gemm_rows(qfeat)
    if used.numel() > PROBE_UNION:
        if qmean is None:
            estimate = qfeat @ grid.bounds()[0][cells[used]].t()
        else:
            estimate = qmean[:, used]
        estimate = estimate.mul_(maps[:, used]).masked_fill_(~need[:, used], float("-inf"))
        top, pick = estimate.topk(min(PROBE_CELLS, used.numel()), dim=1)
        probe = used[torch.unique(pick[top > float("-inf")])]
        v, i = _score_cells(rows, n, cells[probe], maps[:, probe], grid)
        val, idx = _better(v, i, val, idx)
        need[:, probe] = False
        need &= ~_beats(val.unsqueeze(1), bound, margin)
        used = need.any(dim=0).nonzero().squeeze(1)
    if used.numel() == 0:
        return val, idx
    v, i = _score_cells(rows, n, cells[used], maps[:, used], grid)
    return _better(v, i, val, idx)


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
