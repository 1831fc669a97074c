"""The coarse stage's fused CPU passes (``fast.kernels``) against the torch passes that every
device runs (``CPU_KERNELS = False``, the GPU's path, run here on the CPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import assert_same_bits

from xres.model import fast
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.mutual import mutual_matching

EXACT = ("max0_row", "max0_col", "max1_row", "max1_col", "max2_row", "row_strip", "col_strip")
TOPS = ("row_top", "row_bound", "col_top", "col_bound")


def _features(seed, cells_a, cells_b, c=16, repeat_b=False):
    g = torch.Generator().manual_seed(seed)
    a = l2_normalise(torch.randn(1, c, *cells_a, generator=g))
    b = l2_normalise(torch.randn(1, c, *cells_b, generator=g))
    if repeat_b:  # every B cell twice: equal entries in every row of C
        flat = b.flatten(2)
        b = flat[:, :, torch.arange(flat.shape[2]) // 2].reshape(b.shape)
    return a, b


def _both(monkeypatch, *args, **kwargs):
    stats = {}
    for fused in (False, True):
        monkeypatch.setattr(fast, "CPU_KERNELS", fused)
        stats[fused] = fast.coarse_stats(*args, **kwargs)
    return stats[False], stats[True]


def _assert_same_statistics(torch_stats, fused, tops=True):
    assert fused.mode is torch_stats.mode
    for name in EXACT + (TOPS if tops else ()):
        assert_same_bits(getattr(fused, name), getattr(torch_stats, name))
    if torch_stats.full is not None:
        assert_same_bits(fused.full, torch_stats.full)
    # float64 sums of the same float32 values in another order
    for name in ("row_sum", "col_sum"):
        want = getattr(torch_stats, name)
        assert getattr(fused, name).dtype == torch.float64
        assert torch.allclose(getattr(fused, name), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "cells_a,cells_b",
    # the last: more B cells than a segment of the summaries (``kernels.COLUMNS``)
    [
        ((18, 23), (17, 21)),
        ((6, 7), (5, 8)),
        ((3, 4), (9, 11)),
        ((1, 1), (2, 3)),
        ((4, 5), (50, 45)),
    ],
)
@pytest.mark.parametrize("budget", ["whole", "tiled", "tiled-3"])
@pytest.mark.parametrize("strip,top_k", [(16, 32), (5, 4), (3, 1)])
def test_fused_passes_give_the_torch_passes_statistics(
    monkeypatch, cells_a, cells_b, budget, strip, top_k
):
    # tiles of 5 rows: strips of 16, 5 or 3 rows of A straddle them; "tiled-3": three tiles
    # per GEMM; fewer cells than GEMM_ROWS keep C2 whole whatever the budget
    monkeypatch.setattr(fast, "STRIP", strip)
    a, b = _features(len(cells_a) + cells_a[0] + strip, cells_a, cells_b)
    lb = cells_b[0] * cells_b[1]
    tile = 5 * 4 * lb * 4
    budgets = {"whole": 1 << 30, "tiled": 0, "tiled-3": 3 * 3 * 5 * lb * 4}
    torch_stats, fused = _both(monkeypatch, a, b, budgets[budget], tile_bytes=tile, top_k=top_k)
    _assert_same_statistics(torch_stats, fused)


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_fused_whole_and_tiled_modes_have_the_same_bits(monkeypatch, budget):
    # the float64 sums too: rows summed whole, columns by strips of A in row order
    monkeypatch.setattr(fast, "STRIP", 5)
    a, b = _features(11, (18, 23), (17, 21))
    tile = 7 * 4 * 17 * 21 * 4  # tiles of 7 rows: strips of 5 straddle them
    whole = fast.coarse_stats(a, b, 1 << 30, tile_bytes=tile)
    other = fast.coarse_stats(a, b, budget, tile_bytes=tile)
    for name in EXACT + TOPS + ("row_sum", "col_sum"):
        assert_same_bits(getattr(other, name), getattr(whole, name))


def test_fused_summaries_of_a_given_c2(monkeypatch):
    # learned consensus hands over a filtered C2: the last pass alone, no filter
    a, b = _features(2, (9, 10), (8, 11))
    c2 = mutual_matching(mutual_matching(correlation_4d(a, b)))
    given = {}
    for fused in (False, True):
        monkeypatch.setattr(fast, "CPU_KERNELS", fused)
        given[fused] = fast.coarse_stats(a, b, 1 << 30, filtered=c2.clone(), tile_bytes=3 * 88 * 4)
    assert given[True].mode is fast.CoarseMode.GIVEN
    for name in ("max2_row", "row_strip", "col_strip") + TOPS:
        assert_same_bits(getattr(given[True], name), getattr(given[False], name))
    assert_same_bits(given[True].full, c2.reshape(90, 88))


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_fused_top_lists_keep_the_lowest_cell_of_equal_values(monkeypatch, budget):
    # each B cell twice: every value of a row of C2 comes in equal pairs, and the top lists
    # hold, of equal values, the lower cell first (torch's topk may take either)
    monkeypatch.setattr(fast, "CPU_KERNELS", True)
    monkeypatch.setattr(fast, "STRIP", 3)
    a, b = _features(4, (20, 13), (16, 17), repeat_b=True)
    stats = fast.coarse_stats(a, b, budget, tile_bytes=6 * 4 * 272 * 4, top_k=5)
    table = mutual_matching(mutual_matching(correlation_4d(a, b))).reshape(260, 272).abs()
    for top, bound, values in (
        (stats.row_top, stats.row_bound, table),
        (stats.col_top, stats.col_bound, table.t()),
    ):
        n, m = values.shape
        cells = torch.arange(m).expand(n, m)
        # the order of (decreasing value, increasing cell): sort by cell, then stably by value
        by_value = torch.sort(values, dim=1, descending=True, stable=True)
        assert torch.equal(top, cells.gather(1, by_value.indices)[:, :5])
        assert_same_bits(bound, by_value.values[:, 5])
    assert torch.any(table[:, 0::2] == table[:, 1::2])  # the pairs are there


def test_fused_statistics_do_not_depend_on_the_thread_count(monkeypatch):
    monkeypatch.setattr(fast, "CPU_KERNELS", True)
    a, b = _features(6, (18, 23), (17, 21))
    before = torch.get_num_threads()
    try:
        runs = []
        for count in (1, 2):
            torch.set_num_threads(count)
            runs.append(fast.coarse_stats(a, b, 1 << 30, tile_bytes=5 * 4 * 357 * 4))
    finally:
        torch.set_num_threads(before)
    for name in EXACT + TOPS + ("row_sum", "col_sum"):
        assert_same_bits(getattr(runs[1], name), getattr(runs[0], name))


def test_the_kernels_take_torchs_thread_count():
    from xres.model import jit

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert jit.threads() == 1
    finally:
        torch.set_num_threads(before)
    assert jit.threads() == min(before, jit.numba.config.NUMBA_NUM_THREADS)


@pytest.mark.parametrize(
    "features", ["half", "empty"], ids=["fp16 features: torch passes", "no cells: torch passes"]
)
def test_what_the_kernels_do_not_take_goes_to_the_torch_passes(features):
    a, b = _features(1, (4, 5), (3, 6))
    if features == "half":
        assert not fast.coarse.fused_on_cpu(a.half()) and fast.coarse.fused_on_cpu(a)
    else:
        assert not fast.coarse.fused_on_cpu(a[..., :0])


# -- the integer maxima over float bits (``kernels``: vectorised, the same values) ----------
SPECIAL = [-3.0e38, -1.0, -1e-45, -0.0, 0.0, 1e-45, 0.5, 1.0, 3.0e38]


def test_keys_order_the_floats():
    from xres.model.fast import kernels

    values = np.array(SPECIAL, np.float32)
    keys = [kernels._key(np.int32(b)) for b in values.view(np.int32)]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)  # -0 below +0
    assert [kernels._key(k) for k in keys] == list(values.view(np.int32))  # its own inverse


@pytest.mark.parametrize(
    "row, want",
    [
        ([0.25, -1.0, 0.75, 0.5], 0.75),
        ([-2.0, -0.5, -1.0], -0.5),
        ([-0.0, 0.0, -1.0], 0.0),  # +0 is the max of the two zeros, whatever their order
        ([0.0, -0.0], 0.0),
        ([-0.0, -1.0], -0.0),
        ([], float(np.float32(-3.0e38))),  # LOWEST: the start of every maximum
        (list(np.linspace(-1, 1, 101)), 1.0),
    ],
)
def test_row_max_on_the_bits(row, want):
    from xres.model.fast import kernels

    got = kernels._row_max(np.array(row, np.float32))
    assert np.float32(got).tobytes() == np.float32(want).tobytes()


@pytest.mark.parametrize("m", [0, 1, 15, 16, 17, 33, 2048])
@pytest.mark.parametrize("strip", [16, 5, 3])
def test_strip_and_column_maxima_on_the_bits(m, strip):
    from xres.model.fast import kernels

    g = np.random.default_rng(m + strip)
    row = g.choice(np.array(SPECIAL + [-0.25, 0.125], np.float32), m).astype(np.float32)
    strips = np.full(-(-m // strip), np.nan, np.float32)
    kernels._strip_abs_max(row, strip, strips)
    want = [np.abs(row[t * strip : (t + 1) * strip]).max() for t in range(len(strips))]
    assert strips.tobytes() == np.array(want, np.float32).tobytes()
    col = g.choice(np.array(SPECIAL, np.float32), m).astype(np.float32)
    col_abs = np.abs(col)
    kernels._abs_column_max(row, col_abs)
    assert col_abs.tobytes() == np.maximum(np.abs(col), np.abs(row)).tobytes()
    out = np.empty_like(col)
    kernels._column_max(row, col, out)
    assert np.array_equal(out, np.maximum(col, row))


@pytest.mark.parametrize(
    "strips,lb,first,carried",
    [
        (1, 1, 0, False),  # one value
        (3, 200, 0, False),  # more B cells than one task (COLUMN_TASK): several tasks
        (3, 200, 2, True),  # the first strip began in the block before: merged by max
        (5, 63, 4, False),  # a later block, its first strip its own
        (1, 130, 6, True),  # a block inside one strip
    ],
)
def test_strips_to_columns_writes_the_search_layout(strips, lb, first, carried):
    from xres.model.fast import kernels

    g = np.random.default_rng(strips * lb + first)
    total = first + strips + 2
    before = np.abs(g.standard_normal((lb, total))).astype(np.float32)
    part = np.abs(g.standard_normal((strips, lb))).astype(np.float32)
    got = before.copy()
    kernels.strips_to_columns(got, first, part, carried)
    want = before.copy()
    want[:, first : first + strips] = part.T
    if carried:
        want[:, first] = np.maximum(before[:, first], part[0])
    assert got.tobytes() == want.tobytes()  # the other columns untouched
