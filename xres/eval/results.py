"""The numbers of a run, as ``xres report``, ``xres sweep`` and ``xres plot`` show them.

:func:`run_results` turns a run's rows and manifest into a JSON-able dict::

    {"resolutions": [per resolution: xres.eval.metrics.summarise, plus, with the bootstrap,
                     "area_ci" (split -> [lo, hi] or None), "p_best", "vs_x"
                     ({"p_not_below", "diff_q05", "as_good"}) on the comparable ones],
     "optimal": {"overall": X, "i": ..., "v": ...},     # comparable resolutions only
     "optimal_homography": {...}, "protocol": "xres" | "official",
     "pairs": {"expected", "i", "v", "source"},          # the selected pairs
     "complete": [...], "incomplete": [...],              # resolutions
     "common_pairs": None or {"n", "i", "v", "of", "resolutions", "left_out"},
     "bootstrap": None or {"resamples", "seed", "level", "alpha", "stratified_by", "pairs",
                           "resolutions", "x", "cheapest_as_good", "test"}}

X, the per-split bests and the bootstrap take only comparable resolutions: complete ones
(every selected pair ``ok``), or with ``common_pairs`` the resolutions that have every pair
that is ``ok`` at all resolutions with an ``ok`` pair (the areas are then over those pairs).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from xres.eval.bootstrap import (
    ALPHA,
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    LEVEL,
    curves_array,
    paired_bootstrap,
)
from xres.eval.completeness import common_pairs as find_common_pairs
from xres.eval.completeness import expected_pairs
from xres.eval.metrics import SPLITS, optimal_homography, optimal_resolution, summarise
from xres.store import PairRow

AS_GOOD_TEST = (
    f"one-sided paired bootstrap test: r is as good as X when the one-sided "
    f"{1 - ALPHA:.0%} bootstrap interval of area(X) - area(r) includes 0, i.e. its "
    f"{ALPHA:.0%} quantile is <= 0, i.e. area(X) - area(r) <= 0 in at least "
    f"{ALPHA:.0%} of the resamples"
)


def run_results(
    rows: Sequence[PairRow],
    manifest: Mapping,
    common_pairs: bool = False,
    bootstrap: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
) -> dict:
    """Summary, X, completeness and (``bootstrap`` > 0 resamples) the paired bootstrap."""
    rows = list(rows)
    expected, source = expected_pairs(manifest, rows)
    resolutions = [int(r) for r in manifest.get("resolutions") or ()]
    common = None
    over = None
    if common_pairs:
        over, constraining, left_out = find_common_pairs(rows, expected, resolutions)
        common = {
            "n": len(over),
            **_split_counts(over),
            "of": len(expected),
            "resolutions": constraining,
            "left_out": left_out,
        }
    protocol = str(manifest.get("protocol") or "xres")  # runs of an older xres: xres
    summary = summarise(rows, expected, resolutions, over, protocol)
    optimal = optimal_resolution(summary)
    results = {
        "resolutions": summary,
        "optimal": optimal,
        "optimal_homography": optimal_homography(summary),
        "protocol": protocol,
        "pairs": {"expected": len(expected), **_split_counts(expected), "source": source},
        "complete": [s["resolution"] for s in summary if s["complete"]],
        "incomplete": [s["resolution"] for s in summary if not s["complete"]],
        "common_pairs": common,
        "bootstrap": None,
    }
    # a NaN area (protocol official: a pair without matches) is never ranked, as in X
    ranked = [
        s["resolution"]
        for s in summary
        if s["comparable"] and s["n_used"] and s["area"]["overall"] == s["area"]["overall"]
    ]
    if bootstrap and ranked and optimal["overall"] is not None:
        pairs = over if over is not None else expected
        names = list(pairs)
        boot = paired_bootstrap(
            curves_array(rows, names, ranked),
            [pairs[p] for p in names],
            ranked,
            bootstrap,
            seed,
            x=optimal["overall"],
        )
        _attach(summary, boot)
        results["bootstrap"] = {
            "resamples": boot.resamples,
            "seed": boot.seed,
            "level": LEVEL,
            "alpha": ALPHA,
            "stratified_by": "split",
            "pairs": dict(boot.n_pairs),
            "resolutions": list(boot.resolutions),
            "x": boot.x,
            "cheapest_as_good": boot.cheapest,
            "test": AS_GOOD_TEST,
        }
    return results


def _split_counts(pairs: Mapping[str, str]) -> dict[str, int]:
    return {s: sum(v == s for v in pairs.values()) for s in ("i", "v")}


def _attach(summary: list[dict], boot) -> None:
    for s in summary:
        if s["resolution"] not in boot.resolutions:
            s.update(area_ci=None, p_best=None, vs_x=None)
            continue
        j = boot.at(s["resolution"])
        s["area_ci"] = {k: [float(v) for v in boot.interval[k][j]] for k in SPLITS}
        s["p_best"] = float(boot.p_best[j])
        s["vs_x"] = {
            "p_not_below": float(boot.p_not_below[j]),
            "diff_q05": float(boot.diff_q05[j]),
            "as_good": bool(boot.as_good[j]),
        }
