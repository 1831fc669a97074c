"""The sweep-cost benchmarks run end to end at tiny sizes (their numbers are not checked:
speed is measured in benchmarks/, never in tests)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
TINY = ["--sequences", "1", "--size", "96", "--top", "50"]


def run(script: str, *args: str) -> str:
    p = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *TINY, *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    return p.stdout


@pytest.mark.slow
def test_bench_sweep_cost_compares_reuse_and_checks_the_rows():
    out = run("bench_sweep_cost.py", "--resolutions", "64")
    rows = [line for line in out.splitlines() if line.startswith(("| no |", "| yes |"))]
    assert len(rows) == 2 and all(line.rstrip().endswith("| yes |") for line in rows)
    assert "speed-up with reuse:" in out


@pytest.mark.slow
def test_bench_estimate_prints_predicted_actual_and_ratio():
    out = run("bench_estimate.py", "--resolutions", "64,96")
    cells = [line.split("|")[1].strip() for line in out.splitlines() if line.startswith("| ")]
    assert cells == ["px", "64", "96", "all"]
    assert "actual/predicted" in out and "drift check: the calibration repeated" in out


@pytest.mark.slow
def test_bench_fine_search_compares_stage_f_and_checks_the_answers():
    out = run("bench_fine_search.py", "--resolutions", "96")
    rows = [line for line in out.splitlines() if line.startswith("| 96 |")]
    assert len(rows) == 5 and all(line.rstrip().endswith("| yes |") for line in rows)
    assert "identical: yes" in out
