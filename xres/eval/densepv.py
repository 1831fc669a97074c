"""Dense pose verification (DensePV, InLoc): how well a pose explains the query image.

For a candidate pose of the query, the scan's point cloud (world frame) is rendered into the
query camera at 1/8 of the query's size and compared with the query by dense SIFT
(:mod:`xres.eval.dsift`); the score is ``1 / median`` of the descriptor distances. The
official pipeline's rules (``shared/reference/inloc/README.md``), step by step:

1. query: resized by 1/8 like MATLAB's ``imresize`` (bicubic, antialiased; output
   ``ceil(size / 8)``), then ``rgb2gray``; camera ``f / 8``, principal point at the
   resized image's centre ``(W / 2, H / 2)`` in continuous coordinates (pixel areas: pixel
   i spans [i, i + 1));
2. rendering: points projected with ``K [R | t]``; kept when ``z > 0`` and
   ``0 <= u < W``, ``0 <= v < H``; pixel ``(floor(v), floor(u))``; a z-buffer keeps the
   nearest point; the valid mask is the pixels that received one;
3. both images normalised over the valid mask (minus the mean, divided by the standard
   deviation (N - 1) of the valid pixels), invalid pixels set to 0;
4. dense SIFT (bins of 8 px, step 4) on both, RootSIFT, descriptors kept where the synthetic
   image is valid at the descriptor's centre; score ``1 / median`` of the Euclidean
   distances of the kept pairs; 0 for no pose or no valid pixel (or no kept descriptor).

The official code in-paints the synthetic image's holes (``inpaint_nans``) before step 3;
step 3 then sets every hole to 0, so the in-painted values never reach the descriptors and
xres leaves the in-painting out.
"""

from __future__ import annotations

import math

import numpy as np

from xres.eval.dsift import dense_sift, rootsift
from xres.eval.pose import FOCAL_FULL, FULL_WIDTH

SCALE = 1.0 / 8.0
# MATLAB rgb2gray: the luminance row of inv([1 0.956 0.621; 1 -0.272 -0.647; 1 -1.106 1.703])
RGB2GRAY = np.array([0.298936021293775, 0.587043074451121, 0.114020904255103])


# -- the query's side --------------------------------------------------------------------
def _cubic(x: np.ndarray) -> np.ndarray:
    ax = np.abs(x)
    ax2, ax3 = ax * ax, ax * ax * ax
    return (1.5 * ax3 - 2.5 * ax2 + 1) * (ax <= 1) + (-0.5 * ax3 + 2.5 * ax2 - 4 * ax + 2) * (
        (ax > 1) & (ax <= 2)
    )


def _contributions(n_in: int, n_out: int, scale: float):
    """(n_out, n_in) sparse weights of MATLAB ``imresize``'s bicubic kernel along one axis."""
    import scipy.sparse

    width = 4.0
    if scale < 1:  # antialiasing: the kernel stretched by 1 / scale
        width /= scale

        def h(x):
            return scale * _cubic(scale * x)
    else:
        h = _cubic
    u = np.arange(1, n_out + 1) / scale + 0.5 * (1 - 1 / scale)
    left = np.floor(u - width / 2)
    taps = int(math.ceil(width)) + 2
    idx = left[:, None] + np.arange(taps)[None, :]
    w = h(u[:, None] - idx)
    w /= w.sum(axis=1, keepdims=True)
    mirror = np.concatenate([np.arange(n_in), np.arange(n_in)[::-1]])  # symmetric padding
    idx = mirror[(idx.astype(np.int64) - 1) % (2 * n_in)]
    # duplicates (mirrored taps) are summed by the conversion
    return scipy.sparse.coo_matrix(
        (w.ravel(), (np.repeat(np.arange(n_out), taps), idx.ravel())), shape=(n_out, n_in)
    ).tocsr()


def imresize(image: np.ndarray, scale: float = SCALE) -> np.ndarray:
    """MATLAB ``imresize(image, scale)`` (bicubic, antialiased when shrinking).

    Output ``ceil(scale * size)``; rows first, then columns; a uint8 image is rounded back
    to uint8 after each pass (as MATLAB does), others stay float64.
    """
    a = np.asarray(image)
    H, W = a.shape[:2]
    out_h, out_w = int(math.ceil(scale * H)), int(math.ceil(scale * W))
    rows = _contributions(H, out_h, scale)
    cols = _contributions(W, out_w, scale)
    is_u8 = a.dtype == np.uint8

    def finish(x):
        return np.clip(np.rint(x), 0, 255) if is_u8 else x

    C = a.reshape(H, W, -1).shape[2]
    flat = a.reshape(H, W * C).astype(np.float64)
    tmp = finish(rows @ flat).reshape(out_h, W, C)  # along y
    out = finish(cols @ tmp.transpose(1, 0, 2).reshape(W, out_h * C))  # along x
    out = out.reshape(out_w, out_h, C).transpose(1, 0, 2)
    out = out.reshape((out_h, out_w) + a.shape[2:])
    return out.astype(np.uint8) if is_u8 else out


