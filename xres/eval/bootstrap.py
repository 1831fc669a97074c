"""Paired bootstrap over pairs: how sure is X, and which cheaper resolution is as good?

What is resampled: the pairs. Each resample draws, separately in each split (stratified:
the ``i`` pairs among the ``i`` pairs, the ``v`` pairs among the ``v`` pairs, so every
resample has the split sizes of the data), as many pairs as the split has, with replacement,
and the *same* drawn pairs are used at every resolution (paired). The draws come from
``numpy.random.default_rng(seed)``, split ``i`` first, so a seed gives the same numbers.

The area of a curve is linear in it (trapezoid weights 1/2, 1, 1, 1, 1, 1/2 over 1..6 px),
so the area of a resample's mean curve is the count-weighted mean of the per-pair areas:
with the per-pair MMA curves as a (pairs, resolutions, thresholds) array, one resample is a
row of a (resamples, pairs) count matrix and all resamples are one matrix product.

Results, over the resolutions given (the comparable ones: complete, or ok on every common
pair; see :mod:`xres.eval.completeness`):

- ``interval``: the 95% percentile interval of each area (per split and overall): the
  2.5% and 97.5% quantiles of the resample areas (the 25th and 975th of 1000 sorted
  values: the ``inverted_cdf`` quantile, the order statistic ceil(q x B)).
- ``p_best``: the fraction of resamples in which each resolution has the largest overall
  area (ties, within 1e-12, go to the smaller resolution, as ``optimal_resolution`` does).
- ``as_good``: the one-sided paired bootstrap test of "r is not significantly below X":
  d = area(X) - area(r) in each resample; r is as good as X when the one-sided 95%
  bootstrap interval of d, [5% quantile, +inf), includes 0, i.e. its 5% quantile
  (``diff_q05``) is <= 0, i.e. d <= 0 in at least 5% of the resamples
  (``p_not_below``). ``cheapest`` is the smallest such resolution (X itself qualifies).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from xres.errors import XresError
from xres.eval.metrics import AREA_THRESHOLDS, THRESHOLDS, pair_mma
from xres.store import PairRow

DEFAULT_RESAMPLES = 1000
DEFAULT_SEED = 0
LEVEL = 0.95  # two-sided interval of each area
ALPHA = 0.05  # one-sided test of "as good as X"
TIE_DECIMALS = 12  # resample areas this close count as equal (BLAS rounding is not a win)
SPLIT_ORDER = ("i", "v")


@dataclass(frozen=True)
class Bootstrap:
    """The paired bootstrap of one run; arrays are indexed like ``resolutions``."""

    resolutions: tuple[int, ...]
    resamples: int
    seed: int
    n_pairs: dict[str, int]  # pairs per split ("i", "v")
    interval: dict[str, np.ndarray]  # split ("i", "v", "overall") -> (R, 2) lo, hi
    p_best: np.ndarray  # (R,)
    x: int  # the X the differences are taken from
    p_not_below: np.ndarray  # (R,) fraction of resamples with area(X)-area(r) <= 0
    diff_q05: np.ndarray  # (R,) 5% quantile of area(X) - area(r)
    as_good: np.ndarray  # (R,) bool
    cheapest: int

    def at(self, resolution: int) -> int:
        return self.resolutions.index(int(resolution))


def check_resamples(n: int, option: str = "--bootstrap") -> int:
    """The number of resamples a user asked for (0: no bootstrap); XresError if negative."""
    if n < 0:
        raise XresError(
            f"{option} is the number of bootstrap resamples, 0 (none) or more, "
            f"e.g. {option} {DEFAULT_RESAMPLES}; got {n}"
        )
    return int(n)


def area_weights(n_thresholds: int = len(THRESHOLDS), upto: int = AREA_THRESHOLDS) -> np.ndarray:
    """Trapezoid weights (n_thresholds,) so that ``curve @ w`` is the area over 1..``upto``."""
    w = np.zeros(n_thresholds)
    w[:upto] = 1.0
    w[0] = w[upto - 1] = 0.5
    return w


def curves_array(
    rows: Sequence[PairRow], pairs: Sequence[str], resolutions: Sequence[int]
) -> np.ndarray:
    """Per-pair MMA curves (len(pairs), len(resolutions), 10) from ``ok`` rows.

    Raises:
        ValueError: a (resolution, pair) has no ``ok`` row.
    """
    index = {p: i for i, p in enumerate(pairs)}
    slot = {int(r): j for j, r in enumerate(resolutions)}
    out = np.full((len(pairs), len(resolutions), len(THRESHOLDS)), np.nan)
    for r in rows:
        if r.status == "ok" and r.pair in index and int(r.resolution) in slot:
            out[index[r.pair], slot[int(r.resolution)]] = pair_mma(r.correct, r.n_matches)
    if np.isnan(out).any():
        p, j = np.argwhere(np.isnan(out[..., 0]))[0]
        raise ValueError(
            f"pair {pairs[p]} has no ok row at {resolutions[j]} px; only "
            f"comparable resolutions can be bootstrapped"
        )
    return out


def resample_counts(n: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(resamples, n) multinomial counts: how often each of ``n`` items is drawn when ``n``
    indices are drawn with replacement, one row per resample."""
    draws = rng.integers(0, n, size=(resamples, n)) + n * np.arange(resamples)[:, None]
    return np.bincount(draws.ravel(), minlength=resamples * n).reshape(resamples, n)


