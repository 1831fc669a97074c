"""Speed knobs of the fast path: each sets how work is split or ordered, never a result.

Any positive value gives the same matches and scores (``tests/test_fast.py`` runs the
search with extreme values: ``TOP_K = 1``, ``GROUP_ROUNDS = 0``, ``STRIP = 3``, ...); the
values below are what measured fastest on the benchmark's pairs (``bench_matcher.py``).
The margins that must exceed rounding are in ``bounds.py``, never here.

The algorithm reads every knob as ``knobs.NAME`` when it runs, so setting one on the package
(``monkeypatch.setattr(fast, "GROUP_ROUNDS", 0)``) takes effect (``fast/__init__.py``).
"""

from __future__ import annotations

# -- coarse stage (coarse.py) -------------------------------------------------------------
CPU_KERNELS = True  # on the CPU (float32), the passes fused by numba (``kernels.py``); else torch's
TOP_K = 32  # top cells kept per row / column of C2: step 1's candidate lists
STRIP = 16  # consecutive target cells (flat order) whose max |C2| is kept per row / column
DEFAULT_TILE_BYTES = 32 << 20  # rows per GEMM where C2 is not kept whole (and their temporaries)
TILED_GEMM_ROWS = 2048  # rows per GEMM where C2 is rebuilt, as the budget allows (480 rows
# took 1.16x the whole product's time per row at 3840 px, 2016 rows 1.06x; +336 MB of peak)
STRIP_SEARCH = True  # tiled, fused: C1's maxima from C0's strip maxima (``strip_search``),
# not from a pass that rebuilds C0 again (a GEMM of the whole correlation)
CACHE_TILE_BYTES = 4 << 20  # rows a coarse pass works on at once (they stay in cache); also
# the queries of one chunk of rebuilt C2 blocks (``c2_block``: its padded operands)

# -- fine stage, step 1: the group search (search.py) ---------------------------------------
QUERY_BATCH = 4096  # queries searched at once (whole source cells)
GROUP_CELLS = 3  # candidate cells a group scores per round
GROUP_ROUNDS = 8  # rounds before the open queries go to step 2 (full search)

# -- fine stage, step 2: the full search (search.py) ----------------------------------------
FULL_CHUNK_GROUPS = 8  # groups at a time (few: their cells' union stays small)
SHARED_ROW_CHUNKS = 8  # chunks whose corners' C2 rows one product rebuilds, where C2 is not
# kept (a product of few rows costs a read of all of B's features: 32 rows took 16 ms at
# 3840 px, 256 rows 80 ms); 44 MB of rows at 3840 px
TIGHTEN_SHARE = 1 / 8  # the cosine bound too when |weight| leaves more than this share
MEAN_PROJECTION_DIMS = 32  # principal directions of the cells' means that estimate and bound
# q . mean there and in the probe's order (0: the exact products, C multiply-adds each)
NEEDED_BLOCK = 64  # queries scored together over the union of their needed cells
PROBE_UNION = 512  # a union of more needed cells than this is first probed (flat maps)
PROBE_CELLS = 4  # cells per query in that probe
PROJECTION_DIMS = 32  # principal directions of the bound such a union is screened by (0: off)
CHEAP_PROBE_TRIALS = 4  # blocks of a target that probe by the cell-mean estimate first, and
CHEAP_PROBE_SHARE = 0.5  # the share of them that must leave a small union for the rest to
# keep that order (else stage f's screen comes first: broad maps of a trained model)
