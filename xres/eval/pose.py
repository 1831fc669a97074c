"""Query poses from matches: lift cutout keypoints to 3D, then robust PnP.

Conventions: keypoints are (x, y) native pixels with pixel centres at integer coordinates;
3D points are in the floor's world frame; a pose is ``P = [R | t]`` (3, 4), world to camera
(x right, y down, z forward), so a world point X is seen at ``K (R X + t)``.

Query camera: :func:`xres.data.inloc.query_intrinsics` (a fact of the dataset, re-exported
here), a pinhole with focal length ``max(W, H) * 28 / 36`` px and principal point at the
image centre ``((W - 1) / 2, (H - 1) / 2)``.

PnP solver: PoseLib (``poselib``, Larsson and contributors), the solver library of the field
behind many visual-localisation pipelines. Both candidates install here as wheels and give
the same poses on exact data; PoseLib was chosen because it is small (about 4 MB, numpy its
only dependency; pycolmap 4.2 is about 135 MB, all of COLMAP, for one call), its
``estimate_absolute_pose`` is LO-RANSAC around a P3P minimal solver followed by robust
non-linear refinement on the inliers, and it takes a RANSAC seed, so a rerun gives the very
same pose (which resume and the tests rely on).

Two settings of each step (:mod:`xres.eval.inloc_sweep` picks them):

- lifting: ``nearest`` (the official rule, :func:`lift_keypoints_nearest`) or ``bilinear``
  (xres's own, :func:`lift_keypoints`);
- PnP: :data:`OFFICIAL_PNP` (the published pipeline's LO-RANSAC settings, mapped to PoseLib)
  or :data:`XRES_PNP` (xres's own, ``PnPOptions()``).

Normalised coordinates (the official match files): the official extraction writes a match's
coordinates divided by the image's size, ``x_norm = x / W``, where x is the matcher's
coordinate as it stands (XRCNet's ``(cell + 0.5) * stride``, scaled to the native image).
The official query rays are ``K^-1 [W x_norm, H y_norm, 1] = K^-1 [x, y, 1]`` with
``K = [f 0 W/2; 0 f H/2; 0 0 1]`` (:func:`official_query_intrinsics`), half a pixel from
:func:`query_intrinsics`'s principal point ``(W - 1) / 2`` (xres's pixel-centre convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xres.data.inloc import (  # the query camera is the dataset's; re-exported here
    FOCAL_FULL,
    FULL_WIDTH,
    query_intrinsics,
)
from xres.data.inloc import official_query_intrinsics as official_query_intrinsics


def bilinear_xyz(xyz: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample an XYZ map bilinearly at (x, y) points.

    A point is valid when it lies within the pixel centres (half a pixel of slack at the
    border is clamped) and every neighbour with non-zero weight has depth (finite XYZ).

    Args:
        xyz: (H, W, 3), NaN where there is no depth.
        points: (N, 2) x y in the pixels of ``xyz``.

    Returns:
        (N, 3) float64 points (NaN where invalid) and (N,) bool validity.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    H, W = xyz.shape[:2]
    x, y = points[:, 0], points[:, 1]
    inside = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    x = np.clip(x, 0, W - 1)
    y = np.clip(y, 0, H - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(H - 2, 0))
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    out = np.zeros((points.shape[0], 3))
    valid = inside.copy()
    for xi, yi, w in (
        (x0, y0, (1 - fx) * (1 - fy)),
        (x1, y0, fx * (1 - fy)),
        (x0, y1, (1 - fx) * fy),
        (x1, y1, fx * fy),
    ):
        v = xyz[yi, xi]
        used = w > 0
        valid &= ~used | np.all(np.isfinite(v), axis=1)
        out += np.where(used[:, None], w[:, None] * np.nan_to_num(v), 0.0)
    out[~valid] = np.nan
    return out, valid


def lift_keypoints(
    keypoints: np.ndarray,
    xyz: np.ndarray,
    P_after: np.ndarray,
    image_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cutout keypoints -> world points through XYZcut (bilinear) and the scan alignment.

    Args:
        keypoints: (N, 2) x y native pixels of the cutout image.
        xyz: the cutout's XYZcut (H, W, 3), scan frame.
        P_after: (4, 4) scan to world.
        image_size: (width, height) of the cutout image when it differs from XYZcut's.

    Returns:
        (M, 3) world points and (M,) indices of the keypoints they come from (those with
        depth).
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    H, W = xyz.shape[:2]
    if image_size is not None and tuple(image_size) != (W, H):
        scale = np.array([W / image_size[0], H / image_size[1]])
        kp = (kp + 0.5) * scale - 0.5
    pts, valid = bilinear_xyz(xyz, kp)
    idx = np.flatnonzero(valid)
    P_after = np.asarray(P_after, dtype=np.float64)
    world = pts[idx] @ P_after[:3, :3].T + P_after[:3, 3]
    return world, idx


def lift_keypoints_nearest(
    keypoints: np.ndarray,
    xyz: np.ndarray,
    P_after: np.ndarray,
    image_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The official lifting: cutout keypoints -> world points through XYZcut, nearest pixel.

    With ``x_norm = x / W_img`` (see the module docstring), the 1-based column is
    ``floor(W_xyz * x_norm)`` (row: the same with y and heights), a 0 set to 1, clamped to
    the map; no interpolation. When the sizes agree the point read is
    ``XYZcut[max(floor(y), 1) - 1, max(floor(x), 1) - 1]`` (0-based). Points with any NaN
    coordinate are dropped; then ``X' = P_after[:3, :3] X + P_after[:3, 3]``.

    Args:
        keypoints: (N, 2) x y native pixels of the cutout image.
        xyz: the cutout's XYZcut (H, W, 3), scan frame.
        P_after: (4, 4) scan to world.
        image_size: (width, height) of the cutout image [default: XYZcut's].

    Returns:
        (M, 3) world points and (M,) indices of the keypoints they come from.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    H, W = xyz.shape[:2]
    w_img, h_img = (W, H) if image_size is None else image_size
    col = np.floor(W * kp[:, 0] / w_img).astype(np.int64)
    row = np.floor(H * kp[:, 1] / h_img).astype(np.int64)
    col = np.clip(np.where(col == 0, 1, col), 1, W) - 1  # 1-based -> 0-based
    row = np.clip(np.where(row == 0, 1, row), 1, H) - 1
    pts = np.asarray(xyz[row, col], dtype=np.float64)
    idx = np.flatnonzero(np.all(np.isfinite(pts), axis=1))
    P_after = np.asarray(P_after, dtype=np.float64)
    world = pts[idx] @ P_after[:3, :3].T + P_after[:3, 3]
    return world, idx


@dataclass(frozen=True)
class PnPOptions:
    """Robust PnP settings.

    Attributes:
        max_error_full: inlier threshold in px at the full 4032-px query size, scaled with
            the image like the focal length (12 px = 1.9 px at 640).
        min_inliers: a pose with fewer inliers counts as not found.
        seed: RANSAC seed (same input, same pose).
        min_iterations, max_iterations: RANSAC iteration bounds.
        angle_deg: when set, the inlier threshold is this angle instead of
            ``max_error_full``: PoseLib measures the error on the image plane, so the angle
            becomes ``f tan(angle)`` px (exact on the optical axis; off-axis a pixel error e
            is an angle of about ``e cos^2(a) / f`` radially at angle a from the axis, so the
            test is up to cos^2 stricter there: 0.12 instead of 0.2 degrees in the corners
            of an InLoc query).
        success_prob: RANSAC confidence for the adaptive iteration count.
        trials_mult: PoseLib's multiplier of that adaptive count (1: the textbook count).
        min_matches: fewer 2D-3D matches give no pose without trying.
        loss: PoseLib loss of the final refinement on the inliers (``TRIVIAL``: least
            squares; ``CAUCHY`` with scale ``0.5 * threshold``: robust).
    """

    max_error_full: float = 12.0
    min_inliers: int = 12
    seed: int = 0
    min_iterations: int = 1000
    max_iterations: int = 100000
    angle_deg: float | None = None
    success_prob: float = 0.9999
    trials_mult: float = 3.0
    min_matches: int = 4
    loss: str = "CAUCHY"

    def threshold(self, width: int, height: int) -> float:
        """Inlier threshold in px of a ``width`` x ``height`` query."""
        if self.angle_deg is not None:
            f = FOCAL_FULL * max(width, height) / FULL_WIDTH
            return float(f * np.tan(np.radians(self.angle_deg)))
        return self.max_error_full * max(width, height) / FULL_WIDTH

    def describe(self) -> dict:
        """The settings as JSON values (part of a run's identity)."""
        from dataclasses import asdict

        return asdict(self)


# xres's own settings (the default of PnPOptions(), kept for the tests and old runs)
XRES_PNP = PnPOptions()
# the published pipeline (ht_lo_ransac_p3p): 0.2 degrees, at most 10000 iterations, shrunk
# adaptively to 95% confidence, no minimum; least-squares refinement on the inliers; a pose
# is NaN only with fewer than 3 matches or when no sample gives one
OFFICIAL_PNP = PnPOptions(
    angle_deg=0.2,
    min_inliers=1,
    min_iterations=0,
    max_iterations=10000,
    success_prob=0.95,
    trials_mult=1.0,
    min_matches=3,
    loss="TRIVIAL",
)


@dataclass
class PoseEstimate:
    """A PnP result. ``P`` is None when no pose was found; ``reason`` then says why."""

    P: np.ndarray | None
    num_inliers: int
    inliers: np.ndarray
    reason: str | None = None


def estimate_pose(
    points2d: np.ndarray,
    points3d: np.ndarray,
    width: int,
    height: int,
    options: PnPOptions = PnPOptions(),
    K: np.ndarray | None = None,
) -> PoseEstimate:
    """Robust absolute pose (LO-RANSAC P3P + refinement, PoseLib) of a query.

    Args:
        points2d: (N, 2) x y native query pixels.
        points3d: (N, 3) world points.
        width, height: native query size (sets K and the threshold).
        K: intrinsics; default :func:`query_intrinsics`.
    """
    import poselib

    p2 = np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2)
    p3 = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3)
    n = p2.shape[0]
    none = np.zeros(n, dtype=bool)
    if n != p3.shape[0]:
        raise ValueError(f"{n} 2D points but {p3.shape[0]} 3D points")
    if n < options.min_matches:
        return PoseEstimate(
            None, 0, none, f"{n} 2D-3D matches; PnP needs at least {options.min_matches}"
        )
    K = query_intrinsics(width, height) if K is None else np.asarray(K, dtype=np.float64)
    camera = {
        "model": "PINHOLE",
        "width": int(width),
        "height": int(height),
        "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
    }
    thr = options.threshold(width, height)
    ransac = {
        "max_reproj_error": thr,
        "seed": options.seed,
        "min_iterations": options.min_iterations,
        "max_iterations": options.max_iterations,
        "success_prob": options.success_prob,
        "dyn_num_trials_mult": options.trials_mult,
    }
    bundle = {"loss_type": options.loss, "loss_scale": 0.5 * thr}
    pose, info = poselib.estimate_absolute_pose(p2, p3, camera, ransac, bundle)
    inliers = np.asarray(info.get("inliers", none), dtype=bool).reshape(-1)
    if inliers.shape[0] != n:
        inliers = none
    count = int(inliers.sum())
    P = np.hstack(
        [np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64).reshape(3, 1)]
    )
    if count < options.min_inliers or not np.all(np.isfinite(P)):
        return PoseEstimate(
            None,
            count,
            inliers,
            f"{count} PnP inliers of {n}; at least {options.min_inliers} needed",
        )
    return PoseEstimate(P, count, inliers)


def camera_centre(P: np.ndarray) -> np.ndarray:
    """C = -R' t of a pose [R | t]."""
    P = np.asarray(P, dtype=np.float64)
    return -P[:, :3].T @ P[:, 3]


def project(P: np.ndarray, K: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of world points (N, 3) seen by camera ``K [R | t]``."""
    cam = np.asarray(points, dtype=np.float64) @ P[:, :3].T + P[:, 3]
    uv = cam @ np.asarray(K, dtype=np.float64).T
    return uv[:, :2] / uv[:, 2:3]
