"""Shared fixtures: where ../shared is, devices and dtypes, tiny data.

``XRES_SHARED`` points at the shared folder (default ``../shared`` next to the repository).
Tests that need it skip with a reason when it is absent, unless ``XRES_REQUIRE_SHARED=1``
(set by ``.ci/run``) turns that skip into a failure, so the official oracle always runs in CI.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def shared_path() -> Path:
    return Path(os.environ.get("XRES_SHARED", REPO.parent / "shared"))


def require_shared(*parts: str) -> Path:
    """Return ``shared/<parts>``; skip (or fail in CI) when it is missing."""
    path = shared_path().joinpath(*parts)
    if not path.exists():
        reason = f"{path} not found (set XRES_SHARED to the shared folder)"
        if os.environ.get("XRES_REQUIRE_SHARED") == "1":
            pytest.fail(reason + "; XRES_REQUIRE_SHARED=1 forbids skipping")
        pytest.skip(reason)
    return path


@pytest.fixture
def official_dir() -> Path:
    return require_shared("fixtures", "official")


@pytest.fixture
def reference_dir() -> Path:
    return require_shared("reference")


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64])
def dtype(request) -> torch.dtype:
    return request.param


@functools.cache
def blas_keeps_row_bits() -> bool:
    """Whether this CPU's BLAS gives a product of a few rows (``GEMM_ROWS``, as the fast
    path's rebuilt C2 entries) the bits of the same rows of a large product. It did on the
    Intel Xeon machines the bit-for-bit tests were written on; on an AMD EPYC (same torch
    2.13.0 wheel) the last bits differ. Where it does not, the tests that claim the whole
    tensor's bits check agreement to rounding or to a near-tie instead."""
    from xres.model import fast

    g = torch.Generator().manual_seed(0)
    queries = torch.randn(1200, 256, generator=g)
    targets = torch.randn(400, 256, generator=g)
    large = queries @ targets.t()
    rows = fast.GEMM_ROWS
    picked = torch.randint(0, 400, (50, 5), generator=g)
    checks = [
        torch.equal(queries[s : s + rows] @ targets.t(), large[s : s + rows]) for s in (0, 7, 500)
    ]
    for n in (1, 7):  # padded to GEMM_ROWS by row_products, as each rebuilt C2 entry
        checks.append(torch.equal(fast.row_products(queries[:n], targets.t()), large[:n]))
        batch = queries[torch.arange(50 * n).view(50, n)]
        got = fast.row_products(batch, targets[picked].transpose(1, 2))
        want = large[torch.arange(50 * n).view(50, n, 1), picked.unsqueeze(1)]
        checks.append(torch.equal(got, want))
    return all(checks)


def assert_same_bits(got: torch.Tensor, want: torch.Tensor, rtol: float = 1e-5) -> None:
    """``torch.equal`` where this CPU's BLAS keeps row bits (:func:`blas_keeps_row_bits`),
    else equal to ``rtol`` (relative to the largest magnitude: products of unit vectors)."""
    if blas_keeps_row_bits():
        assert torch.equal(got, want)
    else:
        assert got.shape == want.shape
        scale = want.abs().max().clamp(min=1e-30)
        assert torch.all((got - want).abs() <= rtol * scale)


def agreement(golden_matches, golden_scores, matches, scores, px=0.01, rel=1e-4):
    """Fraction of golden matches found in ``matches`` (coords within px, score within rel)."""
    found = 0
    for g, gs in zip(np.asarray(golden_matches), np.asarray(golden_scores)):
        close = np.all(np.abs(np.asarray(matches) - g) <= px, axis=1)
        if close.any():
            s = np.asarray(scores)[np.argmax(close)]
            if abs(s - gs) <= rel * max(abs(gs), 1e-12) or abs(s - gs) < 1e-9:
                found += 1
    return found / max(len(golden_matches), 1)


def assert_matches_agree(matches, scores, want_matches, want_scores, share=0.99, rtol=1e-4):
    """Two match lists that may differ only at near-ties, as two CPUs' float32 rounding
    makes them (a mutual check or the top-N cut falling the other way): counts within 0.5%
    (at least 1), and at least ``share`` of each list found in the other at the same
    coordinates (0.01 px) with the same score (``rtol``): :func:`agreement` both ways."""
    slack = max(1, round(0.005 * len(want_scores)))
    assert abs(len(scores) - len(want_scores)) <= slack, (len(scores), len(want_scores))
    assert agreement(want_matches, want_scores, matches, scores, rel=rtol) >= share
    assert agreement(matches, scores, want_matches, want_scores, rel=rtol) >= share
