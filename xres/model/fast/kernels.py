"""The coarse stage's passes fused into one read of each block of C (CPU, float32, numba).

``coarse.coarse_stats`` makes three passes over the 4D correlation, C0, C1 and C2 in turn. In
torch each statistic of a pass is one or two more kernels over the block (the two ratios of
the mutual filter, the row maxima, the column maxima, a float64 copy, its sums, |C2|, the
strip maxima, the top-K), so a pass reads C several times; here each block of rows is read
once per pass, and every statistic of the pass is made from each row while it is in cache.

What stays the same: every float32 value the torch passes compute, bit for bit. The mutual
filter runs the same operations in the same order (``coarse.mm_block``); the numba flags
``nnan``, ``ninf`` and ``nsz`` only let the compiler assume finite values, which no finite
result depends on (the features are checked finite before any match), and ``reassoc`` is set
only on the float64 sums, whose order is not the torch path's anyway (see below). No
``contract`` (FMA) or reciprocal. The maxima are integer maxima over the floats' bits (the
row reductions below: why), the same values; of a +0 and a -0 at the top, +0 is the max.

What differs: the float64 row and column sums of C2 add the same float32 values in another
order (vector lanes, as wide as the CPU's: another CPU may round their last bits otherwise),
so they agree with the torch path's to float64 rounding (2.8e-14 apart at most at 960 px),
not always bit for bit; both modes here (whole or tiled) add in the same
order, so the tiled mode's sums stay the whole mode's bit for bit: a row is always summed
whole, and the column sums add each strip of ``STRIP`` rows of A in row order, then the
strips in order, whatever the blocks (a strip cut by two blocks carries its partial sum).
Which of several equal |C2| values a top-K keeps is the lowest cell (torch's ``topk`` may
keep another); every bound built on it holds either way.

One reader of C2 lives here too, for the fine stage: ``gather_rows`` copies rows of C2 (or
of its rebuilt rows) at given cells straight into place (``coarse.SharedRows.block``).

Numba compiles these on first use (cached on disk next to this file, or in numba's user cache
where that is read-only); ``knobs.CPU_KERNELS = False`` runs the torch passes instead, as on
a GPU (the tests compare the two).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

EXACT = {"nnan", "ninf", "nsz"}  # assume finite values: changes no finite result
REDUCE = EXACT | {"reassoc"}  # vectorised float64 sums
LOWEST = np.float32(-3.0e38)  # below any entry of C (|C| <= 1): a finite start for maxima
COLUMNS = 2048  # columns per segment of the summaries (fixed: the row sums add per segment)
COLUMN_TASK = 64  # B cells per task of ``column_tops``


# -- row reductions (vectorised) ---------------------------------------------------------
# LLVM as numba drives it vectorises no float max, neither a reduction (it would need a
# function attribute numba does not set) nor an elementwise max stored back in place (it
# becomes a masked store, ``vmaskmovps``, slow on AMD CPUs): 7 to 11 GB/s from cache. So the
# maxima here are integer ones over the floats' bits, which it vectorises (15 to 24 GB/s):
# ``_key`` maps float32 bits to int32 in the floats' order, and |v|'s bits (the sign bit
# cleared) are already in that order. The one difference from a float comparison: -0 ranks
# below +0, where a float max keeps whichever zero it met first (an order no vectorised max
# keeps either); every value is the same.
SIGN_OFF = np.int32(0x7FFFFFFF)
WIDE_STRIP = 16  # the strip (``knobs.STRIP``) whose maxima are compiled for its width


@njit(cache=True, inline="always")
def _key(bits):
    """int32 key of float32 bits (not NaN), ordered as the floats: negative floats have the
    magnitude bits flipped. Its own inverse."""
    return bits ^ ((bits >> 31) & SIGN_OFF)


@njit(cache=True, inline="always")
def _float_of(bits):
    """The float32 whose bits are the int32 ``bits``."""
    return np.int32(bits).view(np.float32)


def _key_of(value: float) -> np.int32:
    """``_key`` of a float32 value, in Python (the start of the row maxima)."""
    bits = np.array([value], np.float32).view(np.int32)[0]
    return np.int32(bits ^ ((bits >> 31) & SIGN_OFF))


LOWEST_KEY = _key_of(LOWEST)


@njit(cache=True)
def _row_max(row):
    """max(LOWEST, the row's values)."""
    bits = row.view(np.int32)
    best = LOWEST_KEY
    for j in range(bits.shape[0]):
        best = max(best, _key(bits[j]))
    return _float_of(_key(best))


@njit(cache=True, fastmath=REDUCE)
def _row_sum(row):
    total = 0.0
    for j in range(row.shape[0]):
        total += np.float64(row[j])
    return total


@njit(cache=True)
def _strip_abs_max(values, strip, out):
    """out[t] = max(+0, the |v| of values[t * strip : (t + 1) * strip]), on the bits: |v|'s
    bits are v's with the sign bit cleared, and in the order of the |v| as int32."""
    bits, out_bits = values.view(np.int32), out.view(np.int32)
    m = bits.shape[0]
    whole = m // strip if strip == WIDE_STRIP else 0
    for t in range(whole):  # a constant trip count: unrolled into vector maxima
        best = np.int32(0)
        for k in range(WIDE_STRIP):
            best = max(best, bits[t * WIDE_STRIP + k] & SIGN_OFF)
        out_bits[t] = best
    for t in range(whole, out_bits.shape[0]):
        best = np.int32(0)
        for j in range(t * strip, min(m, (t + 1) * strip)):
            best = max(best, bits[j] & SIGN_OFF)
        out_bits[t] = best


@njit(cache=True, fastmath=EXACT)
def _column_max(row, src, dst):
    """dst = max(src, row) elementwise (three distinct arrays: stored whole, not masked)."""
    for j in range(row.shape[0]):
        v = row[j]
        p = src[j]
        dst[j] = v if v > p else p


@njit(cache=True, fastmath=EXACT)
def _insert(vals, idx, size, value, cell):
    """Put (value, cell) into the top list vals/idx of ``size`` entries (at most
    ``vals.shape[0]``), ordered by decreasing value and, among equal values, increasing cell;
    returns the new size. A value that ranks below a full list's last is left out."""
    count = vals.shape[0]
    if size == count and (
        value < vals[count - 1] or (value == vals[count - 1] and cell > idx[count - 1])
    ):
        return size
    p = size if size < count else count - 1
    while p > 0 and (vals[p - 1] < value or (vals[p - 1] == value and idx[p - 1] > cell)):
        vals[p] = vals[p - 1]
        idx[p] = idx[p - 1]
        p -= 1
    vals[p] = value
    idx[p] = cell
    return min(size + 1, count)


@njit(cache=True, fastmath=EXACT)
def _row_top(segment, first, strips, strip, vals, idx, size):
    """Add the cells ``first`` .. of a segment of a row (``first`` a multiple of ``strip``)
    to its top list of ``size`` entries (the largest |values|, ``_insert``'s order), scanning
    only the strips whose max (``strips``, the segment's) could enter: a strip whose max is
    below the list's last value has nothing that enters. Returns the new size."""
    count, m = vals.shape[0], segment.shape[0]
    for t in range(strips.shape[0]):
        if size == count and strips[t] < vals[count - 1]:
            continue
        for j in range(t * strip, min(m, (t + 1) * strip)):
            a = abs(segment[j])
            if size < count or a >= vals[count - 1]:
                size = _insert(vals, idx, size, a, first + j)
    return size


@njit(parallel=True, cache=True, fastmath=EXACT)
def column_tops(full, col_strip, strip, chunk, top_v, top_i):
    """Per B cell b (a column of full (la, lb)): the ``top_v.shape[1]`` largest |C2| of the
    column and their A cells (``_insert``'s order), read only in its strips of A of largest
    max (``col_strip`` (lb, strips of A)), best first, until a strip's max is below the
    smallest kept value. B cells ``chunk`` at a time, in order: neighbouring columns tend to
    choose the same strips, whose cache lines they then share."""
    la, lb = full.shape
    count, strips = top_v.shape[1], col_strip.shape[1]
    for c0 in prange((lb + chunk - 1) // chunk):
        best_v = np.empty(min(count, strips), np.float32)
        best_s = np.empty(min(count, strips), np.int64)
        for b in range(c0 * chunk, min(lb, (c0 + 1) * chunk)):
            chosen = 0
            for t in range(strips):
                chosen = _insert(best_v, best_s, chosen, col_strip[b, t], t)
            vals, idx = top_v[b], top_i[b]
            size = 0
            for r in range(chosen):
                if size == count and best_v[r] < vals[count - 1]:
                    break
                s = best_s[r]
                for a in range(s * strip, min(la, (s + 1) * strip)):
                    size = _insert(vals, idx, size, abs(full[a, b]), a)


@njit(cache=True)
def _abs_column_max(row, col_max):
    """col_max = max(col_max, |row|) elementwise, on the bits (``_strip_abs_max``): an
    integer max in place is stored whole, a float one would be a masked store."""
    bits, out = row.view(np.int32), col_max.view(np.int32)
    for j in range(bits.shape[0]):
        out[j] = max(out[j], bits[j] & SIGN_OFF)


# -- the passes -----------------------------------------------------------------------------
@njit(cache=True, fastmath=EXACT, inline="always")
def _filter_row(row, row_eps, col_eps):
    """``mm_block`` of one row, in place: c * ((c / row_eps) * (c / col_eps))."""
    for j in range(row.shape[0]):
        v = row[j]
        row[j] = v * ((v / row_eps) * (v / col_eps[j]))


@njit(parallel=True, cache=True, fastmath=EXACT)
def filter_rows(c, row_eps, col_eps):
    """The mutual filter of every row of c (n, m), in place."""
    for i in prange(c.shape[0]):
        _filter_row(c[i], row_eps[i], col_eps)


@njit(parallel=True, cache=True, fastmath=EXACT)
def maxima(c, filtered, row_eps, col_eps, row_max, col_part):
    """Row maxima of c (n, m) into row_max (n,) and column maxima per band of rows into
    col_part (bands, m) (the caller takes their max); with ``filtered``, each row is first
    filtered in place (``_filter_row``), so the maxima are the next level's."""
    n, m = c.shape
    bands = col_part.shape[0]
    for t in prange(bands):
        # the column maxima go back and forth between the band's row of col_part and a
        # spare one (``_column_max``: a max stored in place would be a masked store)
        part, spare = col_part[t], np.empty(m, np.float32)
        for j in range(m):
            part[j] = LOWEST
        rows = 0
        for i in range(t * n // bands, (t + 1) * n // bands):
            row = c[i]
            if filtered:
                _filter_row(row, row_eps[i], col_eps)
            if rows % 2 == 0:
                _column_max(row, part, spare)
            else:
                _column_max(row, spare, part)
            rows += 1
            row_max[i] = _row_max(row)
        if rows % 2 == 1:
            part[:] = spare


@njit(parallel=True, cache=True, fastmath=EXACT)
def summaries(
    c,
    r0,
    filtered,
    carried,
    row_eps,
    col_eps,
    strip,
    row_max,
    row_sum,
    row_strip,
    top_v,
    top_i,
    col_strip,
    col_part,
):
    """Every summary of C2 from rows r0 .. r0 + n of it (c (n, m), filtered in place first
    where ``filtered``), by strips of ``strip`` rows of A, one strip per task: per row its
    max, float64 sum, strip maxima of |C2| (row_strip (n, ceil(m / strip))) and top values
    and cells (top_v, top_i (n, count)); per strip of A its column maxima of |C2| (col_strip)
    and float64 column sums (col_part, added to by row; row q of each is the q-th strip met,
    cleared here but for the first one's partial sum where ``carried``: a block before began
    that strip)."""
    n, m = c.shape
    first = r0 // strip
    step = max(1, COLUMNS // strip) * strip  # whole strips of B cells per segment
    for q in prange((r0 + n - 1) // strip - first + 1):
        s0 = max(r0, (first + q) * strip) - r0
        s1 = min(r0 + n, (first + q + 1) * strip) - r0
        col_max, col_sum = col_strip[q], col_part[q]
        col_max[:] = 0.0
        if q > 0 or not carried:
            col_sum[:] = 0.0
        sizes = np.zeros(s1 - s0, np.int64)
        for i in range(s0, s1):
            row_max[i] = LOWEST
            row_sum[i] = 0.0
        # a segment of columns at a time for all the strip's rows: the segment and its
        # column statistics stay in cache (whole rows of 43k cells and their column sums
        # and maxima would not fit a core's L2)
        for j0 in range(0, m, step):
            j1 = min(m, j0 + step)
            seg_max, seg_sum = col_max[j0:j1], col_sum[j0:j1]
            for i in range(s0, s1):
                row = c[i, j0:j1]
                if filtered:
                    _filter_row(row, row_eps[i], col_eps[j0:j1])
                _abs_column_max(row, seg_max)
                for j in range(j1 - j0):
                    seg_sum[j] += np.float64(row[j])
                row_max[i] = max(row_max[i], _row_max(row))
                row_sum[i] += _row_sum(row)
                strips = row_strip[i, j0 // strip : (j1 + strip - 1) // strip]
                _strip_abs_max(row, strip, strips)
                sizes[i - s0] = _row_top(row, j0, strips, strip, top_v[i], top_i[i], sizes[i - s0])


@njit(parallel=True, cache=True)
def strips_to_columns(col_strip, first, part, carried):
    """col_strip[b, first + q] = part[q, b] for a block's strips of A (part (strips, lb),
    col_strip (lb, strips of A)): the layout the search reads, written as each block ends
    (no copy of the whole). Where ``carried`` the block's first strip began in the block
    before, and the two halves' maxima are merged (both >= 0: |C2|). In tasks of
    ``COLUMN_TASK`` B cells, each writing whole runs of its rows while they are in cache."""
    strips, lb = part.shape
    for task in prange((lb + COLUMN_TASK - 1) // COLUMN_TASK):
        b0 = task * COLUMN_TASK
        b1 = min(lb, b0 + COLUMN_TASK)
        for q in range(strips):
            t = first + q
            if q == 0 and carried:
                for b in range(b0, b1):
                    col_strip[b, t] = max(col_strip[b, t], part[q, b])
            else:
                for b in range(b0, b1):
                    col_strip[b, t] = part[q, b]


@njit(cache=True)
def add_rows(total, parts, count):
    """total += parts[0] + ... in order (float64, one row at a time: a fixed order)."""
    for q in range(count):
        for j in range(total.shape[0]):
            total[j] += parts[q, j]


# -- C1's maxima without a pass over C1 (the tiled mode: ``strip_search``) ---------------------
@njit(parallel=True, cache=True, fastmath=EXACT)
def maxima_strips(c, r0, strip, row_max, row_strip, col_part, col_strip):
    """``maxima`` of rows r0 .. r0 + n of C0 (c (n, m)), by strips of ``strip`` rows of A,
    one strip per task, and the strip maxima of |C0| the strip search bounds C1 by: per row
    its max (row_max (n,)) and the max |C0| of each strip of B cells (row_strip
    (n, ceil(m / strip))); per strip of A met (row q: the q-th, the first one possibly begun
    in the block before) its column maxima (col_part) and column maxima of |C0| (col_strip)."""
    n, m = c.shape
    first = r0 // strip
    for q in prange((r0 + n - 1) // strip - first + 1):
        s0 = max(r0, (first + q) * strip) - r0
        s1 = min(r0 + n, (first + q + 1) * strip) - r0
        part, spare = col_part[q], np.empty(m, np.float32)
        col_abs = col_strip[q]
        for j in range(m):
            part[j] = LOWEST
            col_abs[j] = 0.0
        rows = 0
        for i in range(s0, s1):
            row = c[i]
            if rows % 2 == 0:
                _column_max(row, part, spare)
            else:
                _column_max(row, spare, part)
            rows += 1
            _abs_column_max(row, col_abs)
            row_max[i] = _row_max(row)
            _strip_abs_max(row, strip, row_strip[i])
        if rows % 2 == 1:
            part[:] = spare


APPROX = EXACT | {"reassoc", "contract"}  # the candidates' scores: any order, bounded error


@njit(cache=True, fastmath=APPROX, inline="always")
def _dot(a, b):
    total = np.float32(0.0)
    for k in range(a.shape[0]):
        total += a[k] * b[k]
    return np.float64(total)


@njit(cache=True, fastmath=APPROX, inline="always")
def _approx_c1(a, dst, j, r64, dst_max, eps64):
    c = _dot(a, dst[j])
    return c * ((c / r64) * (c / (np.float64(dst_max[j]) + eps64)))


@njit(cache=True, fastmath=APPROX, inline="always")
def _score_strip(a, dst, s, strip, r64, dst_max, eps64, tol, cap, q, state):
    """Row q (features a) scores the dst cells of strip s: its running maximum ``top[q]``,
    and the cells within ``tol`` of it kept (up to ``cap``; ``full[q]`` where more would
    be). ``state``: (top, kept_j, kept_v, kept, full), one entry per row of the tile."""
    top, kept_j, kept_v, kept, full = state
    for j in range(s * strip, min(dst.shape[0], (s + 1) * strip)):
        v1 = _approx_c1(a, dst, j, r64, dst_max, eps64)
        top[q] = max(top[q], v1)
        if v1 < top[q] - tol:
            continue
        if kept[q] == cap:  # drop what the higher maximum now rules out
            k2 = 0
            for p in range(kept[q]):
                if kept_v[q, p] >= top[q] - tol:
                    kept_j[q, k2], kept_v[q, k2] = kept_j[q, p], kept_v[q, p]
                    k2 += 1
            kept[q] = k2
            if k2 == cap:
                full[q] = True
                kept[q] = 0
        kept_j[q, kept[q]], kept_v[q, kept[q]] = j, v1
        kept[q] += 1


@njit(parallel=True, cache=True, fastmath=APPROX)
def strip_candidates(
    src, dst, src_max, dst_max, strips, strip, eps, tol, cap, tile, out_idx, out_n
):
    """The cells of dst that may hold each src cell's C1 maximum, ``C1 = mm_block(C0)`` with
    the C0 maxima src_max (over dst) and dst_max (over src).

    ``strips`` (n_src, ceil(n_dst / strip)): the max |C0| over each strip of ``strip``
    consecutive dst cells. Every C1 entry of a strip is at most ``S * ((S / (r + eps)) *
    (S / (m + eps)))`` (S that max, r the row's C0 max, m the least dst_max over the strip;
    with margin for this kernel's rounding). A row scores the strip of largest bound, then
    the strips whose bound reaches its running maximum less ``tol[i]``, by float32 dot
    products in any order, and keeps the cells scored within ``tol[i]`` of its maximum: the
    caller's ``tol`` covers how far these scores and the reference's products can be apart,
    so the true maximum is among them (a strip left out scores below the final maximum less
    ``tol[i]`` in every cell, so the cells kept do not depend on the order the strips go in).
    Up to ``cap`` cells into out_idx[i]; out_n[i] their count (more than ``cap``: the caller
    rebuilds the whole row). A row whose C0 max is not positive has no bound:
    out_n[i] = cap + 1.

    Rows go ``tile`` at a time, strip by strip: neighbouring cells need mostly the same
    strips, so a strip's dst features are read from memory once for the tile's rows that
    need it (both sides at 3840 px: 3.7 s in tiles of 8 rows, 4.9 s a row at a time, each
    row scoring the same strips in the same order either way)."""
    n_src, n_dst, n_strips = src.shape[0], dst.shape[0], strips.shape[1]
    eps64 = np.float64(eps)
    least = np.empty(n_strips, np.float32)
    for s in range(n_strips):
        low = np.float32(3.0e38)
        for j in range(s * strip, min(n_dst, (s + 1) * strip)):
            low = min(low, dst_max[j])
        least[s] = low + eps
    margin = np.float32(1.0 + 1e-5)
    for task in prange((n_src + tile - 1) // tile):
        i0 = task * tile
        t = min(n_src, i0 + tile) - i0
        bound = np.empty((t, n_strips), np.float32)
        top = np.empty(t, np.float64)
        r64 = np.empty(t, np.float64)
        first = np.zeros(t, np.int64)
        live = np.zeros(t, np.bool_)
        kept_j = np.empty((t, cap), np.int64)
        kept_v = np.empty((t, cap), np.float64)
        kept = np.zeros(t, np.int64)
        full = np.zeros(t, np.bool_)
        state = (top, kept_j, kept_v, kept, full)
        for q in range(t):
            i = i0 + q
            r = src_max[i] + eps
            if not r > 0:
                out_n[i] = cap + 1
                continue
            live[q] = True
            r64[q] = np.float64(src_max[i]) + eps64
            best = np.float32(-1.0)
            for s in range(n_strips):
                if least[s] > 0:
                    v = strips[i, s]
                    bound[q, s] = v * ((v / r) * (v / least[s])) * margin
                else:  # a column max not positive: no bound
                    bound[q, s] = np.float32(3.0e38)
                if bound[q, s] > best:
                    best, first[q] = bound[q, s], s
            top[q] = -3.0e38
            _score_strip(
                src[i], dst, first[q], strip, r64[q], dst_max, eps64, tol[i], cap, q, state
            )
        for s in range(n_strips):
            for q in range(t):
                i = i0 + q
                if live[q] and s != first[q] and not bound[q, s] < top[q] - tol[i]:
                    _score_strip(
                        src[i], dst, s, strip, r64[q], dst_max, eps64, tol[i], cap, q, state
                    )
        for q in range(t):
            i = i0 + q
            if not live[q]:
                continue
            count = 0
            for p in range(kept[q]):
                if kept_v[q, p] >= top[q] - tol[i]:
                    out_idx[i, count] = kept_j[q, p]
                    count += 1
            out_n[i] = cap + 1 if full[q] else count


# -- entries of C2 read back (the fine stage's corner rows) -------------------------------
GATHER_COLUMNS = 256  # B cells per task where C2's rows are strided (a transposed view)


@njit(parallel=True, cache=True)
def gather_rows(storage, row_stride, col_stride, rows, cols, out):
    """``out[r, c] = C[rows[r], cols[c]]`` from C's flat ``storage`` and strides, with no
    index tensor. Along the rows' own layout a row at a time; across a transposed view's
    rows a block of ``GATHER_COLUMNS`` columns at a time, so that neighbouring rows read the
    cache lines the first one brought in. Copies: the same bits."""
    n, m = out.shape
    if col_stride == 1:
        for r in prange(n):
            base = rows[r] * row_stride
            for c in range(m):
                out[r, c] = storage[base + cols[c]]
        return
    for b in prange((m + GATHER_COLUMNS - 1) // GATHER_COLUMNS):
        c0, c1 = b * GATHER_COLUMNS, min(m, (b + 1) * GATHER_COLUMNS)
        for r in range(n):
            base = rows[r] * row_stride
            for c in range(c0, c1):
                out[r, c] = storage[base + cols[c] * col_stride]
