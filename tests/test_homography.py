"""Homography accuracy: RANSAC from the matches, mean corner error, fraction within and AUC
at 1/3/5 px (glue-factory's normalised area), its own X; stored per row."""

from __future__ import annotations

import numpy as np
import pytest

from xres.eval.homography import (
    corner_error,
    error_auc,
    estimate_homography,
    fraction_within,
    homography_error,
)
from xres.eval.metrics import optimal_homography, project, summarise
from xres.store import PairRow, RunStore

W, H = 640, 480
H_GT = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, 10.0], [1e-4, -5e-5, 1.0]])


def grid(n=10):
    x, y = np.meshgrid(np.linspace(5, W - 5, n), np.linspace(5, H - 5, n))
    return np.stack([x.ravel(), y.ravel()], axis=1)


def test_noise_free_matches_give_zero_error():
    kA = grid()
    kB = project(kA, H_GT)
    assert homography_error(kA, kB, H_GT, W, H) < 1e-4  # ~0 (OpenCV's float precision)


def test_outliers_are_rejected_by_ransac():
    rng = np.random.default_rng(0)
    kA = grid()
    kB = project(kA, H_GT)
    kB[:30] = rng.uniform(0, W, (30, 2))  # 30% wrong matches
    assert homography_error(kA, kB, H_GT, W, H) < 1e-4  # ~0 (OpenCV's float precision)
    # the same input gives the same estimate (OpenCV's RANSAC is seeded)
    assert np.array_equal(estimate_homography(kA, kB), estimate_homography(kA, kB))


@pytest.mark.parametrize(
    "kA, kB, why",
    [
        (grid()[:3], project(grid()[:3], H_GT), "3 matches"),
        (np.zeros((0, 2)), np.zeros((0, 2)), "no match"),
        (np.ones((10, 2)), np.ones((10, 2)), "all points equal"),
        (np.full((6, 2), np.nan), np.full((6, 2), np.nan), "not finite"),
    ],
)
def test_failures_are_infinite(kA, kB, why):
    assert homography_error(kA, kB, H_GT, W, H) == float("inf"), why


def test_corner_error_of_a_shift_is_the_shift():
    shifted = np.array([[1, 0, 3.0], [0, 1, 4.0], [0, 0, 1]]) @ H_GT
    assert corner_error(shifted, H_GT, W, H) == pytest.approx(5.0)
    assert corner_error(np.eye(3), np.eye(3), W, H) == 0.0


def test_fraction_within_and_auc_exact():
    errors = [0.5, 2.0, 4.0, float("inf")]
    assert fraction_within(errors) == [0.25, 0.5, 0.75]
    # the curve: recall 0 at 0, then (0.5, .25), (2, .5), (4, .75), linear between points
    # and flat from the last error below t up to t
    # AUC@1: [0, .5] 0 -> .25 (.0625) + [.5, 1] flat .25 (.125)               = .1875
    # AUC@3: .0625 + [.5, 2] .25 -> .5 (.5625) + [2, 3] flat .5 (.5)         = 1.125 / 3
    # AUC@5: .0625 + .5625 + [2, 4] .5 -> .75 (1.25) + [4, 5] flat .75 (.75) = 2.625 / 5
    assert error_auc(errors) == pytest.approx([0.1875, 1.125 / 3, 2.625 / 5])
    assert error_auc([0.0, 0.0]) == [1.0, 1.0, 1.0]
    assert error_auc([float("inf")] * 3) == [0.0, 0.0, 0.0]
    assert np.isnan(error_auc([])).all() and np.isnan(fraction_within([])).all()


def _row(res, pair, err):
    return PairRow(res, pair, pair[0], n_matches=4, correct=[4] * 10, h_error=err)


def test_summary_and_its_own_x():
    rows = [
        _row(320, "i_a/1-2", 0.5),
        _row(320, "v_a/1-2", float("inf")),
        _row(640, "i_a/1-2", 2.0),
        _row(640, "v_a/1-2", 2.0),
    ]
    summary = summarise(rows)
    h320, h640 = summary[0]["homography"], summary[1]["homography"]
    assert h320["within"]["overall"] == [0.5, 0.5, 0.5] and h320["n_failed"] == 1
    assert h640["within"]["overall"] == [0.0, 1.0, 1.0] and h640["n_failed"] == 0
    # 640 px: two equal errors: (0, 0) -> (2, .5) linear, up to (2, 1), flat to 3: 1.5 / 3
    assert h640["auc"]["overall"][1] == pytest.approx(0.5)
    # 320 px: (0, 0) -> (0.5, .5), flat to 3 (the inf never comes): (.125 + 1.25) / 3
    assert h320["auc"]["overall"][1] == pytest.approx(1.375 / 3)
    assert optimal_homography(summary) == {"i": 320, "v": 640, "overall": 640}
    # MMA's X differs: the MMA is the same at both, so its X is the smaller, 320
    from xres.eval.metrics import optimal_resolution

    assert optimal_resolution(summary)["overall"] == 320
    # a row without h_error (an older run) leaves its resolution out
    summary[1]["homography"] = summarise([_row(640, "i_a/1-2", None)])[0]["homography"]
    assert summary[1]["homography"] is None
    assert optimal_homography(summary)["overall"] == 320


def test_h_error_round_trips_through_the_store(tmp_path):
    store = RunStore.create(tmp_path / "run", {"method": "m"})
    store.add_row(_row(320, "i_a/1-2", float("inf")))
    store.add_row(_row(320, "v_a/1-2", 1.25))
    store.add_row(PairRow(320, "v_b/1-2", "v", status="failed", reason="x"))
    assert [r.h_error for r in store.rows()] == [float("inf"), 1.25, None]


def test_an_incomplete_resolution_is_never_the_homography_x():
    summary = summarise([_row(320, "i_a/1-2", 0.5), _row(640, "i_a/1-2", 2.0)])
    assert optimal_homography(summary)["overall"] == 320
    summary[0]["comparable"] = False  # what the completeness check marks
    assert optimal_homography(summary)["overall"] == 640
