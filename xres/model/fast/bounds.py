"""Every bound and margin of the fast path, and why its answers are the dense search's.

Why this is exact
-----------------
The dense reference (``reweight.dense_best_matches``) gives each query q the argmax over every
target fine position p of ``map_q(cell of p) * cos(q, p)``, where ``map_q`` is the bilinear
mix of four rows of C2 divided by its sum. The fast path finds the same argmax without
scoring every position, from four facts:

1. **Cosines are at most 1.** Fine features are unit vectors, so no position of a target
   cell t scores more than ``|map_q(t)|``; with a cell's mean fine feature ``mean_t`` and the
   largest distance ``radius_t`` of its features from it, more tightly
   ``|map_q(t)| * min(1, |q . mean_t| + radius_t)`` (``cell_cosine_bounds``); where a
   flat map leaves many cells, per fine position from the features' projection on a few
   principal directions and the norm of what the projection leaves (``CellProjection``).
2. **Map values are bounded from the coarse statistics alone.** ``|map_q(t)| <=
   sum_k w_k |C2[corner_k, t]| / |total|``; every cell outside a row's ``TOP_K`` largest has
   ``|C2| <=`` the row's (K+1)-th largest, and every cell of a strip of ``STRIP`` cells is at
   most the strip's maximum. So whole strips, then cells, are pruned before any map value
   is computed, and a group of queries sharing its four corner rows prunes once for all.
3. **A cell is skipped only when a product already found beats its bound by a margin**
   (``_beats``: ``value > bound * (1 + margin) + TINY``). Every skipped cell's products are
   then strictly below the best: the argmax, and on equal products the lowest flat index
   (``search._best``, ``search._better``, as ``torch.max``), are the dense search's. A cell
   that only ties its bound, up to rounding, is scored. The margin exceeds the rounding of
   the bounds (``BOUND_MARGIN``, ``bound_margin``).
4. **Scored products have the reference's bits.** Map values are summed term by term in the
   reference's order and normalised by the same float64 sum (``_map_totals``); fine
   products are matrix products of at least ``GEMM_ROWS`` rows, which take the kernel of the
   reference's large products (``gemm.gemm_rows``). So are the rebuilt entries of C2
   where it is not kept whole (``coarse``): the tiled mode's scores are the whole mode's.

The mutual check's top-N pruning (``extract._pruned_backward``, ``search.StagedSearch``)
rests on one more bound: should (a, b) be mutual, its backward score is b's coarse map at
a's cell times the same cosine as its forward score, so ``pair_bounds`` bounds each pair's
final score once the forward pass is done, and ``_Relevance`` bounds it before the forward
search of an open query has ended. A pair whose bound is below the ``top``-th known score
cannot enter the top N, and is never searched further.

Safety margins (below): each must exceed the rounding it covers; raising one only costs
work, lowering one below that rounding could change a match. The speed knobs, which never
change a result, are in ``knobs.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xres.model.fast.coarse import CoarseStats, c2_block, fused_on_cpu
from xres.model.fast.gemm import GEMM_ROWS as GEMM_ROWS
from xres.model.masks import any_along
from xres.model.reweight import ROW_EPS, bilinear_corners

# -- safety margins ---------------------------------------------------------------------------
# Relative margin of every bound test in fp32. A float32 cosine of unit vectors exceeds 1 by
# rounding by up to about 1e-6 (measured; ``tests/test_fast.py`` checks that the machine
# running it stays 4x inside the margin), and a rebuilt C2 entry differs from a tile's by a
# few float32 roundoffs (6e-8 each): 1e-5 is 10x the larger.
BOUND_MARGIN = 1e-5
# The margin in units of the coarsest rounding of the operands (fp16 or TF32 products):
# C2 = C0 (C0 / max) (C0 / max) rounds about 5 times, and two computations of one entry
# (a tile's and a rebuilt one) may each round the other way: 2 x 5 rounded up to 16.
MARGIN_UNITS = 16
TF32_UNIT = 2.0**-11  # unit roundoff of TF32's 10-bit mantissa
# The absolute part of every margin: far below any non-zero map value or product the maths
# meets, it makes a test strict where a bound is exactly 0 (a zero product never settles a
# query against a zero bound, so such ties are resolved as the dense argmax), and it keeps
# divisions by a map value that is 0 finite.
TINY = 1e-30
# ``_Relevance``: its bound adds two map values (four float32 terms and a float64 sum each,
# relative rounding of order 1e-6) and is compared with scores summed along another path
# (forward + backward products); 1e-4 is 100x that rounding, and costs a few more queries.
RELEVANCE_MARGIN = 1e-4
# ``_map_value``: a map value is four products, three sums and a division, its total one
# rounding more (float64 -> float32): 9 roundoffs of the terms' magnitudes, rounded up to 16.
MAP_ROUNDING_UNITS = 16
# ``pair_bounds``: a final score bound multiplies a map value and a cosine and divides once:
# 2 roundoffs, doubled.
PRODUCT_ROUNDING_UNITS = 4
# A float dot product of two unit vectors of C channels errs by at most C roundoffs; the
# backward product sums in another order than the forward one: twice that.
COSINE_ROUNDING_PER_CHANNEL = 2
# ``cell_cosine_bounds``: |f - m|^2 expanded as |f|^2 - 2 f.m + |m|^2 loses ~1e-6 of the
# scale |f|^2 + |m|^2 to rounding (float32, C = 256); the radius adds 1e-5 of it, 10x that.
RADIUS_MARGIN = 1e-5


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


def _beats(value: torch.Tensor, bound: torch.Tensor, margin: float = BOUND_MARGIN) -> torch.Tensor:
    """value > bound with a relative margin (``bound_margin``): a product that only ties a
    bound (up to rounding) is not settled, so exact ties with unvisited cells are resolved
    like the dense argmax."""
    return value > (bound * (1 + margin)).add_(TINY)  # one temporary, the same roundings


def _reach(bound: torch.Tensor, margin: float) -> torch.Tensor:
    """``bound`` raised by the margin of ``_beats`` (in place): a cell is still needed while
    ``reach >= best``, i.e. while ``_beats(best, bound)`` is False."""
    return bound.mul_(1 + margin).add_(TINY)


def _kept(lowest: torch.Tensor, bounds: torch.Tensor, margin: float = BOUND_MARGIN) -> torch.Tensor:
    """Indices of the columns of bounds (ng, m) that some group's lowest best (ng, 1) does
    not beat."""
    return any_along(~_beats(lowest, bounds, margin), 0).nonzero().squeeze(1)


def cell_cosine_bounds(blocks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean fine feature of each cell (L, C) and the largest distance of the cell's fine
    features (blocks (L, r*r, C)) from it (L,): for a unit query q, ``|q . f| <= |q . mean|
    + radius`` (Cauchy-Schwarz), with ``RADIUS_MARGIN`` for the rounding of the distance."""
    mean = blocks.mean(dim=1)
    # |f - m|^2 = |f|^2 - 2 f.m + |m|^2, without a temporary of the cells' size
    f2 = torch.linalg.vector_norm(blocks, dim=2) ** 2
    m2 = torch.linalg.vector_norm(mean, dim=1, keepdim=True) ** 2
    fm = torch.bmm(blocks, mean.unsqueeze(2)).squeeze(2)
    d2 = (f2 - 2 * fm + m2).amax(dim=1)
    scale = f2.amax(dim=1) + m2.squeeze(1)
    radius = (d2.clamp(min=0) + RADIUS_MARGIN * scale).sqrt()
    return mean, radius


