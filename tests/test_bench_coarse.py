"""``benchmarks/bench_coarse.py``: the coarse stage's two paths and the floor side by side."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_coarse.py"


def _run(*args):
    return subprocess.run(
        [sys.executable, str(BENCH), *args], cwd=REPO, capture_output=True, text=True
    )


@pytest.mark.parametrize("budget", [[], ["--memory-budget", "0.0001"]], ids=["whole", "tiled"])
def test_bench_coarse_prints_both_paths_against_the_floor(budget):
    p = _run("--resolutions", "960", "--rounds", "2", "--threads", "1", *budget)
    assert p.returncode == 0, p.stderr
    number = r"\s+([\d.]+)"
    row = re.search(rf"^\s+960\s+(\w+){number * 6}x (\w+)$", p.stdout, re.M)
    assert row, p.stdout
    assert row[1] == ("tiled" if budget else "in_place")
    floor, torch_s, fused_s = (float(row[i]) for i in (2, 3, 4))
    assert min(floor, torch_s, fused_s) > 0
    # the printed ratio is the fused time over the floor's (seconds printed to 0.001 s,
    # ratios to 0.01)
    low, high = (fused_s - 5e-4) / (floor + 5e-4), (fused_s + 5e-4) / max(floor - 5e-4, 1e-9)
    assert low - 0.005 <= float(row[6]) <= high + 0.005
    assert row[8] == "yes"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--resolutions", "a,b"], "--resolutions takes comma-separated integers"),
        (["--resolutions", "0"], "--resolutions must be positive"),
        (["--rounds", "0"], "--rounds at least 1"),
        (["--checkpoint", "no/such.pth"], "checkpoint not found: no/such.pth"),
    ],
)
def test_bench_coarse_bad_input_is_one_line(args, message):
    p = _run(*args)
    assert p.returncode != 0
    assert message in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_bench_coarse_failure_at_one_resolution_keeps_the_rows_before(monkeypatch, capsys):
    # e.g. C2 that does not fit in memory at the last resolution: one line, the earlier
    # resolutions' rows already printed
    sys.path.insert(0, str(REPO))
    from benchmarks import bench_coarse

    real = bench_coarse.timed_stats

    def failing(coarse_a, coarse_b, budget, fused):
        if coarse_a.shape[-1] > 20:  # 640 px: 40 cells wide
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory\nmore detail")
        return real(coarse_a, coarse_b, budget, fused)

    monkeypatch.setattr(bench_coarse, "timed_stats", failing)
    monkeypatch.setattr(
        sys, "argv", ["bench_coarse.py", "--resolutions", "320,640", "--rounds", "1"]
    )
    with pytest.raises(SystemExit) as stop:
        bench_coarse.main()
    message = str(stop.value.code)
    reason = "DefaultCPUAllocator: can't allocate memory"
    assert message == f"error: at 640 px: {reason} (the rows above are complete)"
    assert re.search(r"^\s+320\s+in_place\s.*(yes|NO)$", capsys.readouterr().out, re.M)