def _order_stat(sorted_values: np.ndarray, q: float) -> np.ndarray:
    """The ``inverted_cdf`` q-quantile along axis 0: the ceil(q x B)-th smallest value."""
    b = sorted_values.shape[0]
    k = min(b, max(1, math.ceil(round(q * b, 9))))
    return sorted_values[k - 1]


def paired_bootstrap(
    curves: np.ndarray,
    splits: Sequence[str],
    resolutions: Sequence[int],
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
    x: int | None = None,
) -> Bootstrap:
    """Paired, split-stratified bootstrap of the areas (see the module docstring).

    Args:
        curves: (pairs, resolutions, thresholds) per-pair MMA curves (thresholds 1..10 px).
        splits: (pairs,) ``"i"`` or ``"v"`` per pair.
        resolutions: increasing resolutions of axis 1.
        resamples: number of bootstrap resamples (>= 1).
        seed: seed of ``numpy.random.default_rng``.
        x: the resolution the differences are taken from [default: the largest overall
            area of the data, ties to the smaller].
    """
    curves = np.asarray(curves, dtype=np.float64)
    splits = np.asarray(splits)
    res = tuple(int(r) for r in resolutions)
    if curves.ndim != 3 or curves.shape[:2] != (len(splits), len(res)) or not len(res):
        raise ValueError(
            f"curves must be (pairs, resolutions, thresholds) with "
            f"{len(splits)} pairs and {len(res)} resolutions, got {curves.shape}"
        )
    if list(res) != sorted(set(res)):
        raise ValueError(f"resolutions must be increasing, got {list(res)}")
    if resamples < 1:
        raise ValueError(f"resamples must be at least 1, got {resamples}")
    if not len(splits) or not set(splits.tolist()) <= set(SPLIT_ORDER):
        raise ValueError(f"splits must be 'i' or 'v', one per pair, got {sorted(set(splits))}")
    per_pair = curves @ area_weights(curves.shape[2])  # (P, R)
    # centred on the first pair, so pairs that are all alike give exactly zero width
    centre = per_pair[0]
    centred = per_pair - centre
    rng = np.random.default_rng(seed)
    sums, counts = {}, {}
    for split in SPLIT_ORDER:
        members = np.flatnonzero(splits == split)
        counts[split] = len(members)
        if len(members):
            weights = resample_counts(len(members), resamples, rng).astype(np.float64)
            sums[split] = weights @ centred[members]  # (B, R)
    areas = {s: centre + sums[s] / counts[s] for s in sums}
    areas["overall"] = centre + sum(sums.values()) / sum(counts.values())
    tail = (1 - LEVEL) / 2
    interval = {}
    for split in (*SPLIT_ORDER, "overall"):
        if split not in areas:
            interval[split] = np.full((len(res), 2), np.nan)
            continue
        ordered = np.sort(areas[split], axis=0)
        interval[split] = np.stack(
            [_order_stat(ordered, tail), _order_stat(ordered, 1 - tail)], axis=1
        )
    overall = np.round(areas["overall"], TIE_DECIMALS)
    p_best = np.bincount(np.argmax(overall, axis=1), minlength=len(res)) / resamples
    if x is None:
        full = np.round(per_pair.mean(axis=0), TIE_DECIMALS)
        x = res[int(np.argmax(full))]
    if int(x) not in res:
        raise ValueError(f"X = {x} is not one of the resolutions {list(res)}")
    diff = overall[:, [res.index(int(x))]] - overall  # (B, R)
    below = np.count_nonzero(diff <= 0, axis=0)
    needed = math.ceil(round(ALPHA * resamples, 9))
    as_good = below >= needed
    return Bootstrap(
        resolutions=res,
        resamples=int(resamples),
        seed=int(seed),
        n_pairs=counts,
        interval=interval,
        p_best=p_best,
        x=int(x),
        p_not_below=below / resamples,
        diff_q05=_order_stat(np.sort(diff, axis=0), ALPHA),
        as_good=as_good,
        cheapest=res[int(np.flatnonzero(as_good)[0])],
    )
