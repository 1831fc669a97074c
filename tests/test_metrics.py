"""MMA, areas and summaries on hand-built cases with exact answers, and the cache-top files."""

from __future__ import annotations

import numpy as np
import pytest

from xres.errors import XresError
from xres.eval.baselines import read_baseline
from xres.eval.metrics import (
    area,
    correct_counts,
    mma_curves,
    optimal_resolution,
    pair_mma,
    project,
    summarise,
)
from xres.store import PairRow

H_SHIFT = np.array([[1.0, 0, 10], [0, 1, -5], [0, 0, 1]])


def test_project_translation_and_perspective():
    pts = np.array([[0.0, 0.0], [2.0, 4.0]])
    np.testing.assert_allclose(project(pts, H_SHIFT), [[10, -5], [12, -1]])
    H = np.array([[2.0, 0, 0], [0, 2, 0], [0, 0, 2]])  # scale of homogeneous coords
    np.testing.assert_allclose(project(pts, H), pts)
    Hp = np.array([[1.0, 0, 0], [0, 1, 0], [0.5, 0, 1]])
    np.testing.assert_allclose(project([[2.0, 4.0]], Hp), [[1.0, 2.0]])


def test_correct_counts_exact_thresholds():
    kA = np.zeros((5, 2))
    # errors after the shift: 0, 1 (exactly: counts at t=1), 2.5, 6, 10.0001
    kB = np.array([[10, -5], [11, -5], [10, -2.5], [10 - 6, -5], [10, 5.0001]])
    counts = correct_counts(kA, kB, H_SHIFT)
    assert counts == [2, 2, 3, 3, 3, 4, 4, 4, 4, 4]


def test_correct_counts_horizon_point_is_wrong():
    H = np.array([[1.0, 0, 0], [0, 1, 0], [1, 0, 0]])  # x=0 goes to infinity
    assert correct_counts([[0.0, 3.0]], [[0.0, 3.0]], H) == [0] * 10


def test_pair_mma_and_empty_pair():
    np.testing.assert_allclose(pair_mma([1, 2, 4] + [4] * 7, 4), [0.25, 0.5] + [1.0] * 8)
    np.testing.assert_array_equal(pair_mma([0] * 10, 0), np.zeros(10))


def test_mma_curves_mean_over_pairs_per_split():
    pairs = [("i", [10] * 10, 10), ("i", [0] * 10, 0), ("v", [5] * 10, 10)]
    curves = mma_curves(pairs)
    np.testing.assert_allclose(curves["i"], 0.5)  # (1 + 0) / 2: empty pair counts 0
    np.testing.assert_allclose(curves["v"], 0.5)
    np.testing.assert_allclose(curves["overall"], 0.5)  # (1 + 0 + 0.5) / 3
    assert np.isnan(mma_curves([("i", [1] * 10, 1)])["v"]).all()


def test_area_trapezoid_unit_spacing_over_1_to_6():
    assert area(np.ones(10)) == 5.0
    assert area(np.arange(1, 11) / 10) == pytest.approx((0.1 + 0.6) / 2 * 5)
    assert area([0, 1, 0, 0, 0, 0, 9, 9, 9, 9]) == pytest.approx(1.0)  # 7..10 not read


def _row(res, pair, split, correct, n, status="ok", seconds=1.0, mem=None):
    return PairRow(
        resolution=res,
        pair=pair,
        split=split,
        status=status,
        n_matches=n,
        correct=correct,
        seconds=seconds,
        peak_mem_bytes=mem,
    )


