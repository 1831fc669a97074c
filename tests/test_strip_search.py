"""C1's maxima from C0's strip maxima (``fast.strip_search``, the tiled mode's pass 1) against
the pass over the whole C1, bit for bit, on inputs that make the search's shortcuts matter:
near-ties, exact ties, rows with no positive entry, too many candidates, other norms."""

from __future__ import annotations

import pytest
import torch
from conftest import assert_same_bits

from xres.model import fast
from xres.model.correlation import l2_normalise
from xres.model.fast import strip_search
from xres.model.fast.coarse import mm_block, strip_max


def _cells(seed: int, n: int, c: int, offset: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, c, generator=g) + offset, dim=1)


def _flat(a):  # every 4 cells one feature: exact ties in every row
    return a[torch.arange(a.shape[0]) // 4 * 4]


def _mostly_negative(b):  # C0 negative but in two columns: columns whose max is not positive
    b = -b
    b[:2] = -b[:2]
    return b


def _negative(b):  # with alike features, no positive entry in any row
    return -b


def _near_twins(b):  # every cell and a copy a few ulps away: ties that rounding decides
    g = torch.Generator().manual_seed(9)
    twins = b + 3e-7 * torch.randn(b.shape, generator=g)
    return torch.stack([b, twins], dim=1).flatten(0, 1)[: b.shape[0]].contiguous()


CASES = {
    # name: (A cells, B cells, channels, offset (alike features), transform of B, cap)
    "random": (200, 190, 32, 0.0, None, 512),
    "alike": (200, 190, 32, 3.0, None, 512),
    "very alike": (150, 170, 64, 8.0, None, 512),
    "exact ties": (160, 180, 16, 1.0, _flat, 512),
    "near ties": (300, 400, 256, 2.0, _near_twins, 512),
    "too many candidates": (160, 180, 16, 8.0, _flat, 2),
    "mostly negative": (120, 130, 16, 3.0, _mostly_negative, 512),
    "no positive entry": (120, 130, 16, 3.0, _negative, 512),
    "a short last strip": (40, 17, 16, 0.0, None, 512),
}


def _pass(a, b, max0_row, max0_col):
    """C1's maxima as the pass over C1 finds them (one product: the reference's bits)."""
    c1 = mm_block(a @ b.t(), max0_row, max0_col)
    return c1.amax(dim=1), c1.amax(dim=0)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("strip", [16, 3])
@pytest.mark.parametrize("scale", [1.0, 0.3])
@pytest.mark.parametrize("tile", [8, 3])  # rows scored together (3: short last tiles)
def test_c1_maxima_are_the_pass_maxima(monkeypatch, name, strip, scale, tile):
    monkeypatch.setattr(fast, "STRIP", strip)
    monkeypatch.setattr(strip_search, "SCORE_TILE", tile)
    la, lb, c, offset, transform, cap = CASES[name]
    a = _cells(la, la, c, offset) * scale  # scaled: the tolerance follows the norms
    b = _cells(lb + 1, lb, c, offset)
    if transform is not None:
        b = transform(b)
    c0 = a @ b.t()
    max0_row, max0_col = c0.amax(dim=1), c0.amax(dim=0)
    strips = strip_search.C0Strips(la, lb)
    for r0 in range(0, la, 37):  # blocks whose edges cut strips of A
        strips.add(r0, c0[r0 : r0 + 37].clone(), torch.empty(la), torch.full((lb,), -1e30))
    rows, cols = strip_search.c1_maxima(a, b, max0_row, max0_col, strips, cap=cap)
    want_rows, want_cols = _pass(a, b, max0_row, max0_col)
    assert_same_bits(rows, want_rows)
    assert_same_bits(cols, want_cols)


@pytest.mark.parametrize("strip,block", [(16, 37), (16, 16), (3, 5), (5, 64)])
def test_pass_0_keeps_the_maxima_and_the_strip_maxima_of_c0(monkeypatch, strip, block):
    monkeypatch.setattr(fast, "STRIP", strip)
    a, b = _cells(1, 70, 16, 0.5), _cells(2, 45, 16, 0.5)
    c0 = a @ b.t()
    strips = strip_search.C0Strips(70, 45)
    max_row, max_col = torch.empty(70), torch.full((45,), float("-inf"))
    for r0 in range(0, 70, block):
        strips.add(r0, c0[r0 : r0 + block].clone(), max_row, max_col)
    assert_same_bits(max_row, c0.amax(dim=1))
    assert_same_bits(max_col, c0.amax(dim=0))
    assert_same_bits(strips.rows, strip_max(c0.abs(), 1))
    assert_same_bits(strips.columns, strip_max(c0.abs(), 0).t().contiguous())


@pytest.mark.parametrize("search", [False, True])
def test_tiled_statistics_with_and_without_the_strip_search(monkeypatch, search):
    # the whole tiled pipeline: C1's maxima feed C2's filter and every summary
    monkeypatch.setattr(fast, "STRIP_SEARCH", search)
    g = torch.Generator().manual_seed(5)
    a = l2_normalise(torch.randn(1, 24, 19, 22, generator=g) + 2.0)
    b = l2_normalise(torch.randn(1, 24, 21, 18, generator=g) + 2.0)
    whole = fast.coarse_stats(a, b, 1 << 30)
    tiled = fast.coarse_stats(a, b, 0, tile_bytes=7 * 4 * 21 * 18 * 4)
    assert whole.mode is fast.CoarseMode.IN_PLACE and tiled.mode is fast.CoarseMode.TILED
    for name in ("max0_row", "max0_col", "max1_row", "max1_col", "max2_row", "row_strip"):
        assert_same_bits(getattr(tiled, name), getattr(whole, name))
    for name in ("row_sum", "col_sum", "row_top", "row_bound", "col_bound"):
        assert torch.equal(getattr(tiled, name), getattr(whole, name))