# ``CellProjection``: the rounding of its bound, in roundoffs of its products (see there), is
# at most C + 4 sqrt(k) C + 2 k^1.5 + 2 C + k + 3 of them; doubled for the second-order terms.
PROJECTION_SAFETY = 2.0
# Rows of the fine features whose Gram matrix gives the principal directions (a sample: any
# basis gives a valid bound, a better one only prunes more).
PROJECTION_SAMPLE_ROWS = 1 << 16


@dataclass
class MeanCosines:
    """``q . mean`` of queries (n,) at cells (m,), or an estimate of it, and a bound on its
    magnitude: ``|q . mean| <= |estimate| + slack + query_residual x cell_residual``
    (``CellProjection.dot_bounds``; zero residuals and slack for the exact products)."""

    estimate: torch.Tensor  # (n, m)
    query_residual: torch.Tensor  # (n,)
    cell_residual: torch.Tensor  # (m,)
    slack: float

    def magnitude(self) -> torch.Tensor:
        """The bound (n, m) on ``|q . mean|``, in the order ``search_kernels.tighten``
        computes it (the residuals' product rounded, then added)."""
        outer = self.query_residual.unsqueeze(1) * self.cell_residual
        return self.estimate.abs().add_(self.slack).add_(outer)


class CellProjection:
    """A bound on a query's cosines with every fine feature of a cell that costs ``k + 1``
    multiply-adds per feature instead of C: where the coarse map is flat, the cell-mean bound
    (``cell_cosine_bounds``) leaves a third of the cells and the exact products of the union
    of a block of queries are most of a match; this one leaves a few percent (measured with
    the demo model at 640 px: docs/performance.md).

    With ``U`` (C, k) the target's ``k`` principal directions (from a sample of its fine
    features; any ``U`` keeps the bound valid), ``P = U U^T`` and ``d = |U^T U - I|_F``, for
    any q and f::

        q . f = (U^T q) . (U^T f) + ((I - P) q) . ((I - P) f) + q^T (P^2 - P) f
             <= qk . fk + |q - U qk| |f - U fk| + d (1 + d)

    (Cauchy-Schwarz; ``|P^2 - P| <= |U|^2 d``). Each position keeps ``[fk, |f - U fk|]``
    (``reduced``); one product with ``[qk, |q - U qk|]`` gives the bound at every position of
    the cells, and ``[qk, -|q - U qk|]`` a lower one (for negative map values). ``slack``
    adds the rounding, for unit vectors (``PROJECTION_SAFETY``): the scored cosine's own
    (C roundoffs of its product), that of qk . fk (2 sqrt(k) C + k + 1), of the two residual
    norms (sqrt(k) C + k^1.5 + C + 1 each) and ``d (1 + d)``."""

    def __init__(self, blocks: torch.Tensor, dims: int, scored_unit: float):
        """blocks (L, r*r, C): the target's fine features cell by cell; dims: k;
        scored_unit: the roundoff of the fine products that are scored (``unit_roundoff``)."""
        channels = blocks.shape[-1]
        dtype = torch.promote_types(blocks.dtype, torch.float32)
        flat = blocks.reshape(-1, channels)
        sample = flat[:: max(1, flat.shape[0] // PROJECTION_SAMPLE_ROWS)].to(dtype)
        _, vectors = torch.linalg.eigh((sample.t() @ sample).double())
        self.basis = vectors[:, -dims:].flip(1).to(dtype).contiguous()  # (C, k)
        u = self.basis.double()
        eye = torch.eye(dims, dtype=torch.float64, device=u.device)
        d = float(torch.linalg.matrix_norm(u.t() @ u - eye))
        self.reduced = blocks.new_empty(blocks.shape[:-1] + (dims + 1,), dtype=dtype)
        out = self.reduced.view(-1, dims + 1)
        step = max(1, (4 << 20) // (channels * out.element_size()))  # 4 MB of rows at a time
        for start in range(0, flat.shape[0], step):
            out[start : start + step] = self._reduced(flat[start : start + step].to(dtype), 1.0)
        unit = unit_roundoff(self.basis)
        k, c = float(dims), float(channels)
        rounding = c * scored_unit + unit * (4 * k**0.5 * c + 2 * k**1.5 + 2 * c + k + 3)
        self.slack = PROJECTION_SAFETY * rounding + 2 * d * (1 + d)

    def _reduced(self, rows: torch.Tensor, sign: float) -> torch.Tensor:
        """[rows U, sign * |rows - rows U U^T|] (n, k + 1)."""
        projected = rows @ self.basis
        residual = torch.linalg.vector_norm(rows - projected @ self.basis.t(), dim=1)
        return torch.cat([projected, residual.mul_(sign).unsqueeze(1)], dim=1)

    def dot_bounds(self, queries: torch.Tensor, cells: torch.Tensor) -> MeanCosines:
        """For cells of one feature each (``FineGrid.mean_cosines``: the cells' means): the
        estimate ``qk . fk`` (n, m) of ``q . f`` at each of ``cells`` (m,), for queries
        (n, C), and what bounds ``|q . f|``: the estimate's magnitude plus
        ``|q - U qk| |f - U fk|`` and ``slack`` (the expansion above, for either sign; f of
        norm at most 1 rounds no more than a unit vector). k + 1 multiply-adds a cell."""
        k = self.basis.shape[1]
        q = self._reduced(queries.to(self.basis.dtype), 1.0)  # (n, k + 1)
        panel = self.reduced.index_select(0, cells).view(cells.shape[0], k + 1)
        estimate = q[:, :k] @ panel[:, :k].t()
        return MeanCosines(estimate, q[:, k].contiguous(), panel[:, k].contiguous(), self.slack)

    def cell_bounds(self, queries: torch.Tensor, cells: torch.Tensor, maps: torch.Tensor):
        """An upper bound (n, m), >= 0, on ``maps * cos(q, f)`` over the fine features f of
        each of ``cells`` (m,), for queries (n, C) with map values ``maps`` (n, m) there.
        On the CPU in float32 one pass (``search_kernels.projection_bounds``): no (n, m, r*r)
        products written and read again (177 MB for 64 queries over 43200 cells at 3840
        px), nor a second product where some map values are negative."""
        q = queries.to(self.basis.dtype)
        if fused_on_cpu(self.reduced) and maps.dtype == torch.float32 and maps.numel():
            from xres.model import jit
            from xres.model.fast import search_kernels

            out = maps.new_empty(maps.shape)
            search_kernels.projection_bounds(
                *(
                    jit.as_numpy(t.contiguous())
                    for t in (self._reduced(q, 1.0), self.reduced, cells, maps)
                ),
                np.float32(self.slack),
                jit.as_numpy(out),
            )
            return out
        panel = self.reduced.index_select(0, cells).view(-1, self.reduced.shape[-1]).t()
        shape = (q.shape[0], cells.shape[0], self.reduced.shape[1])
        upper = (self._reduced(q, 1.0) @ panel).view(shape).amax(dim=2).add_(self.slack)
        bound = maps * upper
        negative = maps < 0
        if any_along(negative):  # there the lowest cosine gives the largest product
            lower = (self._reduced(q, -1.0) @ panel).view(shape).amin(dim=2).sub_(self.slack)
            bound = torch.where(negative, maps * lower, bound)
        return bound.clamp_(min=0).to(maps.dtype)  # its rounding: inside ``_beats``'s margin


def _map_totals(weights: torch.Tensor, sums: torch.Tensor) -> torch.Tensor:
    """The normaliser of coarse maps (N,) from their bilinear weights and corner rows' sums
    (N, 4): summed in float64 (a map whose values nearly cancel gets an accurate sum), as
    every search and bound here computes it."""
    return ((weights.double() * sums).sum(dim=1) + ROW_EPS).float()


def _map_value(
    rows: torch.Tensor, weights: torch.Tensor, sums: torch.Tensor, entry_unit: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A coarse map's value from its four C2 entries (N, 4), bilinear weights (N, 4) and the
    corner rows' sums (N, 4) (as ``search._Groups.maps``), and a bound on its rounding error
    (``entry_unit``: the relative rounding of the entries themselves, e.g. fp16's)."""
    rows = rows.float()
    total = _map_totals(weights, sums)
    value = (rows * weights).sum(dim=1) / total
    unit = max(torch.finfo(torch.float32).eps, entry_unit)
    error = MAP_ROUNDING_UNITS * unit * (rows.abs() * weights).sum(dim=1) / total.abs() + TINY
    return value, error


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
    ``grid``: a ``FineGrid`` or fine features (1, C, H, W) (their channels and dtype set the
    cosine's rounding)."""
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
    if isinstance(grid, torch.Tensor):  # fine features (1, C, H, W)
        cells, channels = grid, grid.shape[1]
    else:  # a FineGrid: cells (L + 1, r*r, C)
        cells, channels = grid.cells, grid.cells.shape[-1]
    unit = max(
        torch.finfo(torch.promote_types(torch.float32, cells.dtype)).eps, 2 * unit_roundoff(cells)
    )
    cos_error = COSINE_ROUNDING_PER_CHANNEL * channels * unit
    product_rounding = 1 + PRODUCT_ROUNDING_UNITS * unit
    reliable = map_a.abs() > 2 * err_a
    cosine = torch.where(
        reliable, score_AB.abs() / (map_a.abs() - err_a).clamp(min=TINY), torch.ones_like(score_AB)
    )
    cosine = (cosine * product_rounding + cos_error).clamp(
        max=1 + bound_margin(stats.coarse_A, cells)
    )
    return score_AB + (map_b.abs() + err_b) * product_rounding * cosine


class _Relevance:
    """Which open queries of step 2 can still reach a final score of ``threshold``.

    Should query a's pair (a, b) be mutual, its backward score is b's coarse map at a's own
    cell times the same cosine (``pair_bounds``), and b lies in a target cell t that a still
    needs. For b in t that map value is at most ``beta_t * max_k |C2[cell a, t_k]|``, over the
    four cells t_k that b's bilinear corners can be (t, its right, lower and lower-right
    neighbours), ``beta_t`` = the largest ``sum_k w_k / |total|`` of t's fine positions. So
    the final score is at most ``max_t (|map_a(t)| + that)`` over a's needed cells.

    ``side``: a ``search._Side`` (its ``stats`` seen from the search's source)."""

    def __init__(self, side, threshold: float):
        self.threshold = threshold
        stats, t, r = side.stats, side.target, side.ratio
        self.ratio = r
        ys, xs = torch.meshgrid(
            torch.arange(t.h * r, device=t.device),
            torch.arange(t.w * r, device=t.device),
            indexing="ij",
        )
        fine = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)
        weights, corners = bilinear_corners(fine, r, t.h, t.w)
        total = _map_totals(weights, stats.col_sum.to(t.device)[corners])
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

    def reverse(self, shared, own: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(ng, m): the bound on b's map at each group's own cell ``own`` (ng,), for b in
        each of ``cells`` (m,); ``shared``: C2's rows there (``coarse.SharedRows``)."""
        m = cells.shape[0]
        values = shared.block(own.unsqueeze(1), self.corners[cells].reshape(-1)).float()
        return values.abs().view(-1, m, 4).amax(dim=2).mul_(self.beta[cells])

    def reachable(self, side, shared, needed, need, val, idx, own) -> torch.Tensor:
        """(n,) queries that may reach the threshold: the largest ``|map| + reverse`` over
        their needed cells (``needed`` (n,), -inf where none is needed; ``need`` (n, m)),
        or their best so far (val, flat index idx) plus its cell's reverse bound (own (n,):
        their own source cells, whose C2 rows ``shared`` holds), reaches it (with
        ``RELEVANCE_MARGIN``). A query that needs no cell is answered: it is kept."""
        t = side.target
        best_cell = ((idx // t.wf // self.ratio) * t.w + (idx % t.wf) // self.ratio).clamp(
            max=t.no_cell - 1
        )  # (a query with no best yet has val -inf)
        at_best = shared.entries(own.unsqueeze(1), self.corners[best_cell]).float()
        at_best = at_best.abs().amax(dim=1)
        bound = torch.maximum(needed, val + at_best * self.beta[best_cell])
        margin = max(RELEVANCE_MARGIN, side.margin)
        return (bound + bound.abs() * margin + TINY >= self.threshold) | ~any_along(need, 1)
