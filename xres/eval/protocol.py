"""How matches are scaled back to native pixels: ``xres`` (default) or ``official``.

A method returns matches in native pixels with each axis scaled by its own ratio: x by
W / w and y by H / h (native W x H, resized w x h, see :mod:`xres.model.resize`). The official
HPatches script of XRCNet / DualRC-Net (``HPatches/eval_hpatches.py``) multiplies BOTH
coordinates of the resized matches by the height ratio H / h. When w / h differs from W / H
(each side of the resized image is floored to a multiple of 16), its x is off by
``x_resized * (H/h - W/w)``. ``--protocol official`` reproduces that: x of each image's
keypoints is multiplied by (H/h) / (W/w), which turns ``x_resized * W/w`` into
``x_resized * H/h`` exactly (XRCNet returns ``x_resized * W/w``; for SIFT, whose native
coordinates follow the pixel-centre convention, the same factor is applied to its native x).

A pair with no match: the official script divides 0 correct by 0 matches (NumPy gives NaN),
so one such pair makes the MMA of its split and the overall MMA NaN at that resolution.
xres counts the pair as MMA 0 (:mod:`xres.eval.metrics`). ``official`` reproduces the NaN too
(the resolution then has no area and cannot be X); with dense matchers (always ``top``
matches) the two never differ on this point.

Everything downstream (correct counts, the homography error, ``--save-matches``) uses the
matches after the protocol's scaling.
"""

from __future__ import annotations

import numpy as np

PROTOCOLS = ("xres", "official")
DEFAULT_PROTOCOL = "xres"


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    return protocol


def x_factor(native_hw: tuple[int, int], resolution: int) -> float:
    """(H/h) / (W/w): what ``official`` multiplies native x by (1.0 when the ratios agree)."""
    from xres.model.resize import resized_shape

    H, W = int(native_hw[0]), int(native_hw[1])
    h, w = resized_shape(H, W, resolution)
    return (H / h) / (W / w)


def apply_protocol(
    protocol: str, keypoints: np.ndarray, native_hw: tuple[int, int], resolution: int
) -> np.ndarray:
    """Keypoints (N, 2) of one image, native pixels per ``xres``, as ``protocol`` has them."""
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    if check_protocol(protocol) == "xres":
        return keypoints
    out = keypoints.copy()
    out[:, 0] *= x_factor(native_hw, resolution)
    return out


def max_x_shift(native_hw: tuple[int, int], resolution: int) -> tuple[float, float]:
    """(px, %) of the largest x difference between the protocols over an image (at its right
    edge, x_native = W): ``W * |(H/h) / (W/w) - 1|``."""
    W = int(native_hw[1])
    rel = abs(x_factor(native_hw, resolution) - 1.0)
    return W * rel, 100.0 * rel
