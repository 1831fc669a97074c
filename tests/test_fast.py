"""The fast path returns the dense reference's matches and scores."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import assert_same_bits

from xres.data.images import read_image
from xres.model import extract, fast, reweight
from xres.model.checkpoint import load_checkpoint
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.matcher import match_pair
from xres.model.mutual import mutual_matching


def _random_case(seed, ha=5, wa=6, hb=4, wb=7, c=8, dtype=torch.float32, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    coarse_A = l2_normalise(torch.randn(1, c, ha, wa, generator=g, dtype=dtype)).to(device)
    coarse_B = l2_normalise(torch.randn(1, c, hb, wb, generator=g, dtype=dtype)).to(device)
    fine_A = l2_normalise(torch.randn(1, c, 4 * ha, 4 * wa, generator=g, dtype=dtype)).to(device)
    fine_B = l2_normalise(torch.randn(1, c, 4 * hb, 4 * wb, generator=g, dtype=dtype)).to(device)
    return coarse_A, coarse_B, fine_A, fine_B


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_fast_equals_dense_on_random_inputs(seed, budget, device, dtype):
    coarse_A, coarse_B, fine_A, fine_B = _random_case(seed, dtype=dtype, device=device)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=4 * 7 * 4 * 8 * 3)
    assert (stats.mode is fast.CoarseMode.TILED) == (budget == 0)
    assert torch.allclose(
        stats.max2_row, corr.flatten(1, 3)[0].flatten(1).max(1).values.float(), rtol=1e-5
    )
    for source_is_A, (s, t) in ((True, (fine_A, fine_B)), (False, (fine_B, fine_A))):
        h, w = s.shape[-2:]
        q = torch.stack([torch.arange(w).repeat_interleave(h), torch.arange(h).repeat(w)], 1)
        q = q.to(device)
        m_dense, s_dense = reweight.dense_best_matches(corr, s, t, q, 4, source_is_A)
        counters = {}
        m_fast, s_fast = fast.fast_best_matches(stats, s, t, q, 4, source_is_A, counters)
        assert torch.equal(m_fast, m_dense)
        # scores agree to float32 rounding of the map's sum, which grows when the map's
        # values nearly cancel (cond = sum |map| / |sum map|)
        weights, cells = reweight.bilinear_corners(q, 4, s.shape[-2] // 4, s.shape[-1] // 4)
        table = corr.reshape(corr.shape[2] * corr.shape[3], -1)
        table = table if source_is_A else table.t()
        raw = (table[cells].float() * weights.unsqueeze(2)).sum(1)
        cond = raw.abs().sum(1) / raw.sum(1).abs().clamp(min=1e-30)
        tol = 1e-5 * s_dense.abs().float() * cond.clamp(min=1) + 1e-9
        assert torch.all((s_fast - s_dense.to(s_fast.dtype)).abs().float() <= tol)
        # the masked query (0, 0) has an all-zero map: the dense answer is flat index 0
        assert m_fast[0].tolist() == [0, 0] and float(s_fast[0]) == 0.0


def test_pruning_settles_peaked_maps_early():
    # one-hot features: each map has a single non-zero cell -> the group step settles
    feats = torch.eye(64).view(1, 64, 8, 8)
    coarse = torch.eye(4).view(1, 4, 2, 2)
    stats = fast.coarse_stats(coarse, coarse, 1 << 20)
    q = torch.tensor([[1, 1], [5, 6], [7, 7]])
    counters = {}
    m, _ = fast.fast_best_matches(stats, feats, feats, q, 4, True, counters)
    assert m.tolist() == q.tolist()
    assert counters["group"] == 3


@pytest.mark.parametrize("step", ["group", "full", "full-probed"])
def test_ties_go_to_the_lowest_flat_index(monkeypatch, step):
    # target fine features all equal: every position of the best cell ties
    if step != "group":  # no group rounds: the full search, with or without its probe
        monkeypatch.setattr(fast, "GROUP_ROUNDS", 0)
        monkeypatch.setattr(fast, "PROBE_UNION", 0 if step == "full-probed" else 1 << 30)
    coarse_A = l2_normalise(torch.ones(1, 2, 1, 2))
    coarse_B = l2_normalise(torch.ones(1, 2, 2, 2))
    fine_A = l2_normalise(torch.ones(1, 2, 4, 8))
    fine_B = l2_normalise(torch.ones(1, 2, 8, 8))
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, 1 << 20)
    q = torch.tensor([[3, 2], [6, 1]])
    m_dense, _ = reweight.dense_best_matches(corr, fine_A, fine_B, q, 4, True)
    counters = {}
    m_fast, _ = fast.fast_best_matches(stats, fine_A, fine_B, q, 4, True, counters)
    assert torch.equal(m_fast, m_dense)
    assert counters["full"] == 2  # a tie is never beaten: both reach the full search


@pytest.mark.parametrize(
    "name,ckpt",
    [
        ("golden_coffee_640.npz", "xrcnet_random.pth.tar"),
        ("golden_nc_coffee_400.npz", "xrcnet_nc_random.pth.tar"),
    ],
)
@pytest.mark.parametrize("budget", [None, 64 << 10], ids=["default", "tiled"])
@pytest.mark.parametrize("top", [2000, 50])
def test_fast_path_identical_to_dense_on_fixtures(official_dir, name, ckpt, budget, top):
    golden = np.load(official_dir / name)
    model = load_checkpoint(official_dir / ckpt).model
    a = read_image(official_dir / "coffee_1.png")
    b = read_image(official_dir / "coffee_2.png")
    r = int(golden["resolution"])
    dense = match_pair(model, a, b, r, path="dense", top=top)
    quick = match_pair(model, a, b, r, path="fast", memory_budget=budget, top=top)
    assert_same_matches(quick, dense)  # with top 50 the pruned passes leave pairs out
    # the goldens' count to a near-tie (made on another CPU: see test_oracle)
    assert abs(len(quick.scores) - min(top, len(golden["scores"]))) <= 1


def assert_same_matches(a, b, rtol=1e-5):
    """The same set of matches, each with the same score (order may differ only among
    matches whose scores are equal to rounding)."""
    sa = {tuple(m): s for m, s in zip(a.matches_resized.tolist(), a.scores.tolist())}
    sb = {tuple(m): s for m, s in zip(b.matches_resized.tolist(), b.scores.tolist())}
    assert len(sa) == len(a.scores) and sa.keys() == sb.keys()
    for key, score in sa.items():
        assert abs(score - sb[key]) <= rtol * abs(sb[key]) + 1e-12
    assert np.all(np.diff(a.scores) <= 1e-6 * np.abs(a.scores[:-1]) + 1e-12)


@pytest.mark.parametrize("strip", [16, 5])
@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_strip_maxima(monkeypatch, strip, budget):
    # tiles of 6 rows: the strips of A cells (5 or 16) straddle tiles
    monkeypatch.setattr(fast, "STRIP", strip)
    coarse_A, coarse_B, _, _ = _random_case(3)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    table = corr.reshape(30, 28).abs()
    stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=4 * 7 * 4 * 8 * 3)
    assert stats.info["tile_rows"] == 6
    for strips, values in ((stats.row_strip, table), (stats.col_strip, table.t())):
        n, m = values.shape
        assert strips.shape == (n, -(-m // strip))
        for j in range(strips.shape[1]):
            expected = values[:, j * strip : (j + 1) * strip].amax(dim=1)
            assert torch.allclose(strips[:, j], expected, rtol=1e-6, atol=0)


def test_partial_selection_from_stats_matches_dense():
    coarse_A, coarse_B, _, _ = _random_case(7)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, 0, tile_bytes=1024)
    q_dense = extract.select_queries(corr, (20, 24), 4, "partial")
    q_fast = extract.select_queries(None, (20, 24), 4, "partial", coarse_max=stats.max2_row)
    assert torch.equal(q_dense, q_fast)


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
@pytest.mark.parametrize(
    "tighten,mean_dims",
    [(1.0, 0), (0.0, 0), (0.0, 3)],
    ids=["weight-bound", "cosine-bound", "projected-mean-bound"],
)
@pytest.mark.parametrize("rounds", [0, 1])
@pytest.mark.parametrize(
    "probe,dims,trials",
    [(1 << 30, 0, 4), (0, 0, 4), (0, 3, 1 << 30), (0, 3, 0)],
    ids=["unprobed", "probed", "projected", "screened-first"],
)
def test_full_search_equals_dense(
    monkeypatch, budget, tighten, mean_dims, rounds, probe, dims, trials, dtype
):
    # one top cell per row and (almost) no group rounds: most queries go to the full search,
    # with no best yet (0 rounds) or one to prune with; small blocks of queries, both bounds
    # (the cosine bound from the exact q . mean, or from the means' projection on 3 of the 8
    # channels), with and without the probe of each query's most promising cells, ordered by
    # the cell mean's estimate, then by the projection's bound (3 of the 8 channels), or by
    # that bound first (from the second block on: a share of 2 is never reached)
    monkeypatch.setattr(fast, "MEAN_PROJECTION_DIMS", mean_dims)
    monkeypatch.setattr(fast, "PROJECTION_DIMS", dims)
    monkeypatch.setattr(fast, "CHEAP_PROBE_TRIALS", trials)
    monkeypatch.setattr(fast, "CHEAP_PROBE_SHARE", 2.0 if trials == 0 else 0.5)
    monkeypatch.setattr(fast, "TOP_K", 1)
    monkeypatch.setattr(fast, "GROUP_ROUNDS", rounds)
    monkeypatch.setattr(fast, "TIGHTEN_SHARE", tighten)
    monkeypatch.setattr(fast, "NEEDED_BLOCK", 5)
    monkeypatch.setattr(fast, "FULL_CHUNK_GROUPS", 2)
    monkeypatch.setattr(fast, "SHARED_ROW_CHUNKS", 3)  # (tiled) rows rebuilt for 6 groups
    monkeypatch.setattr(fast, "PROBE_UNION", probe)  # 0: every block probes first
    monkeypatch.setattr(fast, "STRIP", 3)  # strips of 3 cells, across rows of the grid
    for seed in range(3):
        coarse_A, coarse_B, fine_A, fine_B = _random_case(seed, dtype=dtype)
        corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
        stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=4 * 7 * 4 * 8 * 3)
        h, w = fine_A.shape[-2:]
        q = torch.stack([torch.arange(w).repeat_interleave(h), torch.arange(h).repeat(w)], 1)
        counters = {}
        m_fast, s_fast = fast.fast_best_matches(stats, fine_A, fine_B, q, 4, True, counters)
        m_dense, s_dense = reweight.dense_best_matches(corr, fine_A, fine_B, q, 4, True)
        assert counters["full"] > q.shape[0] // 8  # step 2 runs for many queries
        assert torch.equal(m_fast, m_dense)
        assert torch.allclose(s_fast.double(), s_dense.double(), rtol=1e-4, atol=1e-9)


def _subspace_rows(g, n, c, rank, noise):
    """Unit rows (n, c) in a random ``rank``-dimensional subspace, plus ``noise``."""
    basis = torch.linalg.qr(torch.randn(c, rank, generator=g, dtype=torch.float64))[0]
    rows = torch.randn(n, rank, generator=g, dtype=torch.float64) @ basis.t()
    rows += noise * torch.randn(n, c, generator=g, dtype=torch.float64)
    return rows / rows.norm(dim=1, keepdim=True)


# the projections' cases: channels, principal directions, the features' subspace, noise
PROJECTION_CASES = [
    ("random unit features", 16, 4, 16, 0.0, torch.float32),
    ("features in the projection's subspace", 16, 4, 4, 0.0, torch.float32),
    ("features near that subspace", 64, 8, 8, 1e-3, torch.float32),
    ("a subspace larger than the projection", 64, 8, 12, 0.0, torch.float32),
    ("one direction", 16, 1, 16, 0.0, torch.float32),
    ("float64 features", 16, 4, 4, 0.0, torch.float64),
    ("fp16 features", 16, 4, 4, 0.0, torch.float16),
]


@pytest.mark.parametrize("case,c,dims,rank,noise,dtype", PROJECTION_CASES)
@pytest.mark.parametrize("kernels", [True, False])
def test_projection_bounds_every_scored_product(
    monkeypatch, case, c, dims, rank, noise, dtype, kernels
):
    # the bound of stage f is at least every product the search would score (the float
    # product map * cos of the GEMM of gemm_rows rows), for positive and negative map values;
    # in the subspace (no residual) it is also tight, up to its slack. On the CPU in float32
    # the kernel computes it (``search_kernels.projection_bounds``, its own rounding), else
    # the torch products; both are held to the same bounds
    monkeypatch.setattr(fast, "CPU_KERNELS", kernels)
    g = torch.Generator().manual_seed(5)
    features = _subspace_rows(g, 40 * 16, c, rank, noise).to(dtype).view(40, 16, c)
    queries = _subspace_rows(g, 37, c, rank, noise).to(dtype)
    scored = fast.bounds.unit_roundoff(queries, features)
    projection = fast.CellProjection(features, dims, scored)
    cells = torch.randperm(40, generator=g)[:30]
    maps = torch.randn(37, 30, generator=g) * 1e-3
    maps[:, :5] = -maps[:, :5].abs()  # negative map values: the lowest cosine counts
    maps[0, 5] = 0.0  # no product can be positive there
    from xres.model.fast import search_kernels

    calls = []
    real = search_kernels.projection_bounds
    monkeypatch.setattr(search_kernels, "projection_bounds", lambda *a: calls.append(real(*a)))
    bound = projection.cell_bounds(queries, cells, maps)
    assert len(calls) == (kernels and dtype != torch.float64)  # float32 bounds: the kernel
    panel = features[cells].reshape(-1, c)
    cos = (fast.gemm_rows(queries) @ panel.t())[:37].view(37, 30, 16)
    products = (cos * maps.unsqueeze(2)).amax(dim=2)  # in the dtype the search scores in
    assert not fast.bounds._beats(products, bound).any(), case  # what the search relies on
    assert torch.all(bound >= 0) and bound[0, 5] == 0, case
    if dtype == torch.float32:  # no rounding to the bound's dtype: exactly above
        assert torch.all(bound >= products), case
    if rank <= dims and noise == 0 and dtype != torch.float16:
        tight = products.float().clamp(min=0) + maps.abs() * 2 * projection.slack
        assert torch.all(bound <= tight * (1 + 1e-6)), case
    assert projection.slack < (0.2 if dtype == torch.float16 else 1e-3)


@pytest.mark.parametrize("case,c,dims,rank,noise,dtype", PROJECTION_CASES)
def test_mean_projection_bounds_every_cosine_of_a_cell(case, c, dims, rank, noise, dtype):
    # stage e's bound from the means' projection, min(1, bound + radius), is at least every
    # cosine the search would score in the cell (the GEMM of gemm_rows rows), and its
    # estimate is q . mean up to the bound's residual part; in the subspace it is tight
    g = torch.Generator().manual_seed(9)
    features = _subspace_rows(g, 40 * 16, c, rank, noise).to(dtype).view(1, 40, 16, c)
    grid = fast.FineGrid(
        features.view(1, 5, 8, 4, 4, c).permute(0, 5, 1, 3, 2, 4).reshape(1, c, 20, 32), 4
    )
    assert torch.equal(grid.cells[:-1], features[0])  # the cells are those rows
    queries = _subspace_rows(g, 37, c, rank, noise).to(dtype)
    scored = fast.bounds.unit_roundoff(queries, grid.cells)
    cells = torch.randperm(40, generator=g)[:30]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(fast, "MEAN_PROJECTION_DIMS", dims)
        mean = grid.mean_cosines(queries, cells, scored)
    estimate, magnitude = mean.estimate, mean.magnitude()
    assert len(grid._mean_projections) == 1  # built once, for this precision
    mean, radius = grid.bounds()
    exact = queries.double() @ mean[cells].double().t()
    assert torch.all(magnitude.double() >= exact.abs()), case
    cos = (fast.gemm_rows(queries) @ features[0, cells].reshape(-1, c).t())[:37]
    cos = cos.view(37, 30, 16).abs().amax(dim=2)  # in the dtype the search scores in
    bound = (magnitude + radius[cells]).clamp(max=1.0)
    assert not fast.bounds._beats(cos, bound).any(), case  # what stage e relies on
    residual = magnitude.double() - estimate.double().abs()
    assert torch.all((estimate.double() - exact).abs() <= residual), case
    if rank <= dims and noise == 0 and dtype != torch.float16:
        projection = next(iter(grid._mean_projections.values()))
        assert torch.all(residual <= 2 * projection.slack), case


@pytest.mark.parametrize("dims", [0, 5], ids=["off", "more than half the channels"])
def test_mean_cosines_are_exact_where_the_projection_is_off(monkeypatch, dims):
    g = torch.Generator().manual_seed(4)
    grid = fast.FineGrid(l2_normalise(torch.randn(1, 8, 12, 16, generator=g)), 4)
    queries = l2_normalise(torch.randn(7, 8, 1, 1, generator=g)).view(7, 8)
    cells = torch.tensor([0, 5, 11, 3])
    monkeypatch.setattr(fast, "MEAN_PROJECTION_DIMS", dims)
    mean = grid.mean_cosines(queries, cells, 2.0**-24)
    estimate, magnitude = mean.estimate, mean.magnitude()
    assert torch.equal(estimate, grid.mean_products(queries, cells))
    assert torch.equal(magnitude, estimate.abs()) and not grid._mean_projections


def test_projection_prunes_the_full_search_of_flat_maps_with_the_dense_matches(
    monkeypatch, official_dir
):
    # the demo model's maps are flat: its full search screens unions by the projection
    # (stage f); the answers are the dense search's, and bit for bit those without stage f
    from xres.assets import demo_checkpoint
    from xres.model.matcher import extract_features

    model = load_checkpoint(demo_checkpoint()).model
    a = read_image(official_dir / "coffee_1.png")
    b = read_image(official_dir / "coffee_2.png")
    dense_A, dense_B = (extract_features(model, x, 160, path="dense") for x in (a, b))
    corr = mutual_matching(mutual_matching(correlation_4d(dense_A.coarse, dense_B.coarse)))
    h, w = dense_A.fine_shape
    q = torch.stack([torch.arange(w).repeat_interleave(h), torch.arange(h).repeat(w)], 1)
    m_dense, s_dense = reweight.dense_best_matches(corr, dense_A.fine, dense_B.fine, q, 4, True)
    monkeypatch.setattr(fast, "PROBE_UNION", 16)  # every union of more than 16 cells
    answers = {}
    for dims in (0, 32):
        monkeypatch.setattr(fast, "PROJECTION_DIMS", dims)
        fast_A, fast_B = (extract_features(model, x, 160) for x in (a, b))
        stats = fast.coarse_stats(fast_A.coarse, fast_B.coarse, 1 << 30)
        counters = {}
        answers[dims] = fast.fast_best_matches(
            stats, fast_A.fine, fast_B.fine, q, 4, True, counters
        )
        assert counters["full"] > q.shape[0] // 4
        assert bool(fast_B.fine._projections) == (dims > 0)  # built, and used, with dims only
    for m_fast, s_fast in answers.values():
        assert torch.equal(m_fast, m_dense)
        assert torch.allclose(s_fast, s_dense, rtol=1e-5, atol=0)
    assert torch.equal(answers[0][1], answers[32][1])


@pytest.mark.parametrize("rounds", [1, 2])
def test_group_search_settles_each_query_on_its_own(monkeypatch, rounds):
    # step 1 settles a query once its own best beats all its bounds, even while other
    # queries of its source cell still need candidates; a settled query has the dense answer
    monkeypatch.setattr(fast, "GROUP_ROUNDS", rounds)
    mixed = 0
    for seed in range(3):
        coarse_A, coarse_B, fine_A, fine_B = _random_case(seed, ha=6, wa=8, hb=6, wb=8, c=16)
        corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
        stats = fast.coarse_stats(coarse_A, coarse_B, 1 << 30)
        q = torch.stack([torch.arange(32).repeat_interleave(24), torch.arange(24).repeat(32)], 1)
        m_dense, _ = reweight.dense_best_matches(corr, fine_A, fine_B, q, 4, True)
        side = fast._Side(stats, True, 4, fast.FineGrid(fine_A, 4), fast.FineGrid(fine_B, 4))
        weights, corners = reweight.bilinear_corners(q, 4, 6, 8)
        total = ((weights.double() * side.sums[corners]).sum(dim=1) + reweight.ROW_EPS).float()
        val, idx, settled = fast._group_search(side, q, weights, corners, total)
        assert 0 < int(settled.sum()) < q.shape[0]
        flat = m_dense[:, 1] * 32 + m_dense[:, 0]
        assert torch.equal(idx[settled], flat[settled])
        _, s_fast = fast.fast_best_matches(stats, fine_A, fine_B, q, 4, True)  # = dense (above)
        assert torch.equal(val[settled], s_fast[settled])
        cell = (q[:, 1] // 4) * 8 + q[:, 0] // 4
        some = torch.zeros(48, dtype=torch.bool).index_put_((cell,), settled, accumulate=True)
        every = torch.ones(48, dtype=torch.bool)
        every[cell[~settled]] = False
        mixed += int((some & ~every).sum())  # cells with settled and open queries
    assert mixed > 0


def test_fine_grid_layout_and_bounds():
    g = torch.Generator().manual_seed(3)
    features = l2_normalise(torch.randn(1, 6, 8, 12, generator=g))
    grid = fast.FineGrid(features, 4)
    assert grid.cells.shape == (2 * 3 + 1, 16, 6) and not grid.cells[-1].any()
    # cell (row 1, column 2), position (dy 3, dx 1) is fine pixel (y 7, x 9)
    assert torch.equal(grid.cells[1 * 3 + 2, 3 * 4 + 1], features[0, :, 7, 9])
    flat = grid.flat_indices(torch.tensor([[5]]))[0]  # cell (1, 2): rows 4..7, columns 8..11
    assert flat.tolist() == [y * 12 + x for y in range(4, 8) for x in range(8, 12)]
    # |q . f| <= |q . mean| + radius for every fine feature f of a cell and unit q
    mean, radius = grid.bounds()
    unit = l2_normalise(torch.randn(50, 6, 1, 1, generator=g)).view(50, 6)
    cos = torch.einsum("qc,lpc->qlp", unit, grid.cells[:-1]).abs().amax(dim=2)
    assert torch.all(cos <= (unit @ mean.t()).abs() + radius)
    assert torch.all(radius < 2)  # and the bound is not vacuous: |f - mean| < 2


def test_queries_grouped_by_cell_and_restored():
    g = torch.Generator().manual_seed(0)
    q = torch.randint(0, 16, (200, 2), generator=g)
    uniq, inverse = fast._unique_by_cell(q, 4, 4)
    assert torch.equal(uniq[inverse], q)
    assert uniq.unique(dim=0).shape[0] == uniq.shape[0]
    key = (uniq[:, 1] // 4) * 4 + uniq[:, 0] // 4
    assert torch.all(key[1:] >= key[:-1])  # each cell's queries together, cells in order


def test_products_of_gemm_rows_rows_have_the_bits_of_large_products():
    # the fast path pads its fine products to GEMM_ROWS rows so that each cosine has the same
    # bits as in the reference's large product; fewer rows may take another kernel
    g = torch.Generator().manual_seed(0)
    queries = l2_normalise(torch.randn(1, 256, 40, 30, generator=g))[0].flatten(1).t()
    targets = l2_normalise(torch.randn(1, 256, 20, 20, generator=g))[0].flatten(1).t()
    large = queries @ targets.t()
    for start in (0, 7, 500):
        rows = queries[start : start + fast.GEMM_ROWS]
        assert_same_bits(rows @ targets.t(), large[start : start + fast.GEMM_ROWS])
        batched = torch.bmm(rows.unsqueeze(0), targets[:48].t().unsqueeze(0))[0]
        assert_same_bits(batched, large[start : start + fast.GEMM_ROWS, :48])
    # fewer rows or columns, padded by row_products (as every rebuilt C2 entry), batched or
    # not, with targets gathered anywhere and as few as one: 2 columns were padding enough
    # on the Xeons, not on the EPYC (``gemm``)
    for n in (1, 4, 7, 15):
        rows = queries[3 : 3 + n]
        assert_same_bits(fast.row_products(rows, targets.t()), large[3 : 3 + n])
        for columns in (1, 2, 5, 15):
            picked = torch.randint(0, targets.shape[0], (50, columns), generator=g)
            chosen = torch.randint(0, queries.shape[0], (50, n), generator=g)
            got = fast.row_products(queries[chosen], targets[picked].transpose(1, 2))
            want = large[chosen.unsqueeze(2), picked.unsqueeze(1)]
            assert_same_bits(got, want)


def test_bound_margin_covers_the_rounding_of_cosines():
    # the |weight| bound assumes a computed cosine is at most 1 + BOUND_MARGIN: the largest
    # excess of a float32 self-product of unit vectors (cosine 1) over 1, in the products the
    # fast path computes, must stay well inside the margin
    g = torch.Generator().manual_seed(1)
    features = l2_normalise(torch.randn(1, 256, 64, 64, generator=g))[0].flatten(1).t()
    excess = 0.0
    for start in range(0, features.shape[0], 512):
        panel = features[start : start + 512]
        for r in range(0, panel.shape[0], fast.GEMM_ROWS):
            products = panel[r : r + fast.GEMM_ROWS] @ panel.t()
            excess = max(excess, float(products.diagonal(offset=r).max()) - 1.0)
    assert 0.0 < excess < fast.BOUND_MARGIN / 4


def _dense_pairs(seed, budget, hb=6, wb=8):
    """A random case's stats, fine features, all A queries, and the dense reference's
    forward matches, mutual flags and pair scores."""
    coarse_A, coarse_B, fine_A, fine_B = _random_case(seed, ha=6, wa=8, hb=hb, wb=wb)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=1024)
    q = extract.select_queries(None, (24, 32), 4, "full")
    to_B, s_AB = reweight.dense_best_matches(corr, fine_A, fine_B, q, 4, True)
    back, s_BA = reweight.dense_best_matches(corr, fine_B, fine_A, to_B, 4, False)
    return stats, (fine_A, fine_B), q, to_B, (back == q).all(dim=1), s_AB, s_AB + s_BA


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
@pytest.mark.parametrize("seed", range(3))
def test_pair_bounds_bound_every_mutual_pair(budget, seed):
    stats, (fine_A, _), q, to_B, mutual, s_AB, total = _dense_pairs(seed, budget, hb=5, wb=7)
    bound = fast.pair_bounds(stats, q, to_B, s_AB, 4, fast.FineGrid(fine_A, 4))
    total = total[mutual]
    assert mutual.sum() > 10 and torch.all(total <= bound[mutual])
    # tight: the backward score is the forward cosine times a known map value
    assert float(((bound[mutual] - total) / total.abs()).median()) < 1e-4


def _pair_bound(stats, grid):
    def bound(queries, to_B, score_AB):
        return fast.pair_bounds(stats, queries, to_B, score_AB, 4, grid)

    return bound


@pytest.mark.parametrize("top", [1, 5, 100000])
def test_pruned_backward_pass_gives_the_same_matches(top):
    coarse_A, coarse_B, fine_A, fine_B = _random_case(5, ha=6, wa=8, hb=6, wb=8)
    stats = fast.coarse_stats(coarse_A, coarse_B, 0, tile_bytes=1024)
    grids = fast.FineGrid(fine_A, 4), fast.FineGrid(fine_B, 4)
    seen = []

    def best(queries, source_is_A):
        if not source_is_A:
            seen.append(queries.shape[0])
        s, t = grids if source_is_A else grids[::-1]
        return fast.fast_best_matches(stats, s, t, queries, 4, source_is_A)

    q = extract.select_queries(None, (24, 32), 4, "full")
    mutual = len(extract.mutual_matches(best, q, q.shape[0], 4)[1])
    whole = extract.mutual_matches(best, q, top, 4)
    seen.clear()
    pruned = extract.mutual_matches(best, q, top, 4, _pair_bound(stats, grids[0]))
    assert torch.equal(pruned[0], whole[0]) and torch.equal(pruned[1], whole[1])
    assert len(pruned[1]) == min(top, mutual) > 0
    if top < mutual:
        assert sum(seen) < q.shape[0]  # some pairs could not reach the top: never searched
        assert len(seen) > 1  # bands of top, 2 * top, ... pairs, then those above threshold
    else:
        assert sum(seen) == q.shape[0]


def test_equal_scores_keep_query_order():
    # 200 queries, all mutual, scores in 3 values: the order among equals is query order
    q = torch.stack([torch.arange(200), torch.zeros(200, dtype=torch.long)], 1)
    values = (torch.arange(200) % 3).float()

    def best(queries, source_is_A):
        return queries, values[queries[:, 0]]

    def bound(queries, to_B, score_AB):
        return score_AB + 2.0

    for backward in (None, bound):
        matches, scores = extract.mutual_matches(best, q, 150, 4, backward)
        x = (matches[:, 0] / 4 - 0.5).long()
        assert torch.equal(scores, 2 * values[x])
        assert scores.tolist() == sorted(scores.tolist(), reverse=True)
        for v in (0.0, 2.0, 4.0):
            xs = x[scores == v]
            assert torch.all(xs[1:] > xs[:-1])


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("chunks", [1, 3])
def test_step_two_never_drops_a_pair_that_reaches_the_threshold(monkeypatch, budget, seed, chunks):
    monkeypatch.setattr(fast, "GROUP_ROUNDS", 1)  # many queries left to step 2
    # chunks of 2 groups, whose reverse bounds read rows rebuilt for 1 or 3 chunks (tiled)
    monkeypatch.setattr(fast, "FULL_CHUNK_GROUPS", 2)
    monkeypatch.setattr(fast, "SHARED_ROW_CHUNKS", chunks)
    stats, (fine_A, fine_B), q, to_B, mutual, _, total = _dense_pairs(seed, budget)
    search = fast.StagedSearch(stats, fine_A, fine_B, q, 4)
    _, _, open_ = search.first()
    matches, _, dropped = search.finish(float(total[mutual].topk(3).values[-1]))
    assert 0 < dropped.sum() < open_.sum()  # some left out, not all
    assert torch.equal(matches[~dropped], to_B[~dropped])  # the others exact


def test_step_two_keeps_a_pair_whose_score_is_the_threshold(monkeypatch):
    # the same fine features in both images: a mutual pair's cosine is 1, so its score is
    # the sum of its two map values; a bound without the backward one would drop it
    monkeypatch.setattr(fast, "GROUP_ROUNDS", 0)  # every query goes to step 2
    coarse_A, _, fine_A, _ = _random_case(1, ha=6, wa=8, hb=6, wb=8)
    g = torch.Generator().manual_seed(9)
    coarse_B = l2_normalise(coarse_A + 0.3 * torch.randn(coarse_A.shape, generator=g))
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, 1 << 30)
    q = extract.select_queries(None, (24, 32), 4, "full")
    to_B, s_AB = reweight.dense_best_matches(corr, fine_A, fine_A, q, 4, True)
    back, s_BA = reweight.dense_best_matches(corr, fine_A, fine_A, to_B, 4, False)
    mutual = (back == q).all(dim=1)
    checked = mutual.nonzero().squeeze(1)[:20].tolist()
    assert len(checked) == 20
    for k in checked:
        search = fast.StagedSearch(stats, fine_A, fine_A, q, 4)
        search.first()
        matches, _, dropped = search.finish(float((s_AB + s_BA)[k]))
        assert not dropped[k] and torch.equal(matches[k], to_B[k])


@pytest.mark.parametrize("top", [3, 20, 100000])
def test_staged_forward_search_gives_the_same_matches(monkeypatch, top):
    monkeypatch.setattr(fast, "GROUP_ROUNDS", 1)
    monkeypatch.setattr(extract, "STAGED_SHARE", 0.0)  # always in two steps
    stats, grids, q, _, mutual, _, _ = _dense_pairs(3, 1 << 30)

    def best(queries, source_is_A):
        s, t = grids if source_is_A else grids[::-1]
        return fast.fast_best_matches(stats, s, t, queries, 4, source_is_A)

    counters = {}
    whole = extract.mutual_matches(best, q, top, 4)
    staged = extract.mutual_matches(
        best,
        q,
        top,
        4,
        _pair_bound(stats, grids[0]),
        lambda queries: fast.StagedSearch(stats, *grids, queries, 4, True, counters),
    )
    assert torch.equal(staged[0], whole[0]) and torch.equal(staged[1], whole[1])
    assert counters["full"] > 0
    # a threshold exists only with more mutual pairs than top
    assert (counters["dropped"] > 0) == (top < int(mutual.sum()))


def test_no_query_gives_empty_answers():
    coarse_A, coarse_B, fine_A, fine_B = _random_case(0)
    stats = fast.coarse_stats(coarse_A, coarse_B, 1 << 30)
    none = torch.zeros((0, 2), dtype=torch.long)
    matches, scores = fast.fast_best_matches(stats, fine_A, fine_B, none, 4, True)
    assert matches.shape == (0, 2) and scores.shape == (0,)
    search = fast.StagedSearch(stats, fine_A, fine_B, none, 4)
    assert search.first()[2].shape == (0,) and search.finish(1.0)[2].shape == (0,)
    assert fast.pair_bounds(stats, none, none, scores, 4, fine_A).shape == (0,)


# -- what "identical" means per precision and mode (docs/distributed.md) -------------------
class _Operand:
    """What ``unit_roundoff`` reads of a tensor: its dtype and whether it is on CUDA."""

    def __init__(self, dtype, is_cuda=False):
        self.dtype, self.is_cuda = dtype, is_cuda


@pytest.mark.parametrize(
    "operands,tf32,margin",
    [
        ([_Operand(torch.float32)], False, fast.BOUND_MARGIN),  # the CPU: unchanged
        ([_Operand(torch.float32), _Operand(torch.float64)], True, fast.BOUND_MARGIN),
        ([_Operand(torch.float16), _Operand(torch.float32)], False, 16 * 2.0**-11),
        ([_Operand(torch.bfloat16)], False, 16 * 2.0**-8),
        ([_Operand(torch.float32, is_cuda=True)], False, fast.BOUND_MARGIN),
        ([_Operand(torch.float32, is_cuda=True)], True, 16 * 2.0**-11),  # TF32 products
    ],
)
def test_bound_margin_follows_the_active_precision(operands, tf32, margin):
    matmul = torch.backends.cuda.matmul
    saved = matmul.allow_tf32
    matmul.allow_tf32 = tf32
    try:
        assert fast.bound_margin(*operands) == margin
    finally:
        matmul.allow_tf32 = saved


def _tf32(x: torch.Tensor) -> torch.Tensor:
    """x rounded to TF32's 10-bit mantissa (nearest, ties away), as tensor cores read it."""
    bits = x.contiguous().view(torch.int32)
    return ((bits + (1 << 12)) & ~((1 << 13) - 1)).view(torch.float32)


