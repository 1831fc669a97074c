"""Homography estimation accuracy: a second HPatches metric beside MMA.

Per pair: a homography is estimated from the matches (image 1 -> image k, native pixels)
with OpenCV's RANSAC at the fixed settings of ``RANSAC``; its error is the mean distance, in
native pixels of image k, between the four corners of image 1, (0, 0), (W, 0), (W, H) and
(0, H), mapped by the estimate and by the ground truth (glue-factory's corner error). Fewer
than 4 matches, a RANSAC that finds no homography, or an estimate that sends a corner to
infinity count as a failure with an infinite error: such a pair is never within a threshold.

Per resolution (and split): the fraction of pairs whose error is <= 1 / 3 / 5 px, and the
AUC of the cumulative error curve up to 1 / 3 / 5 px, normalised by the threshold (1.0: every
pair exact), as glue-factory reports it: the curve goes through (0, 0) and (e_k, k / n) for
the sorted errors e_1 <= ... <= e_n, linear between these points and flat from the last error
below t up to t; its trapezoidal area over [0, t] divided by t.

All functions are pure (arrays in, floats out).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xres.eval.metrics import project, trapezoid

# OpenCV cv2.findHomography(method=cv2.RANSAC); the threshold is in native px of image k
RANSAC = {
    "estimator": "cv2.findHomography RANSAC",
    "reproj_threshold_px": 3.0,
    "max_iters": 10000,
    "confidence": 0.999,
    "corners": "(0,0) (W,0) (W,H) (0,H) of image 1, mean distance in image k",
}
MIN_MATCHES = 4
HOMOGRAPHY_THRESHOLDS = (1, 3, 5)
X_THRESHOLD = 3  # the homography X: the resolution of the largest overall AUC@3 px


def image_corners(width: int, height: int) -> np.ndarray:
    return np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float64)


def corner_error(H_est: np.ndarray, H_gt: np.ndarray, width: int, height: int) -> float:
    """Mean corner distance (px) of image 1's corners mapped by ``H_est`` and ``H_gt``."""
    corners = image_corners(width, height)
    d = np.linalg.norm(project(corners, H_est) - project(corners, H_gt), axis=1)
    value = float(np.mean(d))
    return value if np.isfinite(value) else float("inf")


def estimate_homography(keypoints_A: np.ndarray, keypoints_B: np.ndarray) -> np.ndarray | None:
    """RANSAC homography A -> B (``RANSAC`` settings), None when it cannot be estimated."""
    import cv2

    kA = np.asarray(keypoints_A, dtype=np.float64).reshape(-1, 2)
    kB = np.asarray(keypoints_B, dtype=np.float64).reshape(-1, 2)
    keep = np.isfinite(kA).all(axis=1) & np.isfinite(kB).all(axis=1)
    kA, kB = kA[keep], kB[keep]
    if len(kA) < MIN_MATCHES:
        return None
    try:
        H, _ = cv2.findHomography(
            kA,
            kB,
            cv2.RANSAC,
            RANSAC["reproj_threshold_px"],
            maxIters=RANSAC["max_iters"],
            confidence=RANSAC["confidence"],
        )
    except cv2.error:  # degenerate input (e.g. all points equal)
        return None
    if H is None or H.shape != (3, 3) or not np.isfinite(H).all():
        return None
    return H


def homography_error(
    keypoints_A: np.ndarray, keypoints_B: np.ndarray, H_gt: np.ndarray, width: int, height: int
) -> float:
    """Corner error (px) of the homography estimated from the matches; inf on failure.

    ``width``, ``height``: native size of image 1 (A).
    """
    H = estimate_homography(keypoints_A, keypoints_B)
    if H is None:
        return float("inf")
    return corner_error(H, H_gt, width, height)


def fraction_within(
    errors: Sequence[float], thresholds: Sequence[float] = HOMOGRAPHY_THRESHOLDS
) -> list[float]:
    """Fraction of the pairs with error <= t, per threshold (NaN when there is no pair)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return [float("nan")] * len(thresholds)
    return [float(np.mean(e <= t)) for t in thresholds]


def error_auc(
    errors: Sequence[float], thresholds: Sequence[float] = HOMOGRAPHY_THRESHOLDS
) -> list[float]:
    """Normalised area under the cumulative error curve up to each threshold (see module)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    if e.size == 0:
        return [float("nan")] * len(thresholds)
    recall = np.arange(1, e.size + 1) / e.size
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = int(np.searchsorted(e, t))  # points with error < t
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(trapezoid(r, x) / t))
    return out
