"""The full search's per-cell tests of a chunk fused into one pass (CPU, float32, numba).

For a chunk of groups, stages c to e of ``search._full_search`` work on arrays of one value
per (query, cell): the map values, their bound, what each query still needs. In torch each
step is a kernel that reads and writes those arrays once more (the four terms of the map,
the division, the gather of each query's group, |value|, the margin of ``bounds._beats``,
the kept cells, the reverse bound, its maximum), about 15 passes over up to 100 queries x
40000 cells at 3840 px. Here stage c and the sum of stage d are one pass per query, and
stage e (its bound on |q . mean| included) one more.

What stays the same: every value, bit for bit. The map value is the same four float32
products summed in the same order and divided by the same float32 total (``_Groups.maps``);
the bound tests are ``bounds._beats``'s, ``value > bound * (1 + margin) + TINY`` with the
factor and TINY as float32, as torch computes a float32 tensor times a Python scalar. No
fastmath flag at all: not even ``nsz``, since the sign of a zero map value reaches a score.
The maximum of stage d is a float maximum over the same float32 sums (any order gives the
same maximum). ``tests/test_search_kernels.py`` compares both paths, ties at the margin
included; ``knobs.CPU_KERNELS = False`` runs the torch steps, as on a GPU.

One kernel here is not bit for bit: stage f's bound (``projection_bounds``), whose slack
covers its own rounding in any order; another bound value only changes which cells are
scored (``tests/test_fast.py`` holds both paths to the same bounds).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(parallel=True, cache=True)
def needs(
    rows, weights, total, group, slot, val, kept, reverse, factor, tiny, maps, bound, need, reach
):
    """Stage c, and the sum of stage d, for queries j (n,) of groups ``group[j]`` in slots
    ``slot[j]``: map value ``maps[j, c]`` from the group's corner rows ``rows`` (ng, 4, m)
    with the query's ``weights`` (ng, slots, 4) and ``total`` (ng, slots); ``bound`` its
    magnitude; ``need`` where the group keeps the cell (``kept`` (ng, m)) and the query's
    best ``val[j]`` does not beat the bound. With ``reverse`` (ng, m) (else (0, 0)):
    ``reach[j]``, the largest ``|map value| + reverse`` over the needed cells (-inf where
    none is needed)."""
    n, m = maps.shape
    with_reverse = reverse.shape[0] > 0
    for j in prange(n):
        g, s = group[j], slot[j]
        w0, w1, w2, w3 = weights[g, s, 0], weights[g, s, 1], weights[g, s, 2], weights[g, s, 3]
        t, v = total[g, s], val[j]
        best = np.float32(-np.inf)
        for c in range(m):
            x = rows[g, 0, c] * w0
            x = x + rows[g, 1, c] * w1
            x = x + rows[g, 2, c] * w2
            x = x + rows[g, 3, c] * w3
            x = x / t
            b = abs(x)
            maps[j, c], bound[j, c] = x, b
            needed = kept[g, c] and not v > b * factor + tiny
            need[j, c] = needed
            if needed and with_reverse:
                best = max(best, b + reverse[g, c])
        reach[j] = best


@njit(parallel=True, cache=True)
def tighten(
    estimate, query_residual, cell_residual, radius, maps, val, slack, need, factor, tiny, bound
):
    """Stage e: ``bound`` (n, m) becomes ``|min(magnitude + radius, 1) * map value|``, with
    ``magnitude = |estimate| + slack + query_residual x cell_residual`` the bound on
    |q . mean| (``bounds.MeanCosines``, in its order), and a needed cell whose bound the
    query's best ``val`` beats is no longer needed (``need`` in place)."""
    n, m = maps.shape
    for j in prange(n):
        v, residual = val[j], query_residual[j]
        for c in range(m):
            magnitude = abs(estimate[j, c]) + slack + residual * cell_residual[c]
            b = abs(min(magnitude + radius[c], np.float32(1.0)) * maps[j, c])
            bound[j, c] = b
            if need[j, c] and v > b * factor + tiny:
                need[j, c] = False