def test_tf32_margin_covers_the_cosines_of_emulated_tf32_products():
    # with TF32 products unit self-cosines exceed 1 by far more than the fp32 margin: the
    # margin taken from the active precision covers that (4x room)
    g = torch.Generator().manual_seed(1)
    features = l2_normalise(torch.randn(1, 256, 32, 32, generator=g))[0].flatten(1).t()
    rounded = _tf32(features)
    excess = float((rounded * rounded).sum(dim=1).max()) - 1.0
    assert excess > fast.BOUND_MARGIN  # the old margin fails
    assert excess < 16 * fast.TF32_UNIT / 4


@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_fp16_correlation_gives_the_dense_matches(budget):
    """fp16 coarse features (CPU fp16 products): the same matches as the dense reference at
    the same precision; the scores agree to fp16 rounding of the map (the reference sums
    the map in fp16, the fast path in fp32 from the same fp16 entries)."""
    for seed in range(6):
        g = torch.Generator().manual_seed(seed)
        unit = [
            l2_normalise(torch.randn(1, 64, h, w, generator=g))
            for h, w in ((6, 7), (5, 8), (24, 28), (20, 32))
        ]
        coarse_A, coarse_B, fine_A, fine_B = unit[0].half(), unit[1].half(), unit[2], unit[3]
        corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
        stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=4 * 8 * 2 * 64)
        h, w = fine_A.shape[-2:]
        q = torch.stack([torch.arange(w).repeat_interleave(h), torch.arange(h).repeat(w)], 1)
        m_dense, s_dense = reweight.dense_best_matches(corr, fine_A, fine_B, q, 4, True)
        m_fast, s_fast = fast.fast_best_matches(stats, fine_A, fine_B, q, 4, True)
        assert torch.equal(m_fast, m_dense)
        weights, cells = reweight.bilinear_corners(q, 4, 6, 7)
        raw = (corr.reshape(42, -1)[cells].float() * weights.unsqueeze(2)).sum(1)
        cond = raw.abs().sum(1) / raw.sum(1).abs().clamp(min=1e-30)
        tol = 8 * 2.0**-11 * s_dense.abs().float() * cond.clamp(min=1) + 1e-6
        assert torch.all((s_fast.float() - s_dense.float()).abs() <= tol)


