"""Dense SIFT as VLFeat's ``vl_phow(I, 'sizes', 8, 'step', 4)`` computes it, and RootSIFT.

Two backends give descriptors on the same grid of centres:

- ``vlfeat``: VLFeat 0.9.21's C library (Debian ``libvlfeat1``, ``libvl.so.1``) through
  ctypes: the very code behind ``vl_phow``. ``vl_phow`` for one size s smooths the image
  with ``vl_imsmooth`` (sigma ``sqrt((s / 6)^2 - 1 / 4)``), runs ``vl_dsift`` with bins of
  s px, 4 x 4 bins of 8 orientations, the flat-window approximation (``'fast'``), window
  size 1.5, the given step over the whole image, keeps the descriptors as uint8
  (``min(512 d, 255)``, truncated) and zeroes those whose gradient norm is below the
  contrast threshold 0.005. The same is done here, in the same order.
- ``opencv``: OpenCV's SIFT descriptor (``cv2.SIFT.compute``) at the same centres with
  angle 0 and ``KeyPoint.size = s / 1.5`` (OpenCV's bin width is ``3 * size / 2``, so 8-px
  bins need size 16/3). It differs from VLFeat's: a Gaussian weighting window over the
  whole patch instead of VLFeat's flat one, its own smoothing (its pyramid's first layer,
  sigma 1.6, instead of 4/3), an 8-bit input (the normalised image is mapped to
  ``128 + 32 x``, clipped), float output without VLFeat's uint8 truncation, and no
  contrast threshold. Used where libvlfeat is not installed.

Conventions: images are float (H, W) arrays, row = y; centres are (x, y) 0-based pixels
(VLFeat's MATLAB frames are these + 1). Descriptors are in the VLFeat C library's bin order
(spatial bins rows outer, 8 orientations inner); OpenCV's orientations run the other way and
are reordered to match (found by correlating the two backends' dimensions: each OpenCV
dimension correlates 0.98 on average with the VLFeat one it is mapped to). MATLAB's
``vl_dsift`` transposes the layout; distances between two images' descriptors do not
depend on the order.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache

import numpy as np

BACKENDS = ("auto", "vlfeat", "opencv")
BIN_SIZE = 8
STEP = 4
MAGNIF = 6.0
WINDOW_SIZE = 1.5
CONTRAST_THRESHOLD = 0.005
_LIBRARY_NAMES = ("libvl.so.1", "libvl.so", "libvl.so.0.9.21")
# OpenCV dimension of each VLFeat dimension: same spatial bins, orientation t <-> -t mod 8
OPENCV_TO_VLFEAT = (np.arange(16)[:, None] * 8 + (-np.arange(8)) % 8).ravel()


# -- VLFeat through ctypes -----------------------------------------------------------------
class _Keypoint(ctypes.Structure):
    _fields_ = [
        ("x", ctypes.c_double),
        ("y", ctypes.c_double),
        ("s", ctypes.c_double),
        ("norm", ctypes.c_double),
    ]


class _Geometry(ctypes.Structure):
    _fields_ = [
        ("numBinT", ctypes.c_int),
        ("numBinX", ctypes.c_int),
        ("numBinY", ctypes.c_int),
        ("binSizeX", ctypes.c_int),
        ("binSizeY", ctypes.c_int),
    ]


class _DsiftFilter(ctypes.Structure):
    """``VlDsiftFilter`` of VLFeat 0.9.21's ``vl/dsift.h`` (its setters are inline, so the
    fields are set here and ``_vl_dsift_update_buffers`` is called, as they do)."""

    _fields_ = [
        ("imWidth", ctypes.c_int),
        ("imHeight", ctypes.c_int),
        ("stepX", ctypes.c_int),
        ("stepY", ctypes.c_int),
        ("boundMinX", ctypes.c_int),
        ("boundMinY", ctypes.c_int),
        ("boundMaxX", ctypes.c_int),
        ("boundMaxY", ctypes.c_int),
        ("geom", _Geometry),
        ("useFlatWindow", ctypes.c_int),
        ("windowSize", ctypes.c_double),
        ("numFrames", ctypes.c_int),
        ("descrSize", ctypes.c_int),
        ("frames", ctypes.POINTER(_Keypoint)),
        ("descrs", ctypes.POINTER(ctypes.c_float)),
    ]


@lru_cache(maxsize=1)
def _libvl():
    """The VLFeat library, or None when it is not installed."""
    names = list(_LIBRARY_NAMES)
    found = ctypes.util.find_library("vl")
    if found:
        names.insert(0, found)
    for name in names:
        try:
            lib = ctypes.CDLL(name)
            lib.vl_dsift_new_basic.restype = ctypes.POINTER(_DsiftFilter)
            lib.vl_dsift_new_basic.argtypes = [ctypes.c_int] * 4
            lib._vl_dsift_update_buffers.argtypes = [ctypes.POINTER(_DsiftFilter)]
            lib.vl_dsift_process.argtypes = [
                ctypes.POINTER(_DsiftFilter),
                ctypes.POINTER(ctypes.c_float),
            ]
            lib.vl_dsift_delete.argtypes = [ctypes.POINTER(_DsiftFilter)]
            lib.vl_imsmooth_f.argtypes = [
                ctypes.POINTER(ctypes.c_float),
                ctypes.c_size_t,
                ctypes.POINTER(ctypes.c_float),
                ctypes.c_size_t,
                ctypes.c_size_t,
                ctypes.c_size_t,
                ctypes.c_double,
                ctypes.c_double,
            ]
            lib.vl_get_version_string.restype = ctypes.c_char_p
            return lib
        except (OSError, AttributeError):
            continue
    return None


def vlfeat_version() -> str | None:
    """VLFeat's version string (``0.9.21``), or None when the library is not installed."""
    lib = _libvl()
    return None if lib is None else lib.vl_get_version_string().decode()


