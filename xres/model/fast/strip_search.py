"""C1's row and column maxima in the tiled mode without a pass over C1 (CPU, float32).

C2's filter needs C1's maxima, and C1 is not kept: the tiled mode would rebuild every C0
block again to get them (one GEMM of the whole correlation, 10.8 s of a 3840 px match). Here
pass 0 also keeps the strip maxima of |C0| (``kernels.maxima_strips``), and for each cell:

1. every strip of ``knobs.STRIP`` cells of the other image is bounded:
   ``C1 = c * ((c / (r + eps)) * (c / (m + eps)))`` is at most ``S * ((S / (r + eps)) *
   (S / (m + eps)))`` over a strip whose max |C0| is S and least column max is m;
2. ``kernels.strip_candidates`` scores, by approximate dot products, the strips whose bound
   reaches the best score found, and keeps the cells that score within a tolerance of it;
3. those cells alone are rebuilt exactly (``row_products``: the whole product's bits) and
   filtered as ``mm_block`` filters, and their maximum is the row's (a cell with too many
   candidates is rebuilt whole).

The tolerance: a float32 dot product of C channels, in any order, is within
``gamma_C * sum |a_k b_k| <= gamma_C |a| |b|`` of the true one (``gamma_C = C u / (1 - C u)``,
u = 2^-24), so the score and the reference's product are at most twice that apart; C1 moves
at most three times as much as C0 near a row's maximum (its derivative ``3 c^2 / ((r + eps)
(m + eps))`` is at most 3 where ``c <= r`` and ``c <= m``); and the few roundings of C1
itself add a relative ``8u``. The maxima are the pass's, bit for bit
(``tests/test_strip_search.py``).
"""

from __future__ import annotations

import torch

from xres.model.fast import knobs
from xres.model.fast.gemm import row_products
from xres.model.mutual import MUTUAL_EPS

CANDIDATES = 512  # cells a row keeps before it is rebuilt whole
EXACT_TILE = 128  # rows rebuilt together over the union of their candidates
SCORE_TILE = 8  # rows scored together, strip by strip (``kernels.strip_candidates``)
WHOLE_ROWS = 64  # rows rebuilt whole per product
U = 2.0**-24


