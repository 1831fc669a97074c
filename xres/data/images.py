"""Reading images as uint8 RGB arrays (H, W, 3); grayscale and RGBA are converted."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xres.errors import XresError


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 RGB (H, W, 3).

    Raises:
        FileNotFoundError: the file does not exist.
        XresError: the file is not an image OpenCV can decode.
    """
    import cv2

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image not found: {path}")
    if path.is_dir():
        raise XresError(f"expected an image file, got a folder: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise XresError(f"not a readable image: {path} (expected PNG, JPEG, PPM, ...)")
    return to_rgb(image, source=str(path))


def to_rgb(image: np.ndarray, source: str = "image") -> np.ndarray:
    """Convert an OpenCV-decoded array (BGR, BGRA, gray, 16-bit) to uint8 RGB."""
    import cv2

    if image.dtype == np.uint16:
        image = (image / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        raise XresError(f"unsupported pixel type {image.dtype} in {source}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise XresError(f"unsupported image shape {image.shape} in {source}")
