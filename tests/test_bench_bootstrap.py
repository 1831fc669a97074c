"""``benchmarks/bench_bootstrap.py`` runs and prints what the lead reads (no timing asserted)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

PATH = Path(__file__).parent.parent / "benchmarks" / "bench_bootstrap.py"


def load():
    spec = importlib.util.spec_from_file_location("bench_bootstrap", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_small_run_prints_the_lines(capsys):
    bench = load()
    assert (
        bench.main(["--pairs", "27", "--resolutions", "3", "--resamples", "50", "--repeat", "2"])
        == 0
    )
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("paired bootstrap: 27 pairs x 3 resolutions x 50 resamples: ")
    assert out[1].startswith("X = ") and out[2] in ("under 2 s: yes", "under 2 s: no")


def test_synthetic_curves_shape_and_splits():
    curves, splits = load().synthetic_curves(540, 17)
    assert curves.shape == (540, 17, 10) and splits.count("i") == 260
    assert (curves >= 0).all() and (curves <= 1).all()
    assert (np.diff(curves, axis=2) >= 0).all()  # MMA rises with threshold