def resolve_backend(backend: str = "auto") -> str:
    """``vlfeat`` or ``opencv``: ``auto`` is VLFeat when installed, else OpenCV.

    Raises:
        ValueError: an unknown backend, or ``vlfeat`` without the library.
    """
    if backend not in BACKENDS:
        raise ValueError(
            f"dense SIFT backend must be one of {', '.join(BACKENDS)}, got {backend!r}"
        )
    if backend == "auto":
        return "vlfeat" if _libvl() is not None else "opencv"
    if backend == "vlfeat" and _libvl() is None:
        raise ValueError(
            "dense SIFT backend vlfeat needs VLFeat's library (libvl.so.1; on "
            "Debian/Ubuntu: apt-get install libvlfeat1); or use --dsift opencv"
        )
    return backend


def _as_float_ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_float))


def _vlfeat_phow(image: np.ndarray, size: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    lib = _libvl()
    img = np.ascontiguousarray(image, dtype=np.float32)
    H, W = img.shape
    sigma = float(np.sqrt((size / MAGNIF) ** 2 - 0.25))
    smooth = np.empty_like(img)
    lib.vl_imsmooth_f(_as_float_ptr(smooth), W, _as_float_ptr(img), W, H, W, sigma, sigma)
    f = lib.vl_dsift_new_basic(W, H, step, size)
    if not f:
        raise MemoryError("vl_dsift_new_basic returned NULL")
    try:
        f.contents.useFlatWindow = 1
        f.contents.windowSize = WINDOW_SIZE
        lib._vl_dsift_update_buffers(f)
        lib.vl_dsift_process(f, _as_float_ptr(smooth))
        n, dim = f.contents.numFrames, f.contents.descrSize
        if n == 0:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        kp = np.ctypeslib.as_array(f.contents.frames, shape=(n,))
        frames = np.stack([kp["x"], kp["y"]], axis=1).astype(np.float64)
        norm = np.array(kp["norm"], dtype=np.float64)
        desc = np.ctypeslib.as_array(f.contents.descrs, shape=(n, dim)).copy()
    finally:
        lib.vl_dsift_delete(f)
    desc = np.minimum(512.0 * desc, 255.0).astype(np.uint8).astype(np.float32)
    desc[norm < CONTRAST_THRESHOLD] = 0
    return frames, desc


def grid_centres(width: int, height: int, size: int = BIN_SIZE, step: int = STEP) -> np.ndarray:
    """(N, 2) x y centres of ``vl_dsift``'s frames over a whole ``width`` x ``height``
    image: 4 x 4 bins of ``size`` px span ``3 size + 1`` pixel centres, the first frame
    starts at pixel 0, every ``step`` px, rows outer (VLFeat's order)."""
    span = 3 * size  # frame size - 1
    xs = np.arange(0, width - span, step) + span / 2.0
    ys = np.arange(0, height - span, step) + span / 2.0
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def _opencv_phow(image: np.ndarray, size: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    H, W = image.shape
    centres = grid_centres(W, H, size, step)
    if centres.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    u8 = np.clip(np.rint(128.0 + 32.0 * np.asarray(image, np.float64)), 0, 255).astype(np.uint8)
    keypoints = [cv2.KeyPoint(float(x), float(y), size / 1.5, 0.0) for x, y in centres]
    out_kp, desc = cv2.SIFT_create().compute(u8, keypoints)
    if desc is None or len(out_kp) != len(keypoints):
        raise RuntimeError(
            f"OpenCV SIFT kept {0 if desc is None else len(out_kp)} of "
            f"{len(keypoints)} grid keypoints"
        )
    return centres, desc[:, OPENCV_TO_VLFEAT].astype(np.float32)


def dense_sift(
    image: np.ndarray, size: int = BIN_SIZE, step: int = STEP, backend: str = "auto"
) -> tuple[np.ndarray, np.ndarray]:
    """``vl_phow(image, 'sizes', size, 'step', step)`` (grey, one size).

    Args:
        image: (H, W) float grey image.
        backend: ``vlfeat``, ``opencv`` or ``auto`` (see :func:`resolve_backend`).

    Returns:
        centres (N, 2) x y 0-based, and descriptors (N, 128) float32 (not RootSIFT).
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"dense_sift takes a grey (H, W) image, got shape {image.shape}")
    if resolve_backend(backend) == "vlfeat":
        return _vlfeat_phow(image, int(size), int(step))
    return _opencv_phow(image, int(size), int(step))


def rootsift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise each descriptor, then the square root (a zero one stays 0)."""
    d = np.asarray(desc, dtype=np.float64)
    total = d.sum(axis=1, keepdims=True)
    return np.sqrt(np.divide(d, total, out=np.zeros_like(d), where=total > 0))
