"""HPatches mean matching accuracy (MMA), as in the official XRCNet / D2-Net evaluation.

- Per pair: image-1 keypoints are projected through the ground-truth homography ``H_1_k``
  and compared with the matched image-k keypoints, in native pixels; a match is correct at
  threshold t when its error is <= t (t = 1..10 px). Per-pair MMA = correct / n (0 when the
  pair has no matches, which still counts in the mean; under ``--protocol official`` NaN,
  as the official script's 0 / 0, see :mod:`xres.eval.protocol`).
- MMA curve = mean of the per-pair MMA over the pairs of a split (``i`` illumination, ``v``
  viewpoint) or over all pairs (``overall``).
- Area = trapezoidal integral of the MMA curve over thresholds 1..6 with unit spacing
  (maximum 5), per split.

All functions are pure (arrays in, arrays/dicts out).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from xres.store import PairRow

THRESHOLDS = np.arange(1, 11)
AREA_THRESHOLDS = 6  # thresholds 1..6
SPLITS = ("i", "v", "overall")


def project(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Apply homography ``H`` (3, 3) to ``points`` (N, 2) x y; returns (N, 2)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    ones = np.ones((points.shape[0], 1))
    p = np.hstack([points, ones]) @ np.asarray(H, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):  # horizon points -> inf / nan
        return p[:, :2] / p[:, 2:3]


def reprojection_errors(
    keypoints_A: np.ndarray, keypoints_B: np.ndarray, H: np.ndarray
) -> np.ndarray:
    """Distances (N,) between ``H``-projected ``keypoints_A`` and ``keypoints_B`` (pixels)."""
    kB = np.asarray(keypoints_B, dtype=np.float64).reshape(-1, 2)
    return np.linalg.norm(project(keypoints_A, H) - kB, axis=1)


def correct_counts(
    keypoints_A: np.ndarray,
    keypoints_B: np.ndarray,
    H: np.ndarray,
    thresholds: Sequence[int] = THRESHOLDS,
) -> list[int]:
    """Number of matches with error <= t for each threshold t (default 1..10 px).

    A match whose projection is not finite (point on the homography's horizon) is wrong.
    """
    err = reprojection_errors(keypoints_A, keypoints_B, H)
    err = np.where(np.isfinite(err), err, np.inf)
    return [int(np.count_nonzero(err <= t)) for t in thresholds]


def pair_mma(correct: Sequence[int], n_matches: int, protocol: str = "xres") -> np.ndarray:
    """Per-pair MMA at each threshold: correct / n; when n == 0 zeros (``xres``) or NaNs
    (``official``: the official script's 0 / 0)."""
    correct = np.asarray(correct, dtype=np.float64)
    if n_matches > 0:
        return correct / n_matches
    return np.full_like(correct, np.nan) if protocol == "official" else np.zeros_like(correct)


def mma_curves(
    pairs: Iterable[tuple[str, Sequence[int], int]], protocol: str = "xres"
) -> dict[str, np.ndarray]:
    """MMA curves from ``(split, correct, n_matches)`` per pair.

    Returns ``{"i", "v", "overall"}`` -> (10,) arrays; a split without pairs gives NaNs.
    """
    per = {"i": [], "v": []}
    for split, correct, n in pairs:
        per[split].append(pair_mma(correct, n, protocol))
    everything = per["i"] + per["v"]
    out = {}
    for key, values in (("i", per["i"]), ("v", per["v"]), ("overall", everything)):
        out[key] = np.mean(values, axis=0) if values else np.full(len(THRESHOLDS), np.nan)
    return out


def trapezoid(y: Sequence[float], x: Sequence[float] | None = None, dx: float = 1.0) -> float:
    """Trapezoidal integral: ``np.trapezoid`` (NumPy >= 2.0), ``np.trapz`` before it."""
    integrate = getattr(np, "trapezoid", None) or np.trapz
    return float(integrate(np.asarray(y, dtype=np.float64), x=x, dx=dx))


def area(curve: Sequence[float], upto: int = AREA_THRESHOLDS) -> float:
    """Trapezoidal area of an MMA curve over thresholds 1..``upto`` (unit spacing)."""
    curve = np.asarray(curve, dtype=np.float64)
    return trapezoid(curve[:upto], dx=1.0)


def areas(curves: dict[str, np.ndarray]) -> dict[str, float]:
    return {k: area(v) for k, v in curves.items()}


def summarise(
    rows: Iterable[PairRow],
    expected: Mapping[str, str] | None = None,
    resolutions: Iterable[int] = (),
    over: Mapping[str, str] | None = None,
    protocol: str = "xres",
) -> list[dict]:
    """Per-resolution summary of store rows (:class:`xres.store.PairRow`).

    Args:
        expected: the selected pairs (name -> split) every resolution should have
            (:func:`xres.eval.completeness.expected_pairs`); None: the pairs of ``rows``.
        resolutions: resolutions listed even when they have no row (a sweep killed before
            them).
        over: compute the MMA over these pairs only (``--common-pairs``); None: over the
            ``ok`` expected pairs.

    Pairs that failed or ran out of memory are left out of the MMA (they are counted in
    ``n_failed`` / ``n_oom``); with no pair to average the curves are NaN. A resolution is
    ``complete`` when every expected pair has an ``ok`` row, and ``comparable`` (it takes
    part in X, the per-split bests and the bootstrap) when it is complete, or, with
    ``over``, when every one of those pairs is ``ok`` there.

    Returns a list sorted by resolution of dicts with keys ``resolution``, ``mma``
    (split -> list of 10), ``area`` (split -> float), ``n_pairs`` (rows stored), ``n_ok``,
    ``n_failed``, ``n_oom``, ``n_expected``, ``n_missing`` (expected pairs without a row),
    ``n_used`` (pairs the MMA is over), ``complete``, ``comparable``, ``seconds_per_pair``
    (mean over ok pairs), ``peak_mem_bytes`` (max, or None), ``mean_matches``,
    ``n_no_match`` (used pairs without a match), ``homography`` (:func:`homography_summary`,
    over the used pairs). ``protocol``: how a pair without matches counts (:func:`pair_mma`).
    """
    rows = list(rows)
    if expected is None:
        expected = {r.pair: r.split for r in rows}
    use = expected if over is None else over
    by_res: dict[int, list] = {int(r): [] for r in resolutions}
    for row in rows:
        by_res.setdefault(int(row.resolution), []).append(row)
    summary = []
    for res in sorted(by_res):
        group = by_res[res]
        ok = [r for r in group if r.status == "ok"]
        ok_names = {r.pair for r in ok}
        used = [r for r in ok if r.pair in use]
        complete = bool(expected) and all(p in ok_names for p in expected)
        comparable = complete if over is None else bool(over) and all(p in ok_names for p in over)
        stored = {r.pair for r in group}
        curves = mma_curves(((r.split, r.correct, r.n_matches) for r in used), protocol)
        mems = [r.peak_mem_bytes for r in ok if r.peak_mem_bytes is not None]
        summary.append(
            {
                "resolution": res,
                "mma": {k: [float(x) for x in v] for k, v in curves.items()},
                "area": {k: area(v) for k, v in curves.items()},
                "n_pairs": len(group),
                "n_ok": len(ok),
                "n_failed": sum(r.status == "failed" for r in group),
                "n_oom": sum(r.status == "oom" for r in group),
                "n_expected": len(expected),
                "n_missing": sum(p not in stored for p in expected),
                "n_used": len(used),
                "complete": complete,
                "comparable": comparable,
                "seconds_per_pair": float(np.mean([r.seconds for r in ok])) if ok else None,
                "peak_mem_bytes": int(max(mems)) if mems else None,
                "mean_matches": float(np.mean([r.n_matches for r in ok])) if ok else None,
                "n_no_match": sum(r.n_matches == 0 for r in used),
                "homography": homography_summary(used),
            }
        )
    return summary


def homography_summary(ok_rows: Iterable[PairRow]) -> dict | None:
    """Homography accuracy of one resolution's ok rows (:mod:`xres.eval.homography`).

    Returns None when a row has no ``h_error`` (made before xres computed it), else
    ``{"thresholds_px": [1, 3, 5], "n_pairs", "n_failed"`` (infinite error), ``"within"``
    and ``"auc"``: split -> list of 3 (NaN for a split without pairs)``}``.
    """
    from xres.eval.homography import HOMOGRAPHY_THRESHOLDS, error_auc, fraction_within

    ok_rows = list(ok_rows)
    if not ok_rows or any(r.h_error is None for r in ok_rows):
        return None
    errors = {
        "i": [r.h_error for r in ok_rows if r.split == "i"],
        "v": [r.h_error for r in ok_rows if r.split == "v"],
    }
    errors["overall"] = errors["i"] + errors["v"]
    return {
        "thresholds_px": list(HOMOGRAPHY_THRESHOLDS),
        "n_pairs": len(ok_rows),
        "n_failed": sum(not np.isfinite(r.h_error) for r in ok_rows),
        "within": {k: fraction_within(v) for k, v in errors.items()},
        "auc": {k: error_auc(v) for k, v in errors.items()},
    }


def optimal_homography(summary: list[dict]) -> dict[str, int | None]:
    """Resolution with the largest homography AUC at 3 px (overall and per split); ties go to
    the smaller resolution; resolutions without the metric or with a NaN AUC are ignored, and
    so are those marked ``comparable: False`` (incomplete ones, as for the MMA's X)."""
    from xres.eval.homography import HOMOGRAPHY_THRESHOLDS, X_THRESHOLD

    k = HOMOGRAPHY_THRESHOLDS.index(X_THRESHOLD)
    best: dict[str, int | None] = {}
    for split in SPLITS:
        cands = [
            (s["homography"]["auc"][split][k], s["resolution"])
            for s in summary
            if s.get("comparable", True)
            and s.get("homography")
            and s["homography"]["auc"][split][k] == s["homography"]["auc"][split][k]
        ]
        best[split] = max(cands, key=lambda c: (c[0], -c[1]))[1] if cands else None
    return best


def optimal_resolution(summary: list[dict]) -> dict[str, int | None]:
    """Resolution with the largest area: ``overall`` (the optimal X), and per split.

    Only comparable resolutions take part (``comparable`` in :func:`summarise`; a summary
    without that key counts as comparable). Ties go to the smaller resolution; resolutions
    whose area is NaN are ignored.
    """
    best: dict[str, int | None] = {}
    for split in SPLITS:
        cands = [
            (s["area"][split], s["resolution"])
            for s in summary
            if s.get("comparable", True) and s["area"][split] == s["area"][split]
        ]  # not NaN
        best[split] = max(cands, key=lambda c: (c[0], -c[1]))[1] if cands else None
    return best
