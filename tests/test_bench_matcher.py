"""The benchmark script runs end to end: repeated runs, medians, the identity check."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_matcher.py"


def test_bench_matcher_repeats_and_compares(tmp_path):
    out = tmp_path / "rows.json"
    p = subprocess.run(
        [
            sys.executable,
            str(BENCH),
            "--resolutions",
            "160",
            "--reference-max",
            "160",
            "--repeat",
            "2",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert "medians of 2 runs" in p.stdout
    fast, dense = json.loads(out.read_text())
    assert (fast["path"], dense["path"]) == ("fast", "dense")
    assert fast["runs"] == dense["runs"] == 2
    assert fast["identical"] is True and fast["matches"] == dense["matches"] > 0
    low, high = fast["fine_share_range"]
    assert 0 < low <= fast["fine_share"] <= high < 1
    # the rows' totals are rounded to 1 ms; the ratio comes from the unrounded ones
    ratio = dense["total"] / fast["total"]
    assert abs(fast["speed_ratio"] - ratio) <= ratio * (
        1e-3 / dense["total"] + 1e-3 / fast["total"]
    )


def test_bench_matcher_rejects_a_repeat_below_one():
    p = subprocess.run(
        [sys.executable, str(BENCH), "--repeat", "0"], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2 and "--repeat must be at least 1" in p.stderr
