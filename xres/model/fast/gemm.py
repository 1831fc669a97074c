"""Matrix products with the bits of the reference's large products.

A float32 dot product of C channels rounds C times; which way each rounding goes depends on
the order the BLAS kernel adds the terms in, and the kernel depends on the product's shape.
On the CPU (MKL, measured by ``tests/test_fast.py``) a product of at least ``GEMM_ROWS``
rows and ``GEMM_COLUMNS`` columns takes the kernel of the reference's whole-tensor products,
whichever operand holds A's cells. A smaller one often takes another kernel, rounded
differently in up to 3 entries of 4: on the Intel Xeons (AVX-512) fewer than 16 rows or a
single column did; on an AMD EPYC (MKL's AVX2 code) fewer than 15 rows or fewer than 16
columns did (2 columns were enough on the Xeons, and the tiled mode then kept only 11% of
the in-memory mode's matches bit for bit at 2400 px). So every product whose entries the
fast path compares with, or returns in place of, the reference's is made with at least
``GEMM_ROWS`` rows and ``GEMM_COLUMNS`` columns: zeros are added, and their products dropped.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

GEMM_ROWS = 16
GEMM_COLUMNS = 16  # was 2, which the Xeons allowed and the EPYC does not


def gemm_rows(features: torch.Tensor) -> torch.Tensor:
    """(..., n, C) with zero rows added up to ``GEMM_ROWS``."""
    n = features.shape[-2]
    return features if n >= GEMM_ROWS else F.pad(features, (0, 0, 0, GEMM_ROWS - n))


def row_products(rows: torch.Tensor, targets_t: torch.Tensor) -> torch.Tensor:
    """``rows @ targets_t`` ((..., n, C) @ (..., C, m) -> (..., n, m)) with the reference's
    bits: padded to ``GEMM_ROWS`` rows and ``GEMM_COLUMNS`` columns for the product, the
    padding's products dropped."""
    n, m = rows.shape[-2], targets_t.shape[-1]
    if n >= GEMM_ROWS and m >= GEMM_COLUMNS:
        return rows @ targets_t
    wide = targets_t if m >= GEMM_COLUMNS else F.pad(targets_t, (0, GEMM_COLUMNS - m))
    return (gemm_rows(rows) @ wide)[..., :n, :m]