def test_summarise_and_optimal():
    rows = [
        _row(320, "i_a/1-2", "i", [4] * 10, 4, mem=100),
        _row(320, "v_b/1-2", "v", [0] * 5 + [4] * 5, 4, seconds=3.0, mem=300),
        _row(320, "v_c/1-2", "v", [0] * 10, 0, status="failed"),
        _row(640, "i_a/1-2", "i", [2] * 10, 4),
        _row(640, "v_b/1-2", "v", [4] * 10, 4),
        _row(640, "v_c/1-2", "v", [0] * 10, 0, status="oom"),
    ]
    s = summarise(rows)
    assert [x["resolution"] for x in s] == [320, 640]
    a, b = s
    assert (a["n_ok"], a["n_failed"], a["n_oom"], b["n_oom"]) == (2, 1, 0, 1)
    assert a["area"]["i"] == 5.0 and a["area"]["v"] == 0.5  # v: 0,0,0,0,0,1 -> 0.5
    assert a["area"]["overall"] == pytest.approx(2.75)  # mean curve 0.5.. then 1
    assert b["area"]["i"] == 2.5 and b["area"]["v"] == 5.0
    assert b["area"]["overall"] == pytest.approx(3.75)
    assert a["seconds_per_pair"] == 2.0 and a["peak_mem_bytes"] == 300
    assert b["peak_mem_bytes"] is None
    # v_c is not ok at either resolution: both are incomplete, so neither is X or a best
    assert [(x["complete"], x["n_expected"], x["n_used"]) for x in s] == [(False, 3, 2)] * 2
    assert optimal_resolution(s) == {"i": None, "v": None, "overall": None}
    # the same rows when only i_a and v_b are selected: both complete
    s = summarise(rows, expected={"i_a/1-2": "i", "v_b/1-2": "v"})
    assert [x["complete"] for x in s] == [True, True]
    assert optimal_resolution(s) == {"i": 320, "v": 640, "overall": 640}


def test_optimal_ties_go_to_smaller_and_nan_ignored():
    s = [
        {"resolution": r, "area": {"i": a, "v": float("nan"), "overall": a}}
        for r, a in ((800, 3.0), (400, 3.0), (1200, 2.0))
    ]
    assert optimal_resolution(s) == {"i": 400, "v": None, "overall": 400}


@pytest.mark.parametrize(
    "name, overall",
    [
        ("xrcnet_3000_2000.txt", 4.068),
        ("xrcnet_1600_2000.txt", 3.835),
        ("dualrc-net_1600_2000.txt", 3.946),
        ("sp_sg_ImgSize1600_MaxNum2000_SGThres0_NMS2.txt", 3.753),
        ("d2-net.npy", 2.399),
    ],
)
def test_cache_top_areas(reference_dir, name, overall):
    curves = read_baseline(reference_dir / "cache-top" / name)
    assert set(curves) == {"i", "v", "overall"} and all(len(v) == 10 for v in curves.values())
    assert area(curves["overall"]) == pytest.approx(overall, abs=5e-4)
    # overall = pair-weighted mean of the splits (260 i + 280 v pairs)
    np.testing.assert_allclose(
        curves["overall"], (260 * curves["i"] + 280 * curves["v"]) / 540, atol=1e-6
    )


def test_baseline_bad_format(tmp_path):
    bad = tmp_path / "x.txt"
    bad.write_text("hello 1 2 3\n")
    with pytest.raises(XresError, match="MMA_i.*D2-Net"):
        read_baseline(bad)
    short = tmp_path / "y.txt"
    short.write_text("MMA_i 1 2\nMMA_v 1\nMMA 1\n")
    with pytest.raises(XresError, match="expected 10"):
        read_baseline(short)
    npy = tmp_path / "z.npy"
    np.save(npy, np.arange(3))
    with pytest.raises(XresError, match="D2-Net"):
        read_baseline(npy)


def test_trapezoid_falls_back_to_trapz_before_numpy_2(monkeypatch):
    """NumPy < 2.0 has ``np.trapz`` only (pyproject allows numpy>=1.24)."""
    import numpy as np

    from xres.eval import metrics

    calls = []
    monkeypatch.delattr(np, "trapezoid", raising=False)
    monkeypatch.setattr(
        np, "trapz", lambda y, x=None, dx=1.0: calls.append(dx) or 7.0, raising=False
    )
    assert metrics.area([1.0] * 10) == 7.0 and calls == [1.0]
