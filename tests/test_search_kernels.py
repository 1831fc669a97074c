"""The full search's fused per-cell tests (``fast.search_kernels``) give the torch steps' bits."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from xres.model import fast
from xres.model.correlation import l2_normalise
from xres.model.fast import search
from xres.model.fast.bounds import TINY

MARGIN = 1e-5


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The floats' bits: -0 and +0 differ, as the sign of a zero map value reaches a score."""
    return t.contiguous().view(torch.int32)


def _both(monkeypatch, run):
    """``run()`` with the fused kernels, then with the torch steps (as on a GPU)."""
    fused = run()
    monkeypatch.setattr(fast, "CPU_KERNELS", False)
    torch_steps = run()
    monkeypatch.setattr(fast, "CPU_KERNELS", True)
    return fused, torch_steps


def _chunk(seed, ng=5, slots=4, m=300):
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(ng, 4, m, generator=g) * 1e-3
    rows[:, :, :20] = 0.0  # zero entries: products of -0 and +0
    rows[0, :, 20:40] = -rows[0, :, 20:40].abs()  # with zero weights: -0 map values
    weights = torch.rand(ng, slots, 4, generator=g)
    weights[:, 0, 1:] = 0.0  # a query on its cell's corner: three zero weights
    weights[:, 1] = 0.0  # a query at fine (0, 0): the official damping zeroes all four
    total = torch.rand(ng, slots, generator=g) * 1e-2 + 1e-3
    total[1, :] = -total[1, :]  # a map whose sum is negative
    part = SimpleNamespace(weights=weights, total=total)
    part.maps = lambda r: search._Groups.maps(part, r)
    present = torch.rand(ng, slots, generator=g) < 0.8
    present[2] = False  # a group with no query
    group, slot = present.nonzero().unbind(1)
    kept = torch.rand(ng, m, generator=g) < 0.7
    kept[3] = False  # a group that keeps no cell: its queries need none
    grid = fast.FineGrid(l2_normalise(torch.randn(1, 8, 8, 8, generator=g)), 4)
    side = SimpleNamespace(target=grid, margin=MARGIN)
    return g, side, part, rows, kept, group, slot


def _ties(g, maps, n):
    """Bests (n,) of which some equal ``_beats``'s threshold at a cell exactly (not beaten:
    needed) and some are the next float above it (beaten)."""
    val = torch.rand(n, generator=g) * 1e-1
    val[1::3] = float("-inf")  # no best yet
    threshold = (maps.abs() * (1 + MARGIN)).add_(TINY)
    for j in range(0, n, 3):
        val[j] = threshold[j, 50 + j]
    for j in range(2, n, 3):
        val[j] = torch.nextafter(threshold[j, 60 + j], torch.tensor(1.0))
    return val


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("with_reverse", [False, True], ids=["no threshold", "threshold"])
def test_stage_c_fused_gives_the_torch_steps_bits(monkeypatch, seed, with_reverse):
    g, side, part, rows, kept, group, slot = _chunk(seed)
    maps = part.maps(rows)[group, slot]
    val = _ties(g, maps, group.numel())
    reverse = torch.rand(kept.shape, generator=g) * 1e-3 if with_reverse else None

    def run():
        return search._needed_by_weight(side, part, rows, kept, group, slot, val, reverse)

    fused, steps = _both(monkeypatch, run)
    for got, want in zip(fused[:2], steps[:2]):  # maps and bound, sign bits included
        assert torch.equal(_bits(got), _bits(want))
    assert torch.equal(fused[2], steps[2])
    assert (fused[1] == 0).any() and fused[2].any() and not fused[2].all()
    assert (_bits(fused[0]) == _bits(torch.tensor(-0.0))).any()  # -0 map values met
    n = group.numel()
    assert fused[2][torch.arange(0, n, 3), 50 + torch.arange(0, n, 3)].any()  # ties: needed
    if with_reverse:
        assert torch.equal(fused[3], steps[3])
        assert torch.isinf(fused[3]).any()  # queries that need no cell: -inf
    else:
        assert fused[3] is None and steps[3] is None


