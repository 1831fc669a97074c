"""Coarse stage: what the fine stage needs of ``C2 = MM(MM(C0))``, without holding it.

Read in the order it runs:

1. ``coarse_stats``: the maxima of every A cell over B and of every B cell over A for each
   mutual-matching pass (C1's need C0's, C2's need C1's), tile by tile over rows of A, or the
   whole C2 built and filtered in place when it fits the memory budget (always so with
   learned consensus, whose 4D convolutions need the whole tensor);
2. ``_summaries``: per A cell and per B cell, the row sum of C2, the ``TOP_K`` cells of
   largest |C2|, the (K+1)-th largest |C2| (a bound on all the others) and the max |C2| over
   each strip of ``STRIP`` consecutive cells of the other image;
3. ``c2_block``, ``c2_rows`` and ``SharedRows`` (the rows a few chunks of the fine search
   read): any entry of C2 on demand, read from the whole tensor or rebuilt from the two
   coarse feature vectors and the stored maxima, with the bits of the whole tensor's entry
   (products of at least ``GEMM_ROWS`` rows, ``gemm``), so the tiled mode's matches and
   scores are the whole mode's.

On the CPU in float32 the three passes run fused (``_fused_passes``, ``kernels``): each block
of rows is read once per pass, filtered in place and summarised row by row while in cache
(where C2 is not kept, C1's maxima come from C0's strip maxima instead of a pass that would
rebuild every block again: ``strip_search``);
elsewhere (a GPU, fp16) each step is a torch kernel over a tile (``_level_tiles``,
``_summaries``). Both give the same float32 statistics bit for bit (``CPU_KERNELS`` picks;
``tests/test_coarse_kernels.py`` compares them).

Every function reads the statistics with A as the source side; a search from B reads
``stats.transposed()``, a view with the roles of A and B swapped.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from xres.model.correlation import correlation_4d
from xres.model.fast import knobs
from xres.model.fast.gemm import GEMM_ROWS, row_products
from xres.model.mutual import MUTUAL_EPS
from xres.model.workspace import COLUMN_STRIPS, ROW_STRIPS, Workspace, empty


class CoarseMode(enum.Enum):
    """How C2 was obtained."""

    GIVEN = "whole (given)"  # filtered elsewhere (learned consensus), kept whole
    IN_PLACE = "whole (in place)"  # built whole and filtered in place: it fit the budget
    TILED = "tiled"  # never whole: maxima per tile, entries rebuilt on demand


@dataclass
class CoarseStats:
    """What the fine stage needs of the final 4D correlation, (A cells) x (B cells).

    Flat cell index = y * width + x. ``full`` is C2 (La, Lb) when it was kept whole.
    """

    coarse_A: torch.Tensor  # (La, C) normalised coarse features
    coarse_B: torch.Tensor  # (Lb, C)
    shape: tuple[int, int, int, int]  # hA, wA, hB, wB
    max0_row: torch.Tensor | None = None  # per A cell: max over B of C0
    max0_col: torch.Tensor | None = None  # per B cell: max over A of C0
    max1_row: torch.Tensor | None = None  # the same of C1
    max1_col: torch.Tensor | None = None
    full: torch.Tensor | None = None
    max2_row: torch.Tensor | None = None  # per A cell: max over B of C2 (partial selection)
    row_sum: torch.Tensor | None = None  # (La,) float64
    row_top: torch.Tensor | None = None  # (La, K) B cells, by decreasing |C2|
    row_bound: torch.Tensor | None = None  # (La,) the (K+1)-th largest |C2|
    col_sum: torch.Tensor | None = None
    col_top: torch.Tensor | None = None  # (Lb, K) A cells
    col_bound: torch.Tensor | None = None
    row_strip: torch.Tensor | None = None  # (La, ceil(Lb / STRIP)) max |C2| per strip of B
    col_strip: torch.Tensor | None = None  # (Lb, ceil(La / STRIP)) max |C2| per strip of A
    mode: CoarseMode = CoarseMode.TILED
    tile_rows: int = 0  # rows of A per tile of the coarse passes
    gemm_rows: int = 0  # rows of A per GEMM where C2 is rebuilt (whole tiles)

    @property
    def info(self) -> dict:
        """A summary for messages and benchmarks."""
        return {
            "mode": self.mode.value,
            "cells_A": self.coarse_A.shape[0],
            "cells_B": self.coarse_B.shape[0],
            "tile_rows": self.tile_rows,
            "gemm_rows": self.gemm_rows,
            "bytes": self.nbytes(),
        }

    def to(self, device: torch.device) -> CoarseStats:
        moved = {
            f.name: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for f in fields(self)
            for v in (getattr(self, f.name),)
        }
        return CoarseStats(**moved)

    def nbytes(self) -> int:
        return sum(
            v.numel() * v.element_size()
            for f in fields(self)
            if isinstance(v := getattr(self, f.name), torch.Tensor)
        )

    def transposed(self) -> CoarseStats:
        """The same statistics with the roles of A and B swapped (views, no copy): what a
        search from B reads. ``max2_row`` has no counterpart (None)."""
        ha, wa, hb, wb = self.shape
        return CoarseStats(
            coarse_A=self.coarse_B,
            coarse_B=self.coarse_A,
            shape=(hb, wb, ha, wa),
            max0_row=self.max0_col,
            max0_col=self.max0_row,
            max1_row=self.max1_col,
            max1_col=self.max1_row,
            full=None if self.full is None else self.full.t(),
            row_sum=self.col_sum,
            row_top=self.col_top,
            row_bound=self.col_bound,
            col_sum=self.row_sum,
            col_top=self.row_top,
            col_bound=self.row_bound,
            row_strip=self.col_strip,
            col_strip=self.row_strip,
            mode=self.mode,
            tile_rows=self.tile_rows,
            gemm_rows=self.gemm_rows,
        )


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
    tile_bytes: int | None = None,
    filtered: torch.Tensor | None = None,
    top_k: int | None = None,
    workspace: Workspace | None = None,
) -> CoarseStats:
    """Statistics of ``C2 = MM(MM(coarse_A . coarse_B))`` within a memory budget.

    Three passes over C0, C1, C2 in turn (each pass needs the previous one's maxima), each a
    loop over tiles of rows of A that computes everything it can while the tile is in cache:
    the row maxima and the column maxima together, then the mutual filter of the next level
    (in place where C2 is kept whole), and in the last pass every summary of C2
    (``_Summaries``). Where C2 is not kept whole, each pass recomputes its tiles from the
    coarse features (one GEMM per pass), but for the fused CPU passes' pass 1, whose maxima
    come from C0's strip maxima (``strip_search``, ``knobs.STRIP_SEARCH``).

    Args:
        coarse_A, coarse_B: (1, C, h, w) L2-normalised coarse features.
        budget_bytes: the most bytes of correlation to hold at once; the whole C2 is kept
            when it fits (with one tile of temporaries), else it is processed tile by tile,
            each GEMM making as many whole tiles as the budget holds three times (the block
            and its two ratios), up to ``knobs.TILED_GEMM_ROWS`` rows. The strip maxima (1/8
            of C2's size in float32) are kept in either case.
        tile_bytes: temporaries per tile (default ``knobs.DEFAULT_TILE_BYTES``).
        filtered: an already filtered C2 (e.g. after learned consensus), kept whole.
        top_k: cells kept per row and column (default ``knobs.TOP_K``).
        workspace: memory kept between matches; the whole C2 is built in its buffer, and
            on the CPU its strip maxima in theirs (``xres.model.workspace``). The tiled
            mode hands every buffer back and keeps none.
    """
    tile_bytes = knobs.DEFAULT_TILE_BYTES if tile_bytes is None else tile_bytes
    _, _, ha, wa = coarse_A.shape
    _, _, hb, wb = coarse_B.shape
    fa, fb = _flat(coarse_A), _flat(coarse_B)
    la, lb = fa.shape[0], fb.shape[0]
    stats = CoarseStats(fa, fb, (ha, wa, hb, wb))
    elem = fa.element_size()
    rows_per_tile = max(1, min(la, tile_bytes // max(1, 4 * lb * elem)))
    stats.tile_rows = rows_per_tile
    # the passes' own tiles: a few rows that stay in cache through all of a pass's work
    cache_rows = knobs.CACHE_TILE_BYTES // max(1, lb * 4)
    cache_rows = max(knobs.STRIP, cache_rows // knobs.STRIP * knobs.STRIP)
    # (on a GPU a pass's cost is its kernel launches: the larger tiles there)
    sub_rows = rows_per_tile if fa.is_cuda else max(1, min(rows_per_tile, cache_rows))
    k = min(top_k or knobs.TOP_K, lb, la)
    if filtered is not None:
        stats.full = filtered.reshape(la, lb)
        stats.mode = CoarseMode.GIVEN
        if fused_on_cpu(stats.full):
            summaries = _FusedSummaries(stats, k, workspace)
            for r0, block, eps in _fused_blocks(stats, stats.full, 0, tile_bytes):
                summaries.add(r0, block, eps, filtered=False)
            summaries.finish()
            return stats
        tiles = ((r0, stats.full[r0:r1]) for r0, r1 in _row_ranges(la, rows_per_tile, sub_rows))
        _summaries(stats, tiles, k)
        return stats
    # fewer cells than GEMM_ROWS: C2 is small, and its own product is not one of large
    # products' kernel, so no entry is rebuilt (``gemm``)
    if la * lb * elem + 4 * rows_per_tile * lb * elem <= budget_bytes or min(la, lb) < GEMM_ROWS:
        out = None if workspace is None else workspace.take(la * lb, fa.dtype, fa.device)
        full = correlation_4d(coarse_A, coarse_B, out=out).view(la, lb)  # the reference's product
        stats.mode = CoarseMode.IN_PLACE
    else:
        if workspace is not None:
            # the tiled mode is for little memory: it holds nothing between pairs (held
            # strips would sit beside the next pair's backbone: +460 MB of peak RSS at
            # 3840 px with a 2 GB budget)
            workspace.release()
            workspace = None
        full = None
        stats.mode = CoarseMode.TILED
        # a GEMM of few rows is slow (124 rows took 1.45x a whole product's time per row at
        # 2400 px, 512 rows 1.1x), so each takes several tiles: the tiles, hence every sum,
        # stay those of the whole mode
        room = budget_bytes // max(1, 3 * lb * elem)
        stats.gemm_rows = max(1, min(knobs.TILED_GEMM_ROWS, room) // rows_per_tile) * rows_per_tile
    if fused_on_cpu(fa):
        _fused_passes(stats, full, k, tile_bytes, workspace)
        return stats
    for level in (0, 1):
        max_row, max_col = fa.new_empty(la), fa.new_full((lb,), float("-inf"))
        for r0, tile in _level_tiles(stats, full, level, rows_per_tile, sub_rows):
            max_row[r0 : r0 + tile.shape[0]] = tile.amax(dim=1)
            torch.maximum(max_col, tile.amax(dim=0), out=max_col)
        setattr(stats, f"max{level}_row", max_row)
        setattr(stats, f"max{level}_col", max_col)
    stats.full = full
    _summaries(stats, _level_tiles(stats, full, 2, rows_per_tile, sub_rows), k)
    return stats


# -- the passes fused (CPU, float32: ``kernels``) -------------------------------------------
def fused_on_cpu(features: torch.Tensor) -> bool:
    """Whether the fused CPU passes run (else the torch passes, as on a GPU)."""
    return (
        knobs.CPU_KERNELS
        and features.device.type == "cpu"
        and features.dtype == torch.float32
        and min(features.shape) > 0
    )


def _fused_passes(
    stats: CoarseStats, full, k: int, tile_bytes: int, workspace: Workspace | None
) -> None:
    """``coarse_stats``'s three passes, each block of rows read once per pass (``kernels``):
    the level's mutual filter, in place, and every statistic of the pass from each row."""
    from xres.model import jit
    from xres.model.fast import kernels, strip_search

    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    # tiled: C1's maxima from C0's strip maxima, not from a third GEMM of the whole
    strips = strip_search.C0Strips(la, lb) if full is None and knobs.STRIP_SEARCH else None
    col_part = None if strips is not None else torch.empty(jit.threads(), lb)
    for level in (0,) if strips is not None else (0, 1):
        max_row, max_col = torch.empty(la), torch.full((lb,), float("-inf"))
        for r0, block, eps in _fused_blocks(stats, full, level, tile_bytes):
            if strips is not None:
                strips.add(r0, block, max_row, max_col)
                continue
            c, row_eps, col_eps, row_max = (
                jit.as_numpy(t) for t in (block, *eps, max_row[r0 : r0 + block.shape[0]])
            )
            kernels.maxima(c, level > 0, row_eps, col_eps, row_max, jit.as_numpy(col_part))
            torch.maximum(max_col, col_part.amax(dim=0), out=max_col)
        setattr(stats, f"max{level}_row", max_row)
        setattr(stats, f"max{level}_col", max_col)
    if strips is not None:
        stats.max1_row, stats.max1_col = strip_search.c1_maxima(
            stats.coarse_A, stats.coarse_B, stats.max0_row, stats.max0_col, strips
        )
        strips = None  # 1/8 of C's size, not needed again
    stats.full = full
    summaries = _FusedSummaries(stats, k, workspace)
    for r0, block, eps in _fused_blocks(stats, full, 2, tile_bytes):
        summaries.add(r0, block, eps, filtered=True)
    summaries.finish()


def _fused_blocks(stats: CoarseStats, full, level: int, tile_bytes: int):
    """(first row, block of C_{level - 1} rows, the level's filter (row eps, column eps))
    over every row of A: the block is filtered to C_level by its reader (level 0: C0 as it
    is, empty eps). Blocks of the whole tensor, or rebuilt from the coarse features
    (``stats.gemm_rows`` rows per GEMM, the earlier filters applied)."""
    from xres.model import jit
    from xres.model.fast import kernels

    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    eps = [
        (getattr(stats, f"max{lv}_row") + MUTUAL_EPS, getattr(stats, f"max{lv}_col") + MUTUAL_EPS)
        for lv in range(level)
    ]
    none = torch.empty(0)
    last = eps[-1] if eps else (none, none)
    if full is not None:
        # blocks whose temporaries (per strip of A, column sums and maxima: 12 bytes a cell)
        # take about ``tile_bytes``
        step = max(1, tile_bytes // max(1, 12 * lb) - 1) * knobs.STRIP
        for r0 in range(0, la, step):
            r1 = min(la, r0 + step)
            yield r0, full[r0:r1], (last[0][r0:r1], last[1])
        return
    for t0, t1, rows in _c0_blocks(stats, max(stats.tile_rows, stats.gemm_rows)):
        for row_eps, col_eps in eps[:-1]:
            kernels.filter_rows(*(jit.as_numpy(t) for t in (rows, row_eps[t0:t1], col_eps)))
        yield t0, rows, (last[0][t0:t1], last[1])


class _FusedSummaries:
    """``_summaries`` from blocks of C1 (filtered to C2 as they are read) or of C2, by the
    fused kernel: the column sums of each strip of A in row order (a strip that a block
    boundary cuts carries its partial sum into the next block), then the strips in order."""

    def __init__(self, stats: CoarseStats, k: int, workspace: Workspace | None = None):
        la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
        self.stats, self.k, self.la, self.lb = stats, k, la, lb
        self.count = min(k + 1, lb)
        stats.max2_row = torch.empty(la)
        stats.row_sum = torch.empty(la, dtype=torch.float64)
        stats.row_top = torch.empty(la, k, dtype=torch.long)
        stats.row_bound = torch.zeros(la)
        # written whole, the column strips block by block (the workspace: no new pages)
        stats.row_strip = empty(workspace, ROW_STRIPS, la, -(-lb // knobs.STRIP))
        self.col_strip = empty(workspace, COLUMN_STRIPS, lb, -(-la // knobs.STRIP))
        self.col_sum = torch.zeros(lb, dtype=torch.float64)
        self.carry = None  # the partial column sums of a strip the last block began
        self.buffers = None  # per block: column maxima and sums per strip of A, top lists

    def add(self, r0: int, block: torch.Tensor, eps, filtered: bool) -> None:
        from xres.model import jit
        from xres.model.fast import kernels

        stats, strip, n = self.stats, knobs.STRIP, block.shape[0]
        r1 = r0 + n
        first, strips = r0 // strip, (r1 - 1) // strip - r0 // strip + 1
        if (
            self.buffers is None
            or self.buffers[0].shape[0] < strips
            or self.buffers[2].shape[0] < n
        ):
            # kept between blocks (the kernel clears them): fresh ones of tens of MB per
            # block cost page faults (0.7 s of a 3840 px match)
            self.buffers = (
                torch.empty(strips, self.lb),
                torch.empty(strips, self.lb, dtype=torch.float64),
                torch.empty(n, self.count),
                torch.empty(n, self.count, dtype=torch.long),
            )
        col_max, col_part = self.buffers[0][:strips], self.buffers[1][:strips]
        top_v, top_i = self.buffers[2][:n], self.buffers[3][:n]
        carried = r0 % strip != 0  # this block's first strip began in the last block
        if carried:
            col_part[0] = self.carry
        outputs = (stats.max2_row, stats.row_sum, stats.row_strip)
        kernels.summaries(
            jit.as_numpy(block),
            r0,
            filtered,
            carried,
            *(jit.as_numpy(t) for t in eps),
            strip,
            *(jit.as_numpy(t[r0:r1]) for t in outputs),
            *(jit.as_numpy(t) for t in (top_v, top_i, col_max, col_part)),
        )
        stats.row_top[r0:r1] = top_i[:, : self.k]
        if self.lb > self.k:
            stats.row_bound[r0:r1] = top_v[:, self.k]
        kernels.strips_to_columns(
            jit.as_numpy(self.col_strip), first, jit.as_numpy(col_max), carried
        )
        done = strips if r1 % strip == 0 or r1 == self.la else strips - 1
        kernels.add_rows(jit.as_numpy(self.col_sum), jit.as_numpy(col_part), done)
        self.carry = col_part[done].clone() if done < strips else None

    def finish(self) -> None:
        stats = self.stats
        stats.col_sum = self.col_sum
        stats.col_strip = self.col_strip
        if stats.full is None:  # rebuilt strip by strip from the features
            stats.col_top, stats.col_bound = _column_tops(stats, self.k)
            return
        from xres.model import jit
        from xres.model.fast import kernels

        count = min(self.k + 1, self.la)
        top_v = torch.empty(self.lb, count)
        top_i = torch.empty(self.lb, count, dtype=torch.long)
        kernels.column_tops(
            *(jit.as_numpy(t) for t in (stats.full, stats.col_strip)),
            knobs.STRIP,
            kernels.COLUMN_TASK,
            *(jit.as_numpy(t) for t in (top_v, top_i)),
        )
        stats.col_top = top_i[:, : self.k].contiguous()
        stats.col_bound = top_v[:, self.k] if self.la > self.k else torch.zeros(self.lb)


def _level_tiles(stats: CoarseStats, full, level: int, rows_per_tile: int, sub_rows: int):
    """Tiles (first row, rows r0:r0+n of C_level) over every row of A, ``sub_rows`` rows at a
    time. With the whole tensor ``full``, which holds C_{level-1}, each tile is filtered in
    place by that level's maxima as it goes (C0 as it is); else recomputed from the coarse
    features, ``stats.gemm_rows`` rows per GEMM (``_rebuilt_tiles``). Both ways the tiles
    are the same rows (``_row_ranges``), so the float64 column sums add the same partial
    sums in the same order: the tiled mode's statistics are the whole mode's, bit for bit."""
    la = stats.coarse_A.shape[0]
    if full is None:
        yield from _rebuilt_tiles(stats, level, rows_per_tile, sub_rows)
        return
    if level == 0:
        for r0, r1 in _row_ranges(la, rows_per_tile, sub_rows):
            yield r0, full[r0:r1]
        return
    max_row = getattr(stats, f"max{level - 1}_row")
    col_eps = getattr(stats, f"max{level - 1}_col") + MUTUAL_EPS
    ratio_a = full.new_empty(min(la, sub_rows), full.shape[1])
    ratio_b = torch.empty_like(ratio_a)
    for r0, r1 in _row_ranges(la, rows_per_tile, sub_rows):
        tile = full[r0:r1]
        n = tile.shape[0]
        _mm_in_place(tile, max_row[r0 : r0 + n], col_eps, ratio_a[:n], ratio_b[:n])
        yield r0, tile


def _rebuilt_tiles(stats: CoarseStats, level: int, rows_per_tile: int, sub_rows: int):
    """``_level_tiles`` where C2 is not kept: ``stats.gemm_rows`` rows (whole tiles) per
    GEMM, into one block kept for the whole pass and filtered in place (no temporaries per
    GEMM: fresh ones of tens of MB cost page faults). Each tile is a view of that block,
    valid until the next one is yielded."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    step = max(rows_per_tile, stats.gemm_rows)
    ratio_a = stats.coarse_A.new_empty(min(la, step), lb)
    ratio_b = torch.empty_like(ratio_a)
    col_eps = [getattr(stats, f"max{lv}_col") + MUTUAL_EPS for lv in range(level)]
    for t0, t1, rows in _c0_blocks(stats, step):
        for lv in range(level):
            max_row = getattr(stats, f"max{lv}_row")[t0:t1]
            _mm_in_place(rows, max_row, col_eps[lv], ratio_a[: t1 - t0], ratio_b[: t1 - t0])
        for r0, r1 in _row_ranges(t1 - t0, rows_per_tile, sub_rows):
            yield t0 + r0, rows[r0:r1]


def _c0_blocks(stats: CoarseStats, step: int):
    """(t0, t1, rows t0:t1 of C0) over every row of A, ``step`` rows per GEMM, into one
    block kept for the whole pass (fresh ones of tens of MB cost page faults); each is a view
    of that block, valid until the next one is yielded."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    block = stats.coarse_A.new_empty(min(la, step), lb)
    targets_t = stats.coarse_B.t()
    for t0 in range(0, la, step):
        t1 = min(la, t0 + step)
        rows = block[: t1 - t0]
        if t1 - t0 >= GEMM_ROWS:  # the product's own kernel, the whole tensor's bits (``gemm``)
            torch.matmul(stats.coarse_A[t0:t1], targets_t, out=rows)
        else:
            rows.copy_(row_products(stats.coarse_A[t0:t1], targets_t))
        yield t0, t1, rows


def _row_ranges(la: int, rows_per_tile: int, sub_rows: int):
    """(r0, r1) over every row of A: tiles of ``rows_per_tile`` rows (one GEMM each where C2
    is rebuilt), each cut into runs of ``sub_rows``."""
    for t0 in range(0, la, rows_per_tile):
        t1 = min(la, t0 + rows_per_tile)
        for r0 in range(t0, t1, sub_rows):
            yield r0, min(t1, r0 + sub_rows)


def _mm_in_place(tile, max_row, col_eps, ratio_a, ratio_b) -> None:
    """``tile = mm_block(tile, max_row, col_eps - MUTUAL_EPS)`` in place, into the buffers
    ``ratio_a``, ``ratio_b``: the same operations in the same order, hence the same bits."""
    torch.div(tile, (max_row + MUTUAL_EPS).unsqueeze(-1), out=ratio_a)
    torch.div(tile, col_eps, out=ratio_b)
    tile.mul_(ratio_a.mul_(ratio_b))


def rows_block(stats: CoarseStats, r0: int, r1: int, level: int = 2) -> torch.Tensor:
    """Rows r0:r1 (A cells) of C0, C1 or C2 against every B cell."""
    if stats.full is not None and level == 2:
        return stats.full[r0:r1]
    block = row_products(stats.coarse_A[r0:r1], stats.coarse_B.t())
    if level >= 1:
        block = mm_block(block, stats.max0_row[r0:r1], stats.max0_col)
    if level >= 2:
        block = mm_block(block, stats.max1_row[r0:r1], stats.max1_col)
    return block


def _summaries(stats: CoarseStats, tiles, k: int) -> None:
    """Every summary of C2 from its tiles (first row, rows) while each is in cache: the max
    per A cell, row and column sums, strip maxima of |C2| both ways, and per A cell the top
    k cells and the (k+1)-th largest |C2| (a bound on the others); then the same top k per B
    cell (``_column_tops``)."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    dev = stats.coarse_A.device
    strip = knobs.STRIP
    stats.max2_row = torch.empty(la, device=dev)
    # sums in float64: a map whose values nearly cancel is normalised by an accurate sum
    stats.row_sum = torch.empty(la, dtype=torch.float64, device=dev)
    stats.row_top = torch.empty(la, k, dtype=torch.long, device=dev)
    stats.row_bound = torch.zeros(la, device=dev)
    stats.row_strip = torch.empty(la, -(-lb // strip), device=dev)
    col_strip = _StripRows(-(-la // strip), lb, dev)
    col_sum = torch.zeros(lb, dtype=torch.float64, device=dev)
    mag_buffer = wide_buffer = None
    for r0, tile in tiles:
        r1 = r0 + tile.shape[0]
        block = tile.float()
        stats.max2_row[r0:r1] = block.amax(dim=1)
        if mag_buffer is None or mag_buffer.shape[0] < block.shape[0]:
            mag_buffer = torch.empty_like(block)
            wide_buffer = torch.empty_like(block, dtype=torch.float64)
        # one copy for both sums (the same bits as sum(dtype=...)), into a buffer kept
        # between tiles (0.1 s per GB of C2 at 2400 px, a fresh copy 0.2 s)
        wide = wide_buffer[: block.shape[0]].copy_(block)
        torch.sum(wide, dim=1, out=stats.row_sum[r0:r1])
        col_sum += wide.sum(dim=0)
        mag = torch.abs(block, out=mag_buffer[: block.shape[0]])
        strips = strip_max(mag, 1)
        stats.row_strip[r0:r1] = strips
        vals, idx = _top_by_strips(mag, strips, k + 1)
        stats.row_top[r0:r1] = idx[:, :k]
        if lb > k:
            stats.row_bound[r0:r1] = vals[:, k]
        # the tile's rows by strips of A; its first rows may end a strip the previous tile began
        col_strip.merge(r0 // strip, strip_max(mag[: min(-r0 % strip, r1 - r0)], 0))
        col_strip.merge(-(-r0 // strip), strip_max(mag[-r0 % strip :], 0))
    stats.col_sum = col_sum
    stats.col_strip = col_strip.transposed()
    stats.col_top, stats.col_bound = _column_tops(stats, k)


def _top_by_strips(mag: torch.Tensor, strips: torch.Tensor, count: int):
    """The ``count`` largest values of each row of mag (n, m) and their columns, searched only
    in the ``count`` strips of largest maximum (``strips`` (n, ceil(m / STRIP))): those strips
    hold ``count`` values at least as large as every value outside them, so the values found
    are the row's ``count`` largest (which of equal values is taken may differ from a full
    ``topk``; every cell left out is at most the last value found)."""
    m, strip = mag.shape[1], knobs.STRIP
    count = min(count, m)
    if strips.shape[1] <= count:
        return mag.topk(count, dim=1)
    _, chosen = strips.topk(count, dim=1)
    cells = (chosen.unsqueeze(2) * strip + torch.arange(strip, device=mag.device)).flatten(1)
    values = mag.gather(1, cells.clamp(max=m - 1)).masked_fill_(cells >= m, -1.0)
    top, pos = values.topk(count, dim=1)
    return top, cells.gather(1, pos)


def _column_tops(stats: CoarseStats, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per B cell, the k A cells of largest |C2| and the (k+1)-th largest |C2| (0 where there
    is none), searched in the k+1 strips of A of largest maximum (``_top_by_strips``'s
    argument): their entries are read from the whole C2, or rebuilt strip by strip."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    dev, strip = stats.coarse_A.device, knobs.STRIP
    count = min(k + 1, la)
    if stats.col_strip.shape[1] <= count:  # few A cells: every one is a candidate
        chosen = torch.arange(stats.col_strip.shape[1], device=dev).expand(lb, -1)
    else:
        chosen = stats.col_strip.topk(count, dim=1).indices  # (lb, count) strips of A
    cells = (chosen.unsqueeze(2) * strip + torch.arange(strip, device=dev)).flatten(1)
    if stats.full is None:
        values = _rebuilt_by_strip(stats, chosen).flatten(1).abs()
    else:  # B cells a chunk at a time: neighbouring columns share the cache lines read
        values = torch.empty(cells.shape, device=dev)
        step = max(1, knobs.CACHE_TILE_BYTES // (4 * cells.shape[1]))
        for b0 in range(0, lb, step):
            part = cells[b0 : b0 + step].clamp(max=la - 1)
            b = torch.arange(b0, b0 + part.shape[0], device=dev).unsqueeze(1)
            values[b0 : b0 + step] = _entries(stats.full, part, b).abs()
    values.masked_fill_(cells >= la, -1.0)
    top, pos = values.topk(count, dim=1)
    col_top = cells.gather(1, pos)[:, :k].contiguous()
    col_bound = top[:, k] if la > k else torch.zeros(lb, device=dev)
    return col_top, col_bound


def _rebuilt_by_strip(stats: CoarseStats, chosen: torch.Tensor) -> torch.Tensor:
    """C2 of every B cell b against the A cells of its chosen strips (lb, s): (lb, s, STRIP)
    (0 beyond the last A cell), one small GEMM per strip of A over the B cells that chose
    it."""
    lb, strip, count = stats.coarse_B.shape[0], knobs.STRIP, chosen.shape[1]
    flat = chosen.reshape(-1)
    order = torch.argsort(flat, stable=True)  # positions in (lb, count) flat, by strip
    entries = _strip_entries(stats, flat[order], order // count, strip)
    out = stats.coarse_A.new_zeros(lb * count, strip, dtype=torch.float32)
    out[order] = entries.float()
    return out.view(lb, count, strip)


def _strip_entries(stats: CoarseStats, strips: torch.Tensor, cells: torch.Tensor, strip: int):
    """C2 between the A cells of strip ``strips[i]`` (``strip`` consecutive cells) and the B
    cell ``cells[i]``, for keys sorted by strip: (n, strip), 0 beyond the last A cell. One
    product per strip of A over the B cells of its keys."""
    la = stats.coarse_A.shape[0]
    out = stats.coarse_A.new_zeros(strips.shape[0], strip)
    start = 0
    for s, n in enumerate(torch.bincount(strips, minlength=-(-la // strip)).tolist()):
        if n == 0:
            continue
        b = cells[start : start + n]
        a0, a1 = s * strip, min(la, (s + 1) * strip)
        c = row_products(stats.coarse_A[a0:a1], stats.coarse_B[b].t())  # (strip rows, n)
        c = mm_block(c, stats.max0_row[a0:a1], stats.max0_col[b])
        c = mm_block(c, stats.max1_row[a0:a1], stats.max1_col[b])
        out[start : start + n, : a1 - a0] = c.t()
        start += n
    return out


def strip_max(mag: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of (n, m) values over consecutive runs of ``STRIP`` along ``dim`` (the last run may
    be shorter); no copy of ``mag``."""
    strip, size = knobs.STRIP, mag.shape[dim]
    if dim == mag.dim() - 1 == 1 and size and mag.shape[0]:
        # along rows: the pooling kernel, twice as fast as a reduction over 16 contiguous
        # values (measured at 2400 px), the same maxima
        return F.max_pool1d(mag.unsqueeze(0), strip, ceil_mode=True)[0]
    whole = size // strip * strip
    parts = []
    if whole:
        parts.append(mag.narrow(dim, 0, whole).unflatten(dim, (-1, strip)).amax(dim=dim + 1))
    if whole < size:
        parts.append(mag.narrow(dim, whole, size - whole).amax(dim=dim, keepdim=True))
    if not parts:  # no values: no strips
        return mag.narrow(dim, 0, 0)
    return torch.cat(parts, dim=dim) if len(parts) > 1 else parts[0]


class _StripRows:
    """The strip maxima of A per B cell, built as rows (strips of A, B) while the passes go
    over rows of A (contiguous writes), in chunks of rows, so that the (B, strips of A)
    layout the search reads is made chunk by chunk, each chunk freed once copied (no second
    whole copy at any time)."""

    CHUNK = 64  # strips of A per chunk

    def __init__(self, count: int, lb: int, device):
        self.count, self.lb, self.device = count, lb, device
        self.chunks = [
            torch.zeros(min(self.CHUNK, count - c0), lb, device=device)
            for c0 in range(0, count, self.CHUNK)
        ]

    def merge(self, first: int, part: torch.Tensor) -> None:
        """rows[first:first + k] = max(rows[first:first + k], part) for part (k, lb)."""
        done = 0
        while done < part.shape[0]:
            chunk, offset = divmod(first + done, self.CHUNK)
            n = min(part.shape[0] - done, self.CHUNK - offset)
            rows = self.chunks[chunk][offset : offset + n]
            torch.maximum(rows, part[done : done + n], out=rows)
            done += n

    def transposed(self) -> torch.Tensor:
        """(lb, count), the chunks freed as they are copied."""
        out = torch.empty(self.lb, self.count, device=self.device)
        for i, chunk in enumerate(self.chunks):
            out[:, i * self.CHUNK : i * self.CHUNK + chunk.shape[0]] = chunk.t()
            self.chunks[i] = None
        return out


def strip_cells(strips: torch.Tensor, count: int) -> torch.Tensor:
    """The cells (< count) of the given strips (m,), in order."""
    strip = knobs.STRIP
    cells = (strips.unsqueeze(1) * strip + torch.arange(strip, device=strips.device)).reshape(-1)
    return cells[cells < count]


# -- entries of C2 on demand, source cells (A) as rows --------------------------------------
def _entries(full: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """full[rows, cols] for broadcastable index tensors, read through the storage's strides,
    so that a transposed view (``CoarseStats.transposed``) is read as cheaply as C2 itself."""
    s0, s1 = full.stride()
    storage = full.as_strided((full.numel(),), (1,))
    return storage.take(rows * s0 + cols * s1)


def c2_block(stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """C2 between each query's corner cells (nq, 4) of A and its target cells (nq, m) of B:
    (nq, 4, m). Rebuilt from the coarse features and the stored maxima when C2 is not kept
    whole (for B -> A, pass ``stats.transposed()``)."""
    if stats.full is not None:
        return _entries(stats.full, corners.unsqueeze(2), cells.unsqueeze(1))
    nq, m = cells.shape
    if m < GEMM_ROWS and nq >= -(-stats.coarse_A.shape[0] // GEMM_ROWS):
        # many queries of a few cells (the pair bounds: 121k queries of one cell at 2400 px):
        # by strips of A rather than padded per query (16 x 16 products for 4 entries)
        pairs = c2_pairs(stats, corners.unsqueeze(2).expand(-1, -1, m), cells.unsqueeze(1))
        return pairs.view(nq, corners.shape[1], m)
    # queries a chunk at a time: each query's product is padded to GEMM_ROWS rows and
    # GEMM_COLUMNS columns, so the padded operands of many queries could outgrow C2
    per_query = (max(m, GEMM_ROWS) + 4) * stats.coarse_A.shape[1] * 4
    chunk = max(1, knobs.CACHE_TILE_BYTES // per_query)
    if nq <= chunk:
        return _c2_block_rebuilt(stats, corners, cells)
    # one output, written chunk by chunk: small results kept between the chunks' large
    # temporaries would pin the allocator's heap (measured: +600 MB of RSS at 2400 px)
    out = torch.empty(nq, corners.shape[1], m, dtype=stats.coarse_A.dtype, device=cells.device)
    for q0 in range(0, nq, chunk):
        out[q0 : q0 + chunk] = _c2_block_rebuilt(
            stats, corners[q0 : q0 + chunk], cells[q0 : q0 + chunk]
        )
    return out


def _c2_block_rebuilt(stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor):
    """``c2_block`` of a few queries, rebuilt from the coarse features and the maxima."""
    # the target cells as the product's rows (a query has many, its corners 4): no padding
    # where there are GEMM_ROWS of them, and the same bits either way round (``gemm``)
    c = row_products(stats.coarse_B[cells], stats.coarse_A[corners].transpose(1, 2))
    c = c.transpose(1, 2).contiguous()
    for level in ("0", "1"):
        max_row = getattr(stats, f"max{level}_row")[corners]  # (nq, 4)
        max_col = getattr(stats, f"max{level}_col")[cells]  # (nq, m)
        c = mm_block(c, max_row, max_col)
    return c


def c2_pairs(stats: CoarseStats, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """C2[rows, cols] rebuilt for broadcastable index tensors of A and B cells (flattened
    result), one product per strip of ``GEMM_ROWS`` consecutive A cells over the distinct B
    cells its pairs need: a neighbourhood's corners share strips, so few of each product's
    entries are wasted."""
    lb = stats.coarse_B.shape[0]
    rows, cols = torch.broadcast_tensors(rows, cols)
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    keys, inverse = torch.unique((rows // GEMM_ROWS) * lb + cols, return_inverse=True)
    entries = _strip_entries(stats, keys // lb, keys % lb, GEMM_ROWS)  # keys sorted by strip
    return entries[inverse, rows % GEMM_ROWS]


class SharedRows:
    """The C2 rows of a few A cells (the corners of a few chunks of groups), for the reads
    the chunks make of them (``search._full_search``: each chunk's corner rows at the cells
    it keeps, its reverse bounds and its best cells' entries at its own cells). Read from C2
    where it is kept whole; else each distinct cell's row rebuilt once over every B cell, all
    in one product (``c2_rows``: an entry has the bits it has when rebuilt alone, ``gemm``).
    Rebuilt per read, the corner rows took 6.0 s and the reverse bounds 7.4 s at 3840 px
    with a 2 GB budget: a product of few rows costs a read of all of B's features. Neighbouring
    groups share corners, so with C2 whole too each distinct row is read once per block.

    Rebuilt rows that ``previous`` (the last chunks' object, of the same ``stats``) holds are
    copied from it, not rebuilt: a quarter of the rows at 3840 px (2239 of 9000, 2.3 s of
    products), with the same bits (a row's entries do not depend on the rows rebuilt beside
    it, ``gemm``)."""

    def __init__(self, stats: CoarseStats, cells: torch.Tensor, previous: SharedRows | None = None):
        self.stats, self.rows = stats, None
        if stats.full is None:
            self.cells = torch.unique(cells)  # sorted: a row is found by searchsorted
            reusable = (
                previous is not None and previous.stats is stats and previous.rows is not None
            )
            self.rows = self._reusing(previous) if reusable else c2_rows(stats, self.cells)

    def _reusing(self, previous: SharedRows) -> torch.Tensor:
        """The rows of ``self.cells``: those ``previous`` holds copied, the others rebuilt."""
        at = torch.searchsorted(previous.cells, self.cells).clamp_(max=len(previous.cells) - 1)
        held = previous.cells[at] == self.cells
        if not bool(held.any()):
            return c2_rows(self.stats, self.cells)
        rows = previous.rows.new_empty(len(self.cells), previous.rows.shape[1])
        rows[held] = previous.rows[at[held]]
        missing = ~held
        if bool(missing.any()):
            rows[missing] = c2_rows(self.stats, self.cells[missing])
        return rows

    def block(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """C2 between A cells ``rows`` (n, k), each one of this object's, and the same B
        cells ``cols`` (m,) for all: (n, k, m). On the CPU in float32 each row read straight
        into place, with no index tensor (``kernels.gather_rows``: 1.1 s of `take` in the
        fine stage at 3840 px, and the copy to each row's place); else each distinct row
        read once (with C2 whole, the reads are scattered over a large tensor: they are the
        cost)."""
        source = self.stats.full if self.rows is None else self.rows
        if fused_on_cpu(source):  # every row read straight into place (``kernels.gather_rows``)
            from xres.model import jit
            from xres.model.fast import kernels

            at = rows.reshape(-1) if self.rows is None else self._positions(rows.reshape(-1))
            out = source.new_empty(at.numel(), cols.numel())
            storage = jit.as_numpy(source.as_strided((source.numel(),), (1,)))
            row_stride, col_stride = source.stride()
            at, cols_ = jit.as_numpy(at), jit.as_numpy(cols.contiguous())
            kernels.gather_rows(storage, row_stride, col_stride, at, cols_, jit.as_numpy(out))
            return out.view(*rows.shape, cols.numel())
        distinct, inverse = torch.unique(rows, return_inverse=True)
        return self.entries(distinct.unsqueeze(1), cols.unsqueeze(0))[inverse]

    def entries(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """C2[rows, cols] for broadcastable A cells (each one of this object's) and B cells."""
        if self.rows is None:
            return _entries(self.stats.full, rows, cols)
        return _entries(self.rows, self._positions(rows), cols)

    def _positions(self, rows: torch.Tensor) -> torch.Tensor:
        """Where each of the A cells ``rows`` is among the rebuilt rows."""
        at = torch.searchsorted(self.cells, rows.contiguous()).clamp_(max=len(self.cells) - 1)
        if not torch.equal(self.cells[at], rows):  # else a wrong row would be read silently
            raise ValueError("SharedRows: a row was asked for that was not rebuilt")
        return at


def c2_rows(stats: CoarseStats, cells: torch.Tensor, source_is_A: bool = True) -> torch.Tensor:
    """Whole C2 rows of the given A cells (over B), or with ``source_is_A=False`` the whole
    columns of the given B cells (over A)."""
    stats = stats if source_is_A else stats.transposed()
    if stats.full is not None:
        return stats.full[cells]
    c = row_products(stats.coarse_A[cells], stats.coarse_B.t())
    fused = fused_on_cpu(c)
    if fused:
        from xres.model import jit
        from xres.model.fast import kernels

        c = c.contiguous()
    for level in ("0", "1"):
        max_row, max_col = getattr(stats, f"max{level}_row"), getattr(stats, f"max{level}_col")
        if fused:  # in place, the bits of ``mm_block`` (``tests/test_coarse_kernels.py``);
            # its temporaries took 1.6 s of the tiled fine stage at 3840 px
            eps = (max_row[cells] + MUTUAL_EPS, max_col + MUTUAL_EPS)
            kernels.filter_rows(jit.as_numpy(c), *(jit.as_numpy(t) for t in eps))
        else:
            c = mm_block(c, max_row[cells], max_col)
    return c
