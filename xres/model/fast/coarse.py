"""Coarse stage: what the fine stage needs of ``C2 = MM(MM(C0))``, without holding it.

Read in the order it runs:

1. ``coarse_stats``: the maxima of every A cell over B and of every B cell over A for each
   mutual-matching pass (C1's need C0's, C2's need C1's), tile by tile over rows of A, or the
   whole C2 built and filtered in place when it fits the memory budget (always so with
   learned consensus, whose 4D convolutions need the whole tensor);
2. ``_summaries``: per A cell and per B cell, the row sum of C2, the ``TOP_K`` cells of
   largest |C2|, the (K+1)-th largest |C2| (a bound on all the others) and the max |C2| over
   each strip of ``STRIP`` consecutive cells of the other image;
3. ``c2_block``, ``c2_shared``, ``c2_rows``: any entry of C2 on demand, read from the whole
   tensor or rebuilt from the two coarse feature vectors and the stored maxima.

Every function reads the statistics with A as the source side; a search from B reads
``stats.transposed()``, a view with the roles of A and B swapped.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import torch

from xres.model.fast import knobs
from xres.model.mutual import MUTUAL_EPS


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

    @property
    def info(self) -> dict:
        """A summary for messages and benchmarks."""
        return {
            "mode": self.mode.value,
            "cells_A": self.coarse_A.shape[0],
            "cells_B": self.coarse_B.shape[0],
            "tile_rows": self.tile_rows,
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
) -> CoarseStats:
    """Statistics of ``C2 = MM(MM(coarse_A . coarse_B))`` within a memory budget.

    Args:
        coarse_A, coarse_B: (1, C, h, w) L2-normalised coarse features.
        budget_bytes: the most bytes of correlation to hold at once; the whole C2 is kept
            when it fits (with one tile of temporaries), else it is processed tile by tile.
            The strip maxima (1/8 of C2's size in float32) are kept in either case.
        tile_bytes: temporaries per tile (default ``knobs.DEFAULT_TILE_BYTES``).
        filtered: an already filtered C2 (e.g. after learned consensus), kept whole.
        top_k: cells kept per row and column (default ``knobs.TOP_K``).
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
    k = min(top_k or knobs.TOP_K, lb, la)
    if filtered is not None:
        stats.full = filtered.reshape(la, lb)
        stats.mode = CoarseMode.GIVEN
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
        stats.mode = CoarseMode.IN_PLACE
    else:
        stats.mode = CoarseMode.TILED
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


def _summaries(stats: CoarseStats, rows_per_tile: int, k: int) -> None:
    """Row/column sums, top-k cells and (k+1)-th |value| bounds, strip maxima of |value|,
    and the max per A cell."""
    la, lb = stats.coarse_A.shape[0], stats.coarse_B.shape[0]
    dev = stats.coarse_A.device
    strip = knobs.STRIP
    stats.max2_row = torch.empty(la, device=dev)
    # sums in float64: a map whose values nearly cancel is normalised by an accurate sum
    stats.row_sum = torch.empty(la, dtype=torch.float64, device=dev)
    stats.row_top = torch.empty(la, k, dtype=torch.long, device=dev)
    stats.row_bound = torch.zeros(la, device=dev)
    stats.row_strip = torch.empty(la, -(-lb // strip), device=dev)
    stats.col_strip = col_strip = torch.zeros(lb, -(-la // strip), device=dev)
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
        _merge_strips(col_strip, r0 // strip, strip_max(mag[: min(-r0 % strip, r1 - r0)], 0))
        _merge_strips(col_strip, -(-r0 // strip), strip_max(mag[-r0 % strip :], 0))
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
    strip, size = knobs.STRIP, mag.shape[dim]
    whole = size // strip * strip
    parts = []
    if whole:
        parts.append(mag.narrow(dim, 0, whole).unflatten(dim, (-1, strip)).amax(dim=dim + 1))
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
    c = torch.bmm(stats.coarse_A[corners], stats.coarse_B[cells].transpose(1, 2))
    for level in ("0", "1"):
        max_row = getattr(stats, f"max{level}_row")[corners]  # (nq, 4)
        max_col = getattr(stats, f"max{level}_col")[cells]  # (nq, m)
        c = mm_block(c, max_row, max_col)
    return c


def c2_shared(stats: CoarseStats, corners: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """C2 between groups' corner cells (ng, 4) and the same target cells (m,) for all:
    (ng, 4, m). Neighbouring groups share corners, so with C2 kept whole each distinct corner
    is read once (the reads are scattered over a large tensor: they are the cost)."""
    if stats.full is None:
        return c2_block(stats, corners, cells.expand(corners.shape[0], -1))
    distinct, inverse = torch.unique(corners, return_inverse=True)
    return _entries(stats.full, distinct.unsqueeze(1), cells.unsqueeze(0))[inverse]


def c2_rows(stats: CoarseStats, cells: torch.Tensor, source_is_A: bool = True) -> torch.Tensor:
    """Whole C2 rows of the given A cells (over B), or with ``source_is_A=False`` the whole
    columns of the given B cells (over A)."""
    stats = stats if source_is_A else stats.transposed()
    if stats.full is not None:
        return stats.full[cells]
    c = stats.coarse_A[cells] @ stats.coarse_B.t()
    for level in ("0", "1"):
        max_row, max_col = getattr(stats, f"max{level}_row"), getattr(stats, f"max{level}_col")
        c = mm_block(c, max_row[cells], max_col)
    return c
