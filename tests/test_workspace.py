"""The coarse correlation's buffer kept from one match to the next (``xres.model.workspace``):
the same bits, the buffer reused, the budget and the peak memory as without it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import assert_same_bits

from xres.data.images import read_image
from xres.eval.sweep import measure_peak
from xres.model import fast, searches
from xres.model.checkpoint import load_checkpoint
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.fast.coarse import CoarseMode
from xres.model.matcher import match_pair
from xres.model.resize import resized_shape
from xres.model.workspace import (
    COLUMN_STRIPS,
    CORRELATION,
    ROW_STRIPS,
    Workspace,
    empty,
)


def _coarse(seed, ha=5, wa=6, hb=4, wb=7, c=8):
    g = torch.Generator().manual_seed(seed)
    a = l2_normalise(torch.randn(1, c, ha, wa, generator=g))
    b = l2_normalise(torch.randn(1, c, hb, wb, generator=g))
    return a, b


@pytest.mark.parametrize(
    "first,second,reused",
    [
        ((100, torch.float32), (100, torch.float32), True),  # the same size again
        ((100, torch.float32), (60, torch.float32), True),  # smaller: a view of the buffer
        ((100, torch.float32), (101, torch.float32), False),  # larger: a new buffer
        ((100, torch.float32), (100, torch.float64), False),  # another dtype: a new buffer
    ],
)
def test_take_reuses_the_buffer_where_it_fits(first, second, reused):
    ws = Workspace()
    one = ws.take(first[0], first[1], "cpu")
    pointer = one.data_ptr()
    two = ws.take(second[0], second[1], "cpu")
    assert two.shape == (second[0],) and two.dtype == second[1] and two.is_contiguous()
    assert (two.data_ptr() == pointer) is reused
    held = max(first[0], second[0]) if reused else second[0]
    assert ws.nbytes == held * torch.empty(0, dtype=second[1]).element_size()


def test_nothing_is_held_off_the_cpu_nor_after_release():
    ws = Workspace()
    meta = ws.take(10, torch.float32, "meta")  # a device other than the CPU: not kept
    assert meta.device.type == "meta" and meta.shape == (10,) and ws.nbytes == 0
    ws.take(10, torch.float32, "cpu")
    assert ws.nbytes == 40
    ws.release()
    assert ws.nbytes == 0


def test_slots_hold_their_own_buffers_and_release_one_or_all():
    ws = Workspace()
    one = ws.take(100, torch.float32, "cpu")
    two = ws.take(50, torch.float32, "cpu", ROW_STRIPS)
    assert one.data_ptr() != two.data_ptr()
    assert ws.take(100, torch.float32, "cpu", CORRELATION).data_ptr() == one.data_ptr()
    assert (ws.nbytes_of(CORRELATION), ws.nbytes_of(ROW_STRIPS), ws.nbytes) == (400, 200, 600)
    ws.release(CORRELATION)
    assert (ws.nbytes_of(CORRELATION), ws.nbytes) == (0, 200)
    assert ws.take(50, torch.float32, "cpu", ROW_STRIPS).data_ptr() == two.data_ptr()
    ws.release()
    assert ws.nbytes == 0


def test_empty_takes_a_slot_or_a_new_tensor():
    ws = Workspace()
    held = empty(ws, COLUMN_STRIPS, 3, 4)
    assert held.shape == (3, 4) and held.dtype == torch.float32 and held.is_contiguous()
    assert ws.nbytes_of(COLUMN_STRIPS) == 48
    assert empty(ws, COLUMN_STRIPS, 2, 5).data_ptr() == held.data_ptr()
    assert empty(None, COLUMN_STRIPS, 2, 5).shape == (2, 5)


def test_correlation_into_a_buffer_has_the_products_bits():
    a, b = _coarse(0, c=64)
    out = torch.full((5 * 6 * 4 * 7 + 3,), float("nan"))[:-3]  # a view, stale contents
    assert_same_bits(correlation_4d(a, b, out=out), correlation_4d(a, b))
    assert correlation_4d(a, b, out=out).data_ptr() == out.data_ptr()


STATS_FIELDS = [
    f.name
    for f in dataclasses.fields(fast.CoarseStats)
    if f.type.startswith("torch.Tensor") and f.name not in ("coarse_A", "coarse_B", "full")
]


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_coarse_stats_in_a_workspace_have_the_same_bits(budget):
    ws = Workspace()
    for seed in range(3):  # later calls write over the earlier pair's values
        a, b = _coarse(seed)
        got = fast.coarse_stats(a, b, budget, workspace=ws)
        want = fast.coarse_stats(a, b, budget)
        assert got.mode == want.mode
        for name in STATS_FIELDS:
            if getattr(want, name) is None:
                assert getattr(got, name) is None
            else:
                assert_same_bits(getattr(got, name), getattr(want, name))
        if got.mode is CoarseMode.IN_PLACE:
            assert_same_bits(got.full, want.full)
            assert ws.nbytes_of(CORRELATION) == got.full.numel() * 4
            # the strip maxima in their slots, the same memory each time
            for slot, strips in ((ROW_STRIPS, got.row_strip), (COLUMN_STRIPS, got.col_strip)):
                assert ws.nbytes_of(slot) == strips.numel() * 4
                taken = ws.take(strips.numel(), torch.float32, "cpu", slot)
                assert strips.data_ptr() == taken.data_ptr()
        else:  # the tiled mode, for little memory, holds nothing between pairs
            assert ws.nbytes == 0


def test_the_tiled_mode_hands_a_held_buffer_back():
    ws = Workspace()
    a, b = _coarse(1, 8, 8, 8, 8)  # at least GEMM_ROWS cells, so that a tiny budget tiles
    assert fast.coarse_stats(a, b, 1 << 30, workspace=ws).mode is CoarseMode.IN_PLACE
    assert ws.nbytes_of(CORRELATION) == 64 * 64 * 4
    assert fast.coarse_stats(a, b, 0, workspace=ws).mode is CoarseMode.TILED
    assert ws.nbytes == 0


def test_the_default_budget_counts_the_held_buffer_as_free(monkeypatch):
    """A sweep's second pair sees the first one's buffer as used memory (MemAvailable);
    counted back, it gets the first pair's budget, hence its mode."""
    monkeypatch.setattr(searches, "free_bytes", lambda device: 10 << 30)
    cpu = torch.device("cpu")
    assert searches.default_budget(cpu) == int((10 << 30) * 0.4)
    assert searches.default_budget(cpu, held=5 << 30) == int((15 << 30) * 0.4)
    monkeypatch.setattr(searches, "free_bytes", lambda device: None)
    assert searches.default_budget(cpu, held=5 << 30) == 4 << 30


