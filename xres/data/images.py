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
    try:
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except cv2.error as exc:  # e.g. a header claiming more than CV_IO_MAX_IMAGE_PIXELS
        if "insufficient memory" in str(exc).lower():
            raise MemoryError(f"out of memory decoding {path}") from None
        why = (
            "its header claims more pixels than OpenCV's limit CV_IO_MAX_IMAGE_PIXELS"
            if "CV_IO_MAX_IMAGE_PIXELS" in str(exc)
            else _cv_reason(exc)
        )
        raise XresError(f"not a readable image: {path} ({why})") from None
    if image is None:
        raise XresError(f"not a readable image: {path} (expected PNG, JPEG, PPM, ...)")
    return to_rgb(image, source=str(path))


def _cv_reason(exc: BaseException) -> str:
    """The useful part of an OpenCV error: its ``error: (-N:...) ...`` text, one line."""
    text = " ".join(str(exc).split())
    return text.split(" error: ", 1)[-1][:200]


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
