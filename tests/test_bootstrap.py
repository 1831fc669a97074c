"""The paired, split-stratified bootstrap: exact cases (no spread, one resolution better on
every pair, a known test decision), seeding, and the coverage of its 95% interval."""

from __future__ import annotations

import numpy as np
import pytest

from xres.eval.bootstrap import (
    area_weights,
    curves_array,
    paired_bootstrap,
    resample_counts,
)
from xres.eval.metrics import THRESHOLDS, area
from xres.store import PairRow

T = len(THRESHOLDS)


def flat_curves(values: np.ndarray) -> np.ndarray:
    """(P, R) per-pair levels -> (P, R, T) flat MMA curves; a flat curve v has area 5 v."""
    return np.repeat(np.asarray(values, dtype=float)[:, :, None], T, axis=2)


def test_area_weights_are_the_trapezoid():
    curve = np.linspace(0.1, 1.0, T) ** 2
    assert curve @ area_weights() == pytest.approx(area(curve))
    assert list(area_weights()[:6]) == [0.5, 1, 1, 1, 1, 0.5] and not area_weights()[6:].any()


def test_resample_counts_are_multinomial_rows():
    counts = resample_counts(7, 50, np.random.default_rng(3))
    assert counts.shape == (50, 7) and counts.dtype.kind == "i"
    assert (counts.sum(axis=1) == 7).all() and (counts >= 0).all()


def test_identical_pairs_give_zero_width():
    # every pair of a split has the same curve at a resolution (0.3 / 0.7 / 0.5 levels)
    splits = ["i"] * 6 + ["v"] * 4
    levels = np.array([[0.3, 0.6, 0.5]] * 6 + [[0.7, 0.6, 0.9]] * 4)
    boot = paired_bootstrap(flat_curves(levels), splits, [320, 480, 640], resamples=200)
    for split, expected in (
        ("i", [1.5, 3.0, 2.5]),
        ("v", [3.5, 3.0, 4.5]),
        ("overall", [2.3, 3.0, 3.3]),
    ):
        lo, hi = boot.interval[split].T
        np.testing.assert_array_equal(hi - lo, 0.0)  # exactly no spread
        np.testing.assert_allclose(lo, expected)
    assert list(boot.p_best) == [0.0, 0.0, 1.0] and boot.x == 640
    assert list(boot.as_good) == [False, False, True] and boot.cheapest == 640


def test_one_resolution_better_on_every_pair_has_probability_one():
    rng = np.random.default_rng(1)
    base = rng.uniform(0.1, 0.8, size=(30, 1))
    levels = np.hstack([base, base + rng.uniform(0.01, 0.1, size=(30, 1)), base - 0.05])
    splits = ["i", "v"] * 15
    boot = paired_bootstrap(flat_curves(levels), splits, [400, 800, 1200], resamples=500)
    assert list(boot.p_best) == [0.0, 1.0, 0.0] and boot.x == 800
    assert list(boot.p_not_below) == [0.0, 1.0, 0.0]  # always strictly below X
    assert boot.cheapest == 800


def test_equal_resolutions_tie_to_the_smaller():
    levels = np.random.default_rng(2).uniform(0, 1, size=(12, 1)).repeat(2, axis=1)
    boot = paired_bootstrap(flat_curves(levels), ["i"] * 6 + ["v"] * 6, [640, 960], 300)
    assert list(boot.p_best) == [1.0, 0.0] and boot.x == 640
    assert boot.cheapest == 640


def test_as_good_is_the_one_sided_test_as_documented():
    # 960 beats 640 on one pair only: area(960) - area(640) = 5 x 0.2 x (times that pair is
    # drawn) / 10 in a resample, so it is <= 0 exactly when that pair is not drawn
    levels = np.full((10, 2), 0.5)
    levels[3, 1] = 0.7
    splits = ["i"] * 10
    seed, n = 4, 400
    boot = paired_bootstrap(flat_curves(levels), splits, [640, 960], n, seed)
    counts = resample_counts(10, n, np.random.default_rng(seed))  # the same draws
    not_drawn = np.mean(counts[:, 3] == 0)
    assert boot.x == 960 and boot.p_not_below[0] == not_drawn
    assert 0.05 <= not_drawn < 0.6 and boot.as_good[0] and boot.cheapest == 640
    assert boot.diff_q05[0] <= 0
    # a bigger lead on more pairs: below X in (nearly) every resample, not as good
    levels[:6, 1] = 0.9
    boot = paired_bootstrap(flat_curves(levels), splits, [640, 960], n, seed)
    assert not boot.as_good[0] and boot.diff_q05[0] > 0 and boot.cheapest == 960


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_decision_matches_the_quantile(seed):
    rng = np.random.default_rng(seed)
    levels = rng.uniform(0.2, 0.8, size=(40, 4)) + [0, 0.02, 0.04, 0.03]
    boot = paired_bootstrap(flat_curves(levels), ["i", "v"] * 20, [1, 2, 3, 4], 999, seed)
    np.testing.assert_array_equal(boot.as_good, boot.diff_q05 <= 0)
    np.testing.assert_array_equal(boot.as_good, boot.p_not_below >= 0.05)
    assert boot.p_best.sum() == pytest.approx(1.0)