@njit(parallel=True, cache=True)
def probe_top(cosine, cosine_cols, maps, need, used, picks):
    """The first probe's cells: per query j, the positions p in ``used`` (u,) of its
    ``picks.shape[1]`` needed cells of largest estimate ``cosine[j, cosine_cols[p]] *
    maps[j, used[p]]`` (``picks`` (n, k), largest first, -1 where fewer are needed). Of
    equal estimates the first in ``used`` is kept (the probe's order only: the answers do
    not depend on it)."""
    n, k = picks.shape
    for j in prange(n):
        top = np.full(k, -np.inf, np.float32)
        for i in range(k):
            picks[j, i] = -1
        for p in range(used.shape[0]):
            c = used[p]
            if not need[j, c]:
                continue
            e = cosine[j, cosine_cols[p]] * maps[j, c]
            if e > top[k - 1]:  # insertion into the sorted list
                i = k - 1
                while i > 0 and top[i - 1] < e:
                    top[i], picks[j, i] = top[i - 1], picks[j, i - 1]
                    i -= 1
                top[i], picks[j, i] = e, p


COLUMN_BLOCK = 1024  # cells per task of ``prune_needs`` (its queries' rows of them: 4 KB each)


@njit(parallel=True, cache=True)
def prune_needs(need, bound, val, factor, tiny, union):
    """After a probe: a needed cell whose ``bound`` the query's new best ``val`` beats is no
    longer needed (``need`` (n, m) in place, ``bounds._beats``), and ``union`` (m,) whether
    any query still needs each cell."""
    n, m = need.shape
    for b in prange((m + COLUMN_BLOCK - 1) // COLUMN_BLOCK):
        c0, c1 = b * COLUMN_BLOCK, min(m, (b + 1) * COLUMN_BLOCK)
        for c in range(c0, c1):
            union[c] = False
        for j in range(n):
            v = val[j]
            for c in range(c0, c1):
                if need[j, c]:
                    if v > bound[j, c] * factor + tiny:
                        need[j, c] = False
                    else:
                        union[c] = True


# -- stage f's bound (``bounds.CellProjection.cell_bounds``) ----------------------------------
# Not bit for bit: a bound, whose every rounding its ``slack`` covers in any order of the
# k + 1 products (``CellProjection``'s error analysis bounds each dot product by the sum of
# the magnitudes of its terms, whatever their order, fused multiply-adds included). Another
# bound value changes which cells are scored, never the answers.
PROJECTED = {"nnan", "ninf", "nsz", "reassoc", "contract"}


@njit(parallel=True, cache=True, fastmath=PROJECTED)
def projection_bounds(reduced_q, reduced, cells, maps, slack, out):
    """``out[j, c]`` (n, m) >= 0: at least ``maps[j, c] * cos(q_j, f)`` over the fine
    features f of cell ``cells[c]``. ``reduced_q`` (n, k + 1): each query's ``[qk, |q - U
    qk|]``; ``reduced`` (L, r*r, k + 1): each cell's ``[fk, |f - U fk|]`` per position. The
    cosine is at most ``qk . fk + rq rf + slack`` and at least ``qk . fk - rq rf - slack``:
    the largest of the upper ones bounds a positive map value's products, the least of the
    lower ones a negative one's. One task per cell: its positions stay in cache for every
    query."""
    n, kk = reduced_q.shape
    k, r2 = kk - 1, reduced.shape[1]
    for c in prange(cells.shape[0]):
        panel = reduced[cells[c]]
        for j in range(n):
            q, w = reduced_q[j], maps[j, c]
            rq = q[k] if w >= 0 else -q[k]
            best = np.float32(-np.inf) if w >= 0 else np.float32(np.inf)
            for t in range(r2):
                f = panel[t]
                dot = np.float32(0.0)
                for d in range(k):
                    dot += q[d] * f[d]
                dot += rq * f[k]
                best = max(best, dot) if w >= 0 else min(best, dot)
            out[j, c] = max(w * (best + slack if w >= 0 else best - slack), np.float32(0.0))