def test_a_second_match_keeps_the_in_memory_mode_though_its_buffer_is_used_memory(
    monkeypatch, official_dir
):
    model = load_checkpoint(official_dir / "xrcnet_random.pth.tar").model
    a = read_image(official_dir / "coffee_1.png")
    b = read_image(official_dir / "coffee_2.png")
    ws = Workspace()
    modes = []
    real = fast.coarse_stats

    def recording(*args, **kwargs):
        stats = real(*args, **kwargs)
        modes.append(stats.mode)
        return stats

    monkeypatch.setattr(fast, "coarse_stats", recording)
    # the whole C2 is kept where it and four tiles of it (here four times C2) fit 40% of
    # free memory: free memory of 13 C2, less what is held, keeps it whole only when the
    # held buffer is counted back (0.4 * 12 < 5)
    h, w = resized_shape(*a.shape[:2], 400)
    cells = (h // 16) * (w // 16)
    free = 13 * cells * cells * 4
    monkeypatch.setattr(searches, "free_bytes", lambda device: free - ws.nbytes)
    first = match_pair(model, a, b, 400, workspace=ws)
    second = match_pair(model, a, b, 400, workspace=ws)
    assert modes == [CoarseMode.IN_PLACE, CoarseMode.IN_PLACE]
    assert ws.nbytes > 0
    assert np.array_equal(second.matches_resized, first.matches_resized)
    assert np.array_equal(second.scores, first.scores)
    alone = match_pair(model, a, b, 400, memory_budget=1 << 34)
    assert np.array_equal(first.matches_resized, alone.matches_resized)
    assert np.array_equal(first.scores, alone.scores)


def test_the_method_keeps_the_buffer_between_pairs(official_dir):
    from xres.methods.xrcnet import XRCNetMethod

    method = XRCNetMethod(official_dir / "xrcnet_random.pth.tar")
    a = read_image(official_dir / "coffee_1.png")
    b = read_image(official_dir / "coffee_2.png")
    assert method.held_bytes == 0
    one = method.match(a, b, 320, 500)
    held = method.held_bytes
    h, w = resized_shape(*a.shape[:2], 320)
    cells = (h // 16) * (w // 16)
    strips = -(-cells // fast.STRIP)  # the row and the column strip maxima
    assert held == (cells * cells + 2 * cells * strips) * 4
    two = method.match(a, b, 320, 500)
    assert method.held_bytes == held
    assert np.array_equal(one.keypoints_A, two.keypoints_A)
    assert np.array_equal(one.scores, two.scores)
    method.forget_features()  # the end of a resolution: the buffer goes too
    assert method.held_bytes == 0


def test_the_peak_of_a_pair_counts_the_memory_held_for_it():
    with measure_peak("cpu") as plain:
        pass
    with measure_peak("cpu", held=1 << 30) as held:
        pass
    assert plain[0] is not None and held[0] is not None
    assert (1 << 30) <= held[0] < (1 << 30) + (64 << 20)
    assert plain[0] < 64 << 20