@pytest.mark.parametrize("seed", range(3))
def test_stage_e_fused_gives_the_torch_steps_bits(monkeypatch, seed):
    # the bound |min(|q . mean| + radius, 1) * map value| and the cells it lets go; ties at
    # the margin, magnitudes above 1 (clamped), a projection's bound or the exact one
    g, side, part, rows, kept, group, slot = _chunk(seed, m=48)  # the grid's 4 cells, 12 times
    # fine features near their cell's own direction: radii far below 1, so the bound is
    # not clamped to 1 and its every term counts
    base = torch.randn(1, 8, 2, 2, generator=g).repeat_interleave(4, 2).repeat_interleave(4, 3)
    noise = 0.05 * torch.randn(1, 8, 8, 8, generator=g)
    noise[..., 4:, 4:] *= 40  # but the last cell's: a radius near 1, so the bound is clamped
    grid = fast.FineGrid(l2_normalise(base + noise), 4)
    side.target = grid
    maps = part.maps(rows)[group, slot]
    n = group.numel()
    cells = torch.arange(48) % grid.no_cell
    feats = l2_normalise(torch.randn(n, 8, 1, 1, generator=g)).view(n, 8)
    radius = grid.bounds()[1][cells]
    val = torch.rand(n, generator=g) * 1e-2
    for j in range(0, n, 2):  # a tie at cell j % 48: needed
        mag = grid.mean_cosines(feats[j : j + 1], cells[j % 48 : j % 48 + 1], 2.0**-24)
        mag = mag.magnitude()
        bound = (mag + radius[j % 48]).clamp(max=1.0).mul(maps[j, j % 48]).abs()
        val[j] = (bound * (1 + MARGIN)).add_(TINY)[0, 0]
    need = torch.rand(n, 48, generator=g) < 0.9
    monkeypatch.setattr(fast, "TIGHTEN_SHARE", 0.0)  # always tighten

    def run():
        return search._tighten_by_cosine(side, feats, cells, maps, val, maps.abs(), need.clone())

    for dims in (0, 3):  # the exact q . mean, the means' projection
        monkeypatch.setattr(fast, "MEAN_PROJECTION_DIMS", dims)
        grid._mean_projections.clear()
        fused, steps = _both(monkeypatch, run)
        assert torch.equal(_bits(fused[0]), _bits(steps[0]))
        assert torch.equal(fused[1], steps[1]) and torch.equal(fused[2], steps[2])
        assert not fused[1].all() and fused[1].any()
        assert (fused[0] == maps.abs()).any()  # clamped to 1
        nonzero = maps != 0  # (the chunk's first 20 cells have zero rows)
        assert (fused[0] < maps.abs())[nonzero].float().mean() > 0.5  # mostly below |map|
    monkeypatch.setattr(fast, "MEAN_PROJECTION_DIMS", 0)
    bound, need_e, _ = run()
    ties = torch.arange(0, n, 2)
    assert need_e[ties, ties % 48][need[ties, ties % 48]].all()  # a tie is not beaten


def test_the_kernels_run_only_on_float32_cpu_grids(monkeypatch):
    grid32 = fast.FineGrid(torch.zeros(1, 8, 4, 4), 4)
    grid64 = fast.FineGrid(torch.zeros(1, 8, 4, 4, dtype=torch.float64), 4)
    assert search._fused(grid32) and not search._fused(grid64)
    monkeypatch.setattr(fast, "CPU_KERNELS", False)
    assert not search._fused(grid32)


def test_the_margin_is_float32_arithmetic_as_in_torch():
    # the kernels pass 1 + margin and TINY as float32: torch multiplies a float32 tensor by
    # a Python scalar in float32 (a float64 product rounded once would differ)
    b = torch.rand(100000, generator=torch.Generator().manual_seed(0)) * 1e-3
    want = (b * (1 + MARGIN)).add_(TINY)
    got = b.numpy() * np.float32(1 + MARGIN) + np.float32(TINY)
    assert torch.equal(torch.from_numpy(got), want)
    rounded_once = (b.double().numpy() * (1 + MARGIN) + TINY).astype(np.float32)
    assert not np.array_equal(rounded_once, want.numpy())  # the test can tell them apart


@pytest.mark.parametrize("seed", range(3))
def test_pruning_after_a_probe_fused_gives_the_torch_steps_need_and_union(monkeypatch, seed):
    g = torch.Generator().manual_seed(seed)
    n, m = 9, 2500  # cells in 3 column blocks of the kernel, the last one short
    bound = torch.rand(n, m, generator=g) * 1e-2
    bound[:, 1000:1100] = 0.0  # zero bounds: a zero best does not beat them (TINY)
    val = _ties(g, bound, n)
    val[0] = 0.0
    need = torch.rand(n, m, generator=g) < 0.5
    need[:, 2400:] = False  # cells no query needs

    def run():
        mask = need.clone()
        return search._still_needed(
            SimpleNamespace(cells=torch.zeros(1, 1, 8)), mask, bound, val, MARGIN
        ), mask

    monkeypatch.setattr(search, "_fused", lambda grid: fast.CPU_KERNELS)
    (used_f, need_f), (used_t, need_t) = _both(monkeypatch, run)
    assert torch.equal(need_f, need_t) and torch.equal(used_f, used_t)
    assert 0 < used_f.numel() < 2400 and need_f.sum() < need.sum()
    assert need_f[torch.arange(0, n, 3), 50 + torch.arange(0, n, 3)].any()  # ties: needed


@pytest.mark.parametrize("columns", [False, True], ids=["estimates at used", "at every cell"])
def test_first_probe_fused_picks_the_torch_steps_cells(monkeypatch, columns):
    # distinct estimates: the same cells as torch's topk; a query that needs fewer cells
    # than PROBE_CELLS, or none, probes what it needs
    g = torch.Generator().manual_seed(7)
    n, m = 6, 300
    maps = torch.randn(n, m, generator=g) * 1e-3
    cosine_all = torch.randn(n, m, generator=g)
    need = torch.rand(n, m, generator=g) < 0.6
    need[1] = False
    need[2] = False
    need[2, [5, 17]] = True
    used = need.any(dim=0).nonzero().squeeze(1)
    cosine, cols = (cosine_all, used) if columns else (cosine_all[:, used].contiguous(), None)
    grid = SimpleNamespace(cells=torch.zeros(1, 1, 8))
    monkeypatch.setattr(search, "_fused", lambda grid: fast.CPU_KERNELS)

    def run():
        return search._cheap_probe_cells(grid, cosine, cols, maps, need, used)

    fused, steps = _both(monkeypatch, run)
    assert torch.equal(fused, steps)
    assert {5, 17} <= set(fused.tolist())  # the query of two needed cells probes both
    estimate = (cosine_all * maps).masked_fill(~need, float("-inf"))
    best = estimate.argmax(dim=1)[need.any(dim=1)]
    assert set(best.tolist()) <= set(fused.tolist())  # each query's largest estimate