def rgb2gray(rgb: np.ndarray) -> np.ndarray:
    """MATLAB ``rgb2gray``: uint8 in, rounded uint8 out; float in, float out."""
    a = np.asarray(rgb)
    grey = a.astype(np.float64) @ RGB2GRAY
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8) if a.dtype == np.uint8 else grey


def small_query(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(grey (h, w) float64, K (3, 3)) of a query image at 1/8: what DensePV compares."""
    H, W = image.shape[:2]
    small = imresize(image, SCALE)
    grey = rgb2gray(small) if small.ndim == 3 else small
    h, w = grey.shape
    f = FOCAL_FULL * max(W, H) / FULL_WIDTH * SCALE
    K = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    return grey.astype(np.float64), K


# -- the synthetic side ------------------------------------------------------------------
def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``points @ R.T + t`` (N, 3), in the points' dtype, as three fused column sums: a
    (N, 3) x (3, 3) BLAS product is tens of times slower here (threads for nine numbers)."""
    pts = np.asarray(points)
    R, t = np.asarray(R, dtype=pts.dtype), np.asarray(t, dtype=pts.dtype).ravel()
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    return np.stack([x * R[i, 0] + y * R[i, 1] + z * R[i, 2] + t[i] for i in range(3)], axis=1)


def render_points(
    points: np.ndarray, values: np.ndarray, P: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered point rendering (step 2 of the module docstring).

    Args:
        points: (N, 3) world points.
        values: (N,) or (N, C) per-point values (grey or colour).
        P: (3, 4) world to camera; K: (3, 3) with the principal point in continuous
            coordinates.

    Returns:
        image (H, W) or (H, W, C) float64, NaN where no point landed, and the valid mask.
    """
    pts = np.asarray(points)
    vals = np.asarray(values, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    cam = transform(pts, P[:, :3], P[:, 3])
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * cam[:, 0] / z + K[0, 1] * cam[:, 1] / z + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    keep = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx = np.flatnonzero(keep)
    lin = np.floor(v[idx]).astype(np.int64) * width + np.floor(u[idx]).astype(np.int64)
    order = np.lexsort((z[idx], lin))  # by pixel, nearest first within a pixel
    lin_sorted = lin[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = lin_sorted[1:] != lin_sorted[:-1]
    chosen = idx[order[first]]
    shape = (height, width) + vals.shape[1:]
    image = np.full((height * width,) + vals.shape[1:], np.nan)
    image[lin_sorted[first]] = vals[chosen]
    valid = np.zeros(height * width, dtype=bool)
    valid[lin_sorted[first]] = True
    return image.reshape(shape), valid.reshape(height, width)


def normalise(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(image - mean) / std`` over ``valid`` (std with N - 1), 0 outside ``valid``."""
    img = np.asarray(image, dtype=np.float64)
    out = np.zeros_like(img)
    vals = img[valid]
    if vals.size == 0:
        return out
    std = vals.std(ddof=1) if vals.size > 1 else 0.0
    out[valid] = (vals - vals.mean()) / (std if std > 0 else 1.0)
    return out


def densepv_score(
    query_grey: np.ndarray, synth: np.ndarray, valid: np.ndarray, backend: str = "auto"
) -> float:
    """DensePV's score of one rendering (steps 3 and 4 of the module docstring).

    Args:
        query_grey: (h, w) the query at 1/8, grey.
        synth: (h, w) the rendered grey image (anything where not ``valid``).
        valid: (h, w) pixels that received a point.
        backend: dense SIFT backend (:func:`xres.eval.dsift.resolve_backend`).

    Returns:
        ``1 / median`` distance (inf when it is 0), 0 when nothing valid is left.
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != np.shape(query_grey) or valid.shape != np.shape(synth):
        raise ValueError(
            f"query {np.shape(query_grey)}, synthetic {np.shape(synth)} and "
            f"mask {valid.shape} must have one shape"
        )
    if not valid.any():
        return 0.0
    centres, dq = dense_sift(normalise(query_grey, valid), backend=backend)
    _, ds = dense_sift(normalise(synth, valid), backend=backend)
    if centres.shape[0] == 0:
        return 0.0
    at = valid[centres[:, 1].astype(np.int64), centres[:, 0].astype(np.int64)]
    if not at.any():
        return 0.0
    dist = np.linalg.norm(rootsift(dq[at]) - rootsift(ds[at]), axis=1)
    med = float(np.median(dist))
    return math.inf if med == 0 else 1.0 / med


def pose_score(
    query_grey: np.ndarray,
    K: np.ndarray,
    points: np.ndarray,
    grey: np.ndarray,
    P: np.ndarray | None,
    backend: str = "auto",
) -> float:
    """The DensePV score of pose ``P`` (None or NaN: 0) against world ``points`` with
    per-point ``grey`` values."""
    if P is None or not np.all(np.isfinite(P)):
        return 0.0
    h, w = query_grey.shape
    synth, valid = render_points(points, grey, P, K, w, h)
    return densepv_score(query_grey, synth, valid, backend)
