"""The memory-frugal, pruned path: the same matches and scores as the dense reference.

Read in the order the algorithm runs:

- ``coarse``: statistics of ``C2 = MM(MM(C0))`` (maxima per pass, row and column sums, top-K
  cells, strip maxima), computed tile by tile or on the whole tensor, and any entry of C2
  rebuilt on demand;
- ``grid``: each image's fine features laid out cell by cell (``FineGrid``);
- ``search``: the staged search of each query's argmax (step 1, the group search; step 2,
  the full search and its six pruning stages);
- ``bounds``: every bound and margin, and why the answers are exact (its docstring);
- ``knobs``: the speed knobs, which never change a result.

Every name other modules and tests use is re-exported here (the three private ones for the
tests of step 1) (``fast.coarse_stats``,
``fast.FineGrid``, ...). The speed knobs can be set on this package
(``monkeypatch.setattr(fast, "GROUP_ROUNDS", 0)``): the value is forwarded to ``knobs``,
which the algorithm reads when it runs.
"""

from __future__ import annotations

import sys
import types

from xres.model.fast import knobs
from xres.model.fast.bounds import (
    BOUND_MARGIN,
    MARGIN_UNITS,
    TF32_UNIT,
    CellProjection,
    bound_margin,
    pair_bounds,
    unit_roundoff,
)
from xres.model.fast.coarse import (
    CoarseMode,
    CoarseStats,
    SharedRows,
    c2_block,
    c2_pairs,
    c2_rows,
    coarse_stats,
    mm_block,
    rows_block,
    strip_cells,
    strip_max,
)
from xres.model.fast.gemm import GEMM_ROWS, gemm_rows, row_products
from xres.model.fast.grid import FineGrid
from xres.model.fast.knobs import (
    CACHE_TILE_BYTES,
    CHEAP_PROBE_SHARE,
    CHEAP_PROBE_TRIALS,
    CPU_KERNELS,
    DEFAULT_TILE_BYTES,
    FULL_CHUNK_GROUPS,
    GROUP_CELLS,
    GROUP_ROUNDS,
    MEAN_PROJECTION_DIMS,
    NEEDED_BLOCK,
    PROBE_CELLS,
    PROBE_UNION,
    PROJECTION_DIMS,
    QUERY_BATCH,
    SHARED_ROW_CHUNKS,
    STRIP,
    STRIP_SEARCH,
    TIGHTEN_SHARE,
    TILED_GEMM_ROWS,
    TOP_K,
)
from xres.model.fast.search import (
    SearchCounts,
    StagedSearch,
    _group_search,
    _Side,
    _unique_by_cell,
    fast_best_matches,
)

__all__ = [
    "BOUND_MARGIN",
    "CACHE_TILE_BYTES",
    "CHEAP_PROBE_SHARE",
    "CHEAP_PROBE_TRIALS",
    "CPU_KERNELS",
    "DEFAULT_TILE_BYTES",
    "FULL_CHUNK_GROUPS",
    "GEMM_ROWS",
    "gemm_rows",
    "row_products",
    "GROUP_CELLS",
    "GROUP_ROUNDS",
    "MARGIN_UNITS",
    "MEAN_PROJECTION_DIMS",
    "NEEDED_BLOCK",
    "PROBE_CELLS",
    "PROBE_UNION",
    "PROJECTION_DIMS",
    "QUERY_BATCH",
    "SHARED_ROW_CHUNKS",
    "STRIP",
    "STRIP_SEARCH",
    "TF32_UNIT",
    "TIGHTEN_SHARE",
    "TILED_GEMM_ROWS",
    "TOP_K",
    "CellProjection",
    "CoarseMode",
    "CoarseStats",
    "FineGrid",
    "SearchCounts",
    "SharedRows",
    "StagedSearch",
    "_Side",
    "_group_search",
    "_unique_by_cell",
    "bound_margin",
    "c2_block",
    "c2_pairs",
    "c2_rows",
    "coarse_stats",
    "fast_best_matches",
    "knobs",
    "mm_block",
    "pair_bounds",
    "rows_block",
    "strip_cells",
    "strip_max",
    "unit_roundoff",
]


class _Package(types.ModuleType):
    """This package, with the speed knobs forwarded: setting ``fast.NAME`` for a name of
    ``knobs`` sets ``knobs.NAME`` too, which is what the algorithm reads."""

    def __setattr__(self, name: str, value) -> None:
        if name.isupper() and hasattr(knobs, name):
            setattr(knobs, name, value)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
