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


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(rows, columns) of a PPM/PGM, PNG or JPEG file from its header alone (the file is not
    decoded: a sweep's estimate sizes hundreds of images this way); None for another format,
    a header it cannot parse, or a file it cannot read."""
    try:
        with open(path, "rb") as f:
            head = f.read(64 * 1024)
    except OSError:
        return None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    if head[:2] in (b"P5", b"P6"):
        return _netpbm_size(head)
    if head[:2] == b"\xff\xd8":  # a large EXIF block can push the frame header further
        return _jpeg_size(head) or _jpeg_size(Path(path).read_bytes())
    return None


def _netpbm_size(head: bytes) -> tuple[int, int] | None:
    """Width and height are the first two numbers after the magic ('#' starts a comment)."""
    numbers: list[int] = []
    for line in head[2:].split(b"\n"):
        for token in line.split(b"#", 1)[0].split():
            if not token.isdigit():
                return None
            numbers.append(int(token))
            if len(numbers) == 2:
                return numbers[1], numbers[0]
    return None


# start-of-frame markers (baseline, progressive, ...): all of 0xC0-0xCF but DHT, JPG, DAC
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """Walk the marker segments to the first start-of-frame: height and width follow its
    precision byte. None where ``data`` ends first."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker in _JPEG_SOF:
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(
                data[i + 7 : i + 9], "big"
            )
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length field
            i += 2
        else:
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None
