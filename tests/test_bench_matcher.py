"""The benchmark script runs end to end: repeated runs, medians, the identity check."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_matcher.py"


def _run_bench(tmp_path, *options: str) -> tuple[str, list[dict]]:
    """The benchmark at 160 px with ``options``: its output and its JSON rows."""
    out = tmp_path / "rows.json"
    command = [sys.executable, str(BENCH), "--resolutions", "160", *options, "--json", str(out)]
    p = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return p.stdout, json.loads(out.read_text())


def test_bench_matcher_repeats_and_compares(tmp_path):
    stdout, (fast, dense) = _run_bench(tmp_path, "--reference-max", "160", "--repeat", "2")
    assert "medians of 2 runs" in stdout
    assert (fast["path"], dense["path"]) == ("fast", "dense")
    assert fast["runs"] == dense["runs"] == 2
    assert fast["identical"] is True and fast["matches"] == dense["matches"] > 0
    assert fast["agreement"] == 1.0
    low, high = fast["fine_share_range"]
    assert 0 < low <= fast["fine_share"] <= high < 1
    # the rows' totals are rounded to 1 ms; the ratio comes from the unrounded ones
    ratio = dense["total"] / fast["total"]
    assert abs(fast["speed_ratio"] - ratio) <= ratio * (
        1e-3 / dense["total"] + 1e-3 / fast["total"]
    )


def test_bench_matcher_reports_the_last_of_several_matches_in_a_row(tmp_path):
    options = ("--reference-max", "0", "--no-floor", "--pairs", "2")
    stdout, (fast,) = _run_bench(tmp_path, *options)
    assert "the last of 2 matches in a row per process" in stdout
    assert fast["pairs"] == 2 and fast["matches"] > 0
    assert fast["total"] > 0 and fast["first_total"] > 0


@pytest.mark.parametrize(
    "option, message",
    [("--repeat", "--repeat must be at least 1"), ("--pairs", "--pairs must be at least 1")],
)
def test_bench_matcher_rejects_a_count_below_one(option, message):
    p = subprocess.run(
        [sys.executable, str(BENCH), option, "0"], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2 and message in p.stderr


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_matcher", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "other, same, share",
    [
        ([[0, 1, 1.0], [2, 3, 0.5], [4, 5, 0.25]], True, 1.0),
        ([[0, 1, 1.0], [2, 3, 0.5], [4, 5, 0.25 + 1e-7]], True, 1.0),  # within 1e-5
        ([[0, 1, 1.0], [2, 3, 0.5], [4, 6, 0.25]], False, 2 / 3),  # one target moved
        ([[0, 1, 1.0], [2, 3, 0.5]], False, 2 / 3),  # one left out
        ([[0, 1, 1.0], [2, 3, 0.5], [4, 5, 0.25], [6, 7, 0.1]], False, 3 / 4),  # one more
        ([[0, 1, 1.0], [2, 3, 0.6], [4, 5, 0.25]], False, 2 / 3),  # a score moved
    ],
)
def test_identity_and_agreement_of_two_match_files(tmp_path, other, same, share):
    bench = _bench_module()

    def write(name, rows):
        rows = np.asarray(rows, dtype=np.float64)
        path = tmp_path / name
        np.savez(path, matches=rows[:, :2].astype(np.int64), scores=rows[:, 2])
        return path

    ref = write("ref.npz", [[0, 1, 1.0], [2, 3, 0.5], [4, 5, 0.25]])
    out = write("out.npz", other)
    assert bench.same_matches(out, ref) is same
    assert bench.agreement(out, ref) == pytest.approx(share, abs=1e-12)


@pytest.mark.parametrize("fails", [None, ("budget", 1), ("fast", 0)], ids=str)
def test_budget_runs_alternate_with_the_in_memory_runs(tmp_path, monkeypatch, fails):
    # in memory, budget, in memory, budget, ...: the files as run_repeated names them, the
    # floor measured by the in-memory runs only; a failed run ends its own list only
    bench = _bench_module()
    calls = []

    def child(args, path, resolution, out, budget=None, floor=False):
        kind = "fast" if budget is None else "budget"
        calls.append((kind, floor, out.name))
        if fails == (kind, sum(c[0] == kind for c in calls) - 1):
            return None
        return {"total": 1.0 if budget is None else 1.5}

    monkeypatch.setattr(bench, "run_child", child)
    args = argparse.Namespace(repeat=3, no_floor=False)
    fast, limited = bench.run_alternated(args, 160, tmp_path, 1000)
    names = ["fast_160.npz", "fast_budget_160.npz"]
    names += [f"{stem}_160_{k}.npz" for k in (1, 2) for stem in ("fast", "fast_budget")]
    want = [("budget" if "budget" in n else "fast", n) for n in names]
    if fails is not None:  # the failed list's later runs are not started
        kind, k = fails
        want = [w for i, w in enumerate(want) if w[0] != kind or i // 2 <= k]
    assert [(c[0], c[2]) for c in calls] == want
    assert all(floor == (kind == "fast") for kind, floor, _ in calls)
    assert (fast is None) == (fails is not None and fails[0] == "fast")
    assert (limited is None) == (fails is not None and fails[0] == "budget")
    for runs in (fast, limited):
        if runs is not None:
            assert len(runs) == 3 and runs[1]["out"] == tmp_path / runs[1]["out"].name


def test_bench_matcher_prints_each_rounds_budget_ratio(tmp_path):
    options = ("--reference-max", "0", "--no-floor", "--memory-budget", "0.0001", "--repeat", "2")
    stdout, (fast, limited) = _run_bench(tmp_path, *options)
    assert "rounds alternated, budget / in memory each round" in stdout
    assert (fast["path"], limited["path"]) == ("fast", "fast-budget")
    rounds = limited["time_vs_in_memory_per_round"]
    assert len(rounds) == 2 and all(r > 0 for r in rounds)
    assert limited["identical_to_in_memory"] is True
