"""``benchmarks/bench_first_touch.py``: fresh memory against touched memory, in one process."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_first_touch.py"


def _run(*args):
    return subprocess.run(
        [sys.executable, str(BENCH), *args], cwd=REPO, capture_output=True, text=True
    )


def test_bench_first_touch_prints_each_fill_with_its_rate():
    p = _run("--gigabytes", "0.05", "--pauses", "0,0.1")
    assert p.returncode == 0, p.stderr
    rows = re.findall(
        r"^(first|touched|after a pause of [\d.]+ s)\s+([\d.]+)\s+([\d.]+)$", p.stdout, re.M
    )
    assert [r[0] for r in rows] == [
        "first",
        "touched",
        "after a pause of 0 s",
        "after a pause of 0.1 s",
    ]
    for _, seconds, rate in rows:
        seconds, rate = float(seconds), float(rate)
        assert seconds > 0
        # GB/s is 0.05 GB over the seconds printed to 0.001 s (its own rounding: 0.01)
        low, high = 0.05 / (seconds + 5e-4), 0.05 / max(seconds - 5e-4, 1e-9)
        assert low - 0.005 <= rate <= high + 0.005


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--pauses", "a"], "--pauses takes seconds such as 0,5,20"),
        (["--pauses", "-1"], "every pause >= 0"),
        (["--gigabytes", "0"], "--gigabytes must be > 0"),
        (["--gigabytes", "1e6", "--pauses", ""], "1e+06 GB could not be filled"),
    ],
)
def test_bench_first_touch_bad_input_is_one_line(args, message):
    p = _run(*args)
    assert p.returncode != 0
    assert message in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_bench_first_touch_failure_keeps_the_rows_before(monkeypatch, capsys):
    # e.g. memory that runs out after the first fill: one line, the rows already printed
    sys.path.insert(0, str(REPO))
    from benchmarks import bench_first_touch

    real, calls = bench_first_touch.fill_seconds, []

    def fill(count, tensor=None):
        calls.append(count)
        if len(calls) > 1:
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory")
        return real(count, tensor)

    monkeypatch.setattr(bench_first_touch, "fill_seconds", fill)
    with pytest.raises(SystemExit) as stop:
        bench_first_touch.main(["--gigabytes", "0.01", "--pauses", "0"])
    assert (
        str(stop.value)
        == "error: 0.01 GB could not be filled: DefaultCPUAllocator: can't allocate memory"
    )
    assert re.search(r"^first\s+[\d.]+\s+[\d.]+$", capsys.readouterr().out, re.M)
