"""Shared fixtures: where ../shared is, devices and dtypes, tiny data.

``XRES_SHARED`` points at the shared folder (default ``../shared`` next to the repository).
Tests that need it skip with a reason when it is absent, unless ``XRES_REQUIRE_SHARED=1``
(set by ``.ci/run``) turns that skip into a failure, so the official oracle always runs in CI.
"""

from __future__ import annotations

import os
import sys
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


@pytest.fixture(autouse=True)
def _close_figures():
    """The figure functions return their figures open (the caller saves and closes them);
    a test that draws one without saving leaves it to this, so figures do not pile up."""
    yield
    pyplot = sys.modules.get("matplotlib.pyplot")
    if pyplot is not None:
        pyplot.close("all")


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64])
def dtype(request) -> torch.dtype:
    return request.param


def assert_same_bits(got: torch.Tensor, want: torch.Tensor) -> None:
    """The same shape and every entry the same float (the products of ``fast.gemm``)."""
    assert got.shape == want.shape
    assert torch.equal(got, want), f"{int((got != want).sum())} of {got.numel()} entries differ"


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