class C0Strips:
    """The strip maxima of |C0| pass 0 keeps: per A cell over strips of B (``rows``,
    (La, ceil(Lb / STRIP))) and per B cell over strips of A (``columns``, (Lb, ceil(La /
    STRIP)), the layout the search reads), written block by block (``add``)."""

    def __init__(self, la: int, lb: int):
        strip = knobs.STRIP
        self.strip = strip
        self.rows = torch.empty(la, -(-lb // strip))
        self.columns = torch.empty(lb, -(-la // strip))
        self._parts = None

    def add(self, r0: int, block: torch.Tensor, max_row: torch.Tensor, max_col: torch.Tensor):
        """Rows r0 .. r0 + n of C0: their maxima into ``max_row``, the running column maxima
        into ``max_col``, and their strip maxima."""
        from xres.model import jit
        from xres.model.fast import kernels

        n, lb = block.shape
        strip = self.strip
        first = r0 // strip
        count = (r0 + n - 1) // strip - first + 1
        if self._parts is None or self._parts[0].shape[0] < count:
            self._parts = (torch.empty(count, lb), torch.empty(count, lb))
        col_max, col_abs = self._parts[0][:count], self._parts[1][:count]
        rows = (max_row[r0 : r0 + n], self.rows[r0 : r0 + n])
        kernels.maxima_strips(
            jit.as_numpy(block.contiguous()),
            r0,
            strip,
            *(jit.as_numpy(t) for t in (*rows, col_max, col_abs)),
        )
        torch.maximum(max_col, col_max.amax(dim=0), out=max_col)
        # a strip the last block began: its two halves' maxima merged (both |C0| >= 0)
        kernels.strips_to_columns(
            jit.as_numpy(self.columns), first, jit.as_numpy(col_abs), r0 % strip != 0
        )


def c1_maxima(
    coarse_A: torch.Tensor,
    coarse_B: torch.Tensor,
    max0_row: torch.Tensor,
    max0_col: torch.Tensor,
    strips: C0Strips,
    cap: int = CANDIDATES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """C1's maxima per A cell (over B) and per B cell (over A), as the pass over C1 finds
    them, from C0's maxima and ``strips``."""
    rows = _side(coarse_A, coarse_B, max0_row, max0_col, strips.rows, strips.strip, cap)
    cols = _side(coarse_B, coarse_A, max0_col, max0_row, strips.columns, strips.strip, cap)
    return rows, cols


def _side(src, dst, src_max, dst_max, strips, strip: int, cap: int) -> torch.Tensor:
    """C1's maximum of each src cell over dst (``mm_block`` of C0 with src_max per src cell
    and dst_max per dst cell)."""
    from xres.model import jit
    from xres.model.fast import kernels

    n_src, channels = src.shape
    gamma = channels * U / (1 - channels * U)
    # 2 gamma |a| |b| apart at most, times 3 for C1, with a margin; plus C1's own roundings
    reach = src.norm(dim=1) * dst.norm(dim=1).max()
    tol = ((6.2 * gamma + 8 * U) * reach).float()
    idx = torch.empty(n_src, cap, dtype=torch.int32)  # 88 MB at 3840 px
    count = torch.empty(n_src, dtype=torch.int64)
    kernels.strip_candidates(
        *(jit.as_numpy(t) for t in (src, dst, src_max, dst_max, strips)),
        strip,
        MUTUAL_EPS,
        jit.as_numpy(tol),
        cap,
        SCORE_TILE,
        jit.as_numpy(idx),
        jit.as_numpy(count),
    )
    out = torch.empty(n_src)
    # rebuilt whole: too many candidates, none (no bound), or a row max so small against the
    # scores' error that C1 could move more than 3 times as much as C0
    whole = (count > cap) | (count == 0) | (src_max + MUTUAL_EPS < 200 * gamma * reach)
    for i0 in range(0, n_src, EXACT_TILE):
        i1 = min(n_src, i0 + EXACT_TILE)
        n = count[i0:i1].masked_fill(whole[i0:i1], 0)
        k = int(n.max())
        if k == 0:
            continue
        valid = torch.arange(k) < n.unsqueeze(1)
        cells = idx[i0:i1, :k].long()
        union, at = torch.unique(cells[valid], return_inverse=True)
        c1 = _filtered(src[i0:i1], dst[union], src_max[i0:i1], dst_max[union])
        place = torch.zeros_like(cells)
        place[valid] = at
        best = c1.gather(1, place).masked_fill_(~valid, float("-inf")).amax(dim=1)
        out[i0:i1] = torch.where(n > 0, best, out[i0:i1])
    many = whole.nonzero().flatten()
    for g in range(0, many.numel(), WHOLE_ROWS):  # too many candidates: the whole rows
        rows = many[g : g + WHOLE_ROWS]
        out[rows] = _filtered(src[rows], dst, src_max[rows], dst_max).amax(dim=1)
    return out


def _filtered(src, dst, src_max, dst_max) -> torch.Tensor:
    """C1 between src and dst cells, with the whole product's bits, filtered in place (the
    bits of ``mm_block``, ``tests/test_coarse_kernels.py``; its temporaries took 1.0 s of
    the search at 3840 px)."""
    from xres.model import jit
    from xres.model.fast import kernels

    c = row_products(src, dst.t()).contiguous()
    eps = (src_max + MUTUAL_EPS, dst_max + MUTUAL_EPS)
    kernels.filter_rows(jit.as_numpy(c), *(jit.as_numpy(t.contiguous()) for t in eps))
    return c
