"""The ResNet stem's max pooling (3 x 3, stride 2, padding 1) as one numba pass (CPU, float32).

Every value is torch's ``max_pool2d``'s, bit for bit: each window is scanned in torch's order
(its rows top-down, each row left to right) and a value replaces the kept one when it is
larger or NaN (torch's rule), so of equal values (+0 and -0) the same one is kept, and a
window with a NaN gives NaN. The scan is split as each row's three columns, then the rows in
order, which keeps the same value under that rule. No fast-math flags: NaN and signed zeros
must behave as in torch.

Imported lazily by ``xres.model.pooling``; compiled on first use, cached on disk.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _take(kept, value):
    """torch's max pooling rule: a later value replaces the kept one if larger, or if NaN."""
    return value if (value > kept) | (value != value) else kept


@njit(cache=True, parallel=True)
def max_pool_3x3_s2(x, out):
    """out[p, oy, ox] = max of x[p, 2oy-1 .. 2oy+1, 2ox-1 .. 2ox+1] (inside the map), for
    x (P, H, W) and out (P, (H + 1) // 2, (W + 1) // 2), float32, contiguous."""
    planes, h, w = x.shape
    out_h, out_w = out.shape[1], out.shape[2]
    start = np.float32(-np.inf)  # torch's start: a window of -inf gives -inf
    whole = (w - 2) // 2  # the last ox whose window holds three columns
    for p in prange(planes):
        for oy in range(out_h):
            kept = out[p, oy]
            kept[:] = start
            for iy in range(max(2 * oy - 1, 0), min(2 * oy + 2, h)):
                row = x[p, iy]
                first = _take(start, row[0])  # ox = 0: columns 0 and 1
                if w > 1:
                    first = _take(first, row[1])
                kept[0] = _take(kept[0], first)
                for ox in range(1, whole + 1):
                    lo = 2 * ox - 1
                    best = _take(_take(_take(start, row[lo]), row[lo + 1]), row[lo + 2])
                    kept[ox] = _take(kept[ox], best)
                for ox in range(max(1, whole + 1), out_w):  # the right edge: fewer columns
                    best = start
                    for ix in range(2 * ox - 1, min(2 * ox + 2, w)):
                        best = _take(best, row[ix])
                    kept[ox] = _take(kept[ox], best)
    return out