def test_seeded_same_numbers():
    levels = np.random.default_rng(5).uniform(0, 1, size=(20, 3))
    args = (flat_curves(levels), ["i"] * 8 + ["v"] * 12, [1, 2, 3], 300)
    a, b, c = paired_bootstrap(*args, 7), paired_bootstrap(*args, 7), paired_bootstrap(*args, 8)
    np.testing.assert_array_equal(a.interval["overall"], b.interval["overall"])
    np.testing.assert_array_equal(a.p_best, b.p_best)
    assert not np.array_equal(a.interval["overall"], c.interval["overall"])


def test_coverage_of_the_95_interval_is_close_to_95():
    # per-pair curves u x c (c fixed), u ~ Beta(2, 3) for i and Beta(4, 2) for v pairs:
    # the true overall area is (n_i 2/5 + n_v 4/6) / n x area(c)
    c = np.minimum(1.0, np.arange(1, T + 1) / 4)
    n_i, n_v, datasets = 60, 60, 200
    truth = (n_i * 2 / 5 + n_v * 4 / 6) / (n_i + n_v) * area(c)
    rng = np.random.default_rng(11)
    splits = ["i"] * n_i + ["v"] * n_v
    hits = 0
    for k in range(datasets):
        u = np.concatenate([rng.beta(2, 3, n_i), rng.beta(4, 2, n_v)])
        curves = (u[:, None] * c)[:, None, :]
        lo, hi = paired_bootstrap(curves, splits, [640], 1000, seed=k).interval["overall"][0]
        hits += lo <= truth <= hi
    assert 0.90 <= hits / datasets <= 0.99  # 0.93 with these seeds


def test_split_without_pairs_gives_nan_interval():
    boot = paired_bootstrap(flat_curves(np.full((3, 1), 0.4)), ["i"] * 3, [640], 50)
    assert np.isnan(boot.interval["v"]).all() and boot.n_pairs == {"i": 3, "v": 0}
    np.testing.assert_allclose(boot.interval["overall"][0], [2.0, 2.0])


@pytest.mark.parametrize(
    "curves, splits, resolutions, resamples, fragment",
    [
        (np.zeros((2, 2)), ["i", "v"], [1, 2], 10, "(pairs, resolutions, thresholds)"),
        (np.zeros((2, 2, T)), ["i"], [1, 2], 10, "(pairs, resolutions, thresholds)"),
        (np.zeros((2, 2, T)), ["i", "v"], [2, 1], 10, "increasing"),
        (np.zeros((2, 1, T)), ["i", "v"], [1], 0, "at least 1"),
        (np.zeros((2, 1, T)), ["i", "x"], [1], 10, "'i' or 'v'"),
    ],
)
def test_bad_input(curves, splits, resolutions, resamples, fragment):
    with pytest.raises(ValueError) as info:
        paired_bootstrap(curves, splits, resolutions, resamples)
    assert fragment in str(info.value)


def test_curves_array_from_rows():
    rows = [
        PairRow(320, "i_a/1-2", "i", n_matches=4, correct=[1] * 5 + [4] * 5),
        PairRow(480, "i_a/1-2", "i", n_matches=0),
        PairRow(320, "v_b/1-2", "v", n_matches=2, correct=[2] * 10),
        PairRow(480, "v_b/1-2", "v", status="oom"),
    ]
    with pytest.raises(ValueError, match="v_b/1-2 has no ok row at 480"):
        curves_array(rows, ["i_a/1-2", "v_b/1-2"], [320, 480])
    out = curves_array(rows, ["v_b/1-2", "i_a/1-2"], [320])
    assert out.shape == (2, 1, T)
    np.testing.assert_array_equal(out[0, 0], 1.0)
    np.testing.assert_array_equal(out[1, 0], [0.25] * 5 + [1.0] * 5)
    assert (curves_array(rows, ["i_a/1-2"], [480]) == 0).all()  # no match: MMA 0


def test_cli_defaults_are_the_bootstrap_defaults():
    """The CLI states the defaults without importing numpy (instant --help): they must be
    the engine's."""
    from xres.cli import _options
    from xres.eval import bootstrap

    assert _options.BOOTSTRAP_RESAMPLES == bootstrap.DEFAULT_RESAMPLES
    assert _options.BOOTSTRAP_SEED == bootstrap.DEFAULT_SEED
