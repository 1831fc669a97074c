"""Shared fixtures: where ../shared is, devices and dtypes, tiny data.

``XRES_SHARED`` points at the shared folder (default ``../shared`` next to the repository).
Tests that need it skip with a reason when it is absent, unless ``XRES_REQUIRE_SHARED=1``
(set by ``.ci/run``) turns that skip into a failure, so the official oracle always runs in CI.
"""

from __future__ import annotations

import os
from pathlib import Path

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