@pytest.mark.slow
@pytest.mark.parametrize("checkpoint", ["demo", "xrcnet_random.pth.tar"])
def test_tiled_mode_gives_the_whole_modes_matches_bit_for_bit(official_dir, checkpoint):
    """Tiled: C2 entries are rebuilt from the features, by products of at least GEMM_ROWS
    rows (``fast.row_products``), hence with the whole tensor's bits: the same matches, in
    the same order, with the same scores, so no near-tie at the top-N cut can fall the other
    way (it did with the unpadded products: one pair of 2000 swapped at 640 px here)."""
    from xres.assets import demo_checkpoint

    path = demo_checkpoint() if checkpoint == "demo" else official_dir / checkpoint
    model = load_checkpoint(path).model
    a = read_image(official_dir / "coffee_1.png")
    b = read_image(official_dir / "coffee_2.png")
    whole = match_pair(model, a, b, 640, path="fast", memory_budget=1 << 34)
    tiled = match_pair(model, a, b, 640, path="fast", memory_budget=64 << 10)
    assert np.array_equal(tiled.matches_resized, whole.matches_resized)
    assert np.array_equal(tiled.scores, whole.scores)
    dense = match_pair(model, a, b, 640, path="dense")
    assert_same_matches(tiled, dense)
    assert len(dense.scores) > 1000


def _unit_rows(g, cells, c=256):
    return l2_normalise(torch.randn(1, c, *cells, generator=g))


@pytest.mark.parametrize("gemm_tiles", [1, 3, 4])
@pytest.mark.parametrize("strip", [16, 5])
def test_rebuilt_c2_entries_have_the_whole_tensors_bits(monkeypatch, strip, gemm_tiles):
    # every reader of a tiled C2 (blocks of corners, shared targets, whole rows, both ways,
    # the column tops) returns exactly the whole tensor's entries; tiles of 5 rows (fewer
    # than GEMM_ROWS) and strips of 5 cells take the padded products. The budget holds
    # three blocks of 1, 3 or 4 tiles: each GEMM makes that many (15 rows: padded; 20: the
    # product's own kernel), the last one fewer (414 rows = 27 x 15 + 9 = 20 x 20 + 14)
    monkeypatch.setattr(fast, "STRIP", strip)
    g = torch.Generator().manual_seed(3)
    coarse_A, coarse_B = _unit_rows(g, (18, 23)), _unit_rows(g, (17, 21))
    la, lb = 18 * 23, 17 * 21
    tile = 5 * 4 * lb * 4  # the same tiles both ways: the sums add the same partial sums
    whole = fast.coarse_stats(coarse_A, coarse_B, 1 << 30, tile_bytes=tile)
    budget = 0 if gemm_tiles == 1 else 3 * gemm_tiles * 5 * lb * 4
    tiled = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=tile)
    assert whole.mode is fast.CoarseMode.IN_PLACE and tiled.mode is fast.CoarseMode.TILED
    assert (tiled.tile_rows, tiled.gemm_rows) == (5, 5 * gemm_tiles)
    table = whole.full
    corners = torch.randint(0, la, (300, 4), generator=g)
    cells = torch.randint(0, lb, (300, 9), generator=g)
    block = fast.c2_block(tiled, corners, cells)
    assert_same_bits(block, table[corners.unsqueeze(2), cells.unsqueeze(1)])
    one = fast.c2_block(tiled, corners[:1], cells[:1, :1])
    assert_same_bits(one, table[corners[:1].unsqueeze(2), cells[:1, :1].unsqueeze(1)])
    assert_same_bits(fast.c2_rows(tiled, corners[0]), table[corners[0]])
    assert_same_bits(fast.c2_rows(tiled, cells[0], False), table.t()[cells[0]])
    # the rows of several chunks' corners, rebuilt in one product (``SharedRows``), read by
    # all of them or by one chunk's corners as blocks over shared targets (a few; most of
    # B's cells, in any order), and as entries per query (its own cells)
    # (with the CPU kernel and with torch's reads; seen from B, whole C2 is a transposed
    # view: the kernel reads it by blocks of columns, more than one here)
    most = torch.randperm(lb, generator=g)[: lb * 4 // 5]
    most_A = torch.randperm(la, generator=g)[: la * 4 // 5]
    from xres.model.fast.kernels import GATHER_COLUMNS

    assert most_A.numel() > GATHER_COLUMNS
    for kernels in (True, False):
        monkeypatch.setattr(fast, "CPU_KERNELS", kernels)
        for stats in (tiled, whole):
            rows = fast.SharedRows(stats, corners[:40])
            for shared in (cells[0], most):
                want = table[corners[:40]][:, :, shared]
                assert_same_bits(rows.block(corners[:40], shared), want)
            assert_same_bits(rows.block(corners[5:9], most), table[corners[5:9]][:, :, most])
            own = corners[:40, :1]
            assert_same_bits(rows.entries(own, cells[:40]), table[own, cells[:40]])
            back = fast.SharedRows(stats.transposed(), cells[:40, :4])
            want = table.t()[cells[:40, :4]][:, :, most_A]
            assert_same_bits(back.block(cells[:40, :4], most_A), want)
    missing = corners[40:][~torch.isin(corners[40:, 0], corners[:40]), :1]
    with pytest.raises(ValueError, match="not rebuilt"):  # a wrong row is never read
        fast.SharedRows(tiled, corners[:40]).entries(missing, cells[40 : 40 + len(missing)])
    back = fast.c2_block(tiled.transposed(), cells[:, :4], corners)
    assert_same_bits(back, table.t()[cells[:, :4].unsqueeze(2), corners.unsqueeze(1)])
    for r0, r1 in ((0, 5), (400, la)):  # a tile of 5 rows, and the last, short one
        assert_same_bits(fast.rows_block(tiled, r0, r1), table[r0:r1])
    for name in ("max2_row", "row_sum", "row_bound", "col_sum", "col_bound", "row_strip"):
        assert_same_bits(getattr(tiled, name), getattr(whole, name))
    for name in ("col_strip", "row_top", "col_top"):
        assert_same_bits(getattr(tiled, name), getattr(whole, name))


@pytest.mark.parametrize(
    "held, other_side, rebuilt",
    [
        ("none", False, 12),  # nothing in common: all 12 rows rebuilt
        ("some", False, 7),  # 5 of the 12 held: 7 rebuilt
        ("all", False, 0),  # every row held: none rebuilt
        ("some", True, 12),  # rows of the other search direction are never taken
    ],
)
def test_shared_rows_copy_the_rows_the_last_chunks_rebuilt(monkeypatch, held, other_side, rebuilt):
    # ``_full_search`` hands each new SharedRows the last one: the rows it holds are copied,
    # the others rebuilt, every entry with the whole tensor's bits either way
    from xres.model.fast import coarse as coarse_module

    g = torch.Generator().manual_seed(8)
    coarse_A, coarse_B = _unit_rows(g, (18, 23)), _unit_rows(g, (17, 21))
    tiled = fast.coarse_stats(coarse_A, coarse_B, 0, tile_bytes=5 * 4 * 17 * 21 * 4)
    table = fast.coarse_stats(coarse_A, coarse_B, 1 << 30).full
    assert tiled.full is None
    cells = torch.randperm(300, generator=g)[:12]  # cells of either image
    before = {"none": cells[:0], "some": cells[:5], "all": cells}
    old = torch.cat([before[held], torch.tensor([300, 301, 302])])  # and rows not asked again
    previous = fast.SharedRows(tiled.transposed() if other_side else tiled, old)
    asked = []
    real = coarse_module.c2_rows

    def counted(stats, which, source_is_A=True):
        asked.append(which.numel())
        return real(stats, which, source_is_A)

    monkeypatch.setattr(coarse_module, "c2_rows", counted)
    rows = fast.SharedRows(tiled, cells.view(3, 4), previous)
    assert sum(asked) == rebuilt
    every = torch.arange(table.shape[1])
    assert_same_bits(rows.block(cells.view(3, 4), every), table[cells.view(3, 4)])
    whole = fast.coarse_stats(coarse_A, coarse_B, 1 << 30)  # C2 kept: nothing rebuilt
    assert fast.SharedRows(whole, cells, rows).rows is None


@pytest.mark.parametrize("cells_per_query", [1, 4, 40])
def test_rebuilt_c2_blocks_are_the_same_in_chunks_of_any_size(monkeypatch, cells_per_query):
    # the rebuild goes a chunk of queries at a time (its padded operands within
    # CACHE_TILE_BYTES); the pair bounds ask for one or four cells of 100k+ queries, rebuilt
    # by strips of A instead (``c2_pairs``) where there are at least as many queries as
    # strips of A (26 here) and fewer cells than GEMM_ROWS: the same entries every way
    g = torch.Generator().manual_seed(5)
    coarse_A, coarse_B = _unit_rows(g, (18, 23)), _unit_rows(g, (17, 21))
    tiled = fast.coarse_stats(coarse_A, coarse_B, 0, tile_bytes=5 * 4 * 17 * 21 * 4)
    table = fast.coarse_stats(coarse_A, coarse_B, 1 << 30).full
    corners = torch.randint(0, 18 * 23, (700, 4), generator=g)
    cells = torch.randint(0, 17 * 21, (700, cells_per_query), generator=g)
    many = fast.c2_block(tiled, corners, cells)  # by strips of A, or one 4 MB chunk (40)
    few = fast.c2_block(tiled, corners[:20], cells[:20])  # per query: fewer than 26
    monkeypatch.setattr(fast, "CACHE_TILE_BYTES", 1)  # one query per chunk
    chunked = fast.c2_block(tiled, corners[:20], cells[:20])
    assert many.shape == (700, 4, cells_per_query)
    assert_same_bits(many, table[corners.unsqueeze(2), cells.unsqueeze(1)])
    assert_same_bits(few, many[:20])
    assert_same_bits(chunked, many[:20])
    # and the other way round (B as the source: the transposed view)
    back = fast.c2_pairs(tiled.transposed(), cells[:, :1], corners)
    assert_same_bits(back.view(700, 4), table.t()[cells[:, :1], corners])


def test_fewer_cells_than_gemm_rows_keep_c2_whole():
    # a product of fewer rows than GEMM_ROWS has no rebuilt twin of the same bits: such a C2
    # (a few kB) is kept whole even with no budget, with the reference's own product
    g = torch.Generator().manual_seed(4)
    coarse_A, coarse_B = _unit_rows(g, (3, 4)), _unit_rows(g, (9, 11))
    stats = fast.coarse_stats(coarse_A, coarse_B, 0)
    assert stats.mode is fast.CoarseMode.IN_PLACE
    c0 = correlation_4d(coarse_A, coarse_B).view(12, 99)
    assert torch.equal(stats.max0_row, c0.amax(dim=1))


# -- the package's structure: one copy of each C2 reader, knobs set on the package ----------
@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_transposed_statistics_read_the_columns_of_c2(budget):
    coarse_A, coarse_B, _, _ = _random_case(1)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    table = corr.reshape(5 * 6, 4 * 7)  # (A cells, B cells)
    stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=1024)
    seen_from_B = stats.transposed()
    corners = torch.tensor([[0, 1, 7, 8], [27, 27, 20, 3]])  # B cells
    cells = torch.tensor([[0, 29, 5], [11, 12, 13]])  # A cells
    expected = table.t()[corners.unsqueeze(2), cells.unsqueeze(1)]
    assert torch.allclose(fast.c2_block(seen_from_B, corners, cells), expected, rtol=1e-5)
    shared = fast.SharedRows(seen_from_B, corners).block(corners, cells[0])
    assert torch.allclose(shared, table.t()[corners.unsqueeze(2), cells[0]], rtol=1e-5)
    assert torch.allclose(fast.c2_rows(stats, corners[0], False), table.t()[corners[0]], rtol=1e-5)
    assert torch.equal(seen_from_B.row_sum, stats.col_sum)
    assert seen_from_B.transposed().shape == stats.shape


def test_a_knob_set_on_the_package_reaches_the_search(monkeypatch):
    monkeypatch.setattr(fast, "GROUP_ROUNDS", 0)
    assert fast.knobs.GROUP_ROUNDS == 0 and fast.GROUP_ROUNDS == 0
    coarse_A, coarse_B, fine_A, fine_B = _random_case(2)
    stats = fast.coarse_stats(coarse_A, coarse_B, 1 << 30)
    q = torch.tensor([[5, 6], [9, 2], [13, 10]])
    counts = fast.SearchCounts()
    fast.fast_best_matches(stats, fine_A, fine_B, q, 4, True, counts)
    assert (counts.group, counts.full) == (0, 3)  # no round of step 1: all go to step 2


@pytest.mark.parametrize("strip", [16, 3])
@pytest.mark.parametrize("budget", [1 << 30, 0], ids=["whole", "tiled"])
def test_top_cells_and_bounds_searched_in_the_best_strips(monkeypatch, strip, budget):
    # the top K of each row and column are searched only in its K+1 strips of largest max:
    # the (K+1)-th value must be the whole row's, and no cell left out may exceed it
    monkeypatch.setattr(fast, "STRIP", strip)
    coarse_A, coarse_B, _, _ = _random_case(5, ha=6, wa=7, hb=5, wb=8)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    table = corr.reshape(42, 40).abs()
    stats = fast.coarse_stats(coarse_A, coarse_B, budget, tile_bytes=1024, top_k=4)
    for top, bound, values in (
        (stats.row_top, stats.row_bound, table),
        (stats.col_top, stats.col_bound, table.t()),
    ):
        expected = values.topk(5, dim=1).values[:, 4]
        assert torch.allclose(bound, expected, rtol=1e-5)
        outside = values.clone()
        outside.scatter_(1, top, -1.0)
        assert torch.all(outside.amax(dim=1) <= bound * (1 + 1e-5))
        assert torch.all(values.gather(1, top) >= bound.unsqueeze(1) * (1 - 1e-5))
