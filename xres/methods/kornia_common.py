"""What the kornia methods (:mod:`xres.methods.loftr`, :mod:`xres.methods.disk_lightglue`)
share: importing kornia, the resize to a side multiple, the weights file and its hash.

Weights come only from a local file (``--weights FILE``): kornia's own download is impossible
offline and unwanted in a benchmark. Without a file the networks are built with random
weights from a fixed seed (tests, smoke runs), which the run's identity says.
Coordinates: pixel centres at integers, in each stage's own image; :func:`to_native` maps a
resized image's pixels to the native image's.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from xres.errors import XresError

RANDOM_SEED = 0


def import_kornia():
    """The kornia module; XresError saying how to install it."""
    try:
        import kornia
    except ImportError:
        raise XresError("this method needs kornia: pip install 'xres[kornia]'") from None
    return kornia


def to_tensor(image: np.ndarray, shape: tuple[int, int], device: str, grey: bool):
    """uint8 RGB (H, W, 3) -> float (1, C, h, w) in [0, 1], bilinear to ``shape``."""
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None]
    t = F.interpolate(t.float() / 255.0, size=shape, mode="bilinear", align_corners=False)
    if grey:  # ITU-R 601 luma, as cv2 and kornia's rgb_to_grayscale
        t = 0.299 * t[:, 0:1] + 0.587 * t[:, 1:2] + 0.114 * t[:, 2:3]
    return t


def to_native(xy: np.ndarray, native: tuple[int, int], resized: tuple[int, int]) -> np.ndarray:
    """(N, 2) x y of the resized image -> native pixels (centres at integers in both):
    ``x_native = (x + 0.5) * W / w - 0.5``, y likewise with the heights."""
    (H, W), (h, w) = native, resized
    return (np.asarray(xy, np.float64).reshape(-1, 2) + 0.5) * np.array([W / w, H / h]) - 0.5


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_weights(path: str | Path) -> tuple[dict, str]:
    """(object stored in ``path``, its sha256), read with ``weights_only=True`` (no pickled
    code runs); XresError when it is missing or not a torch file."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not its own
        raise XresError(
            f"{path} is not a torch weights file ({type(exc).__name__}: "
            f"{' '.join(str(exc).split())[:160]})"
        ) from None
    if not isinstance(obj, dict):
        raise XresError(f"{path} holds a {type(obj).__name__}, not a dict of weights")
    return obj, sha256(path)


def fit(module, state_dict: dict, path: Path, what: str) -> None:
    """Load ``state_dict`` strictly into ``module``; XresError naming the keys that differ."""
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        first = " ".join(str(exc).split())[:240]
        raise XresError(f"{path} does not fit {what}: {first}") from None


def seeded(build):
    """``build()`` under torch's RNG seeded with RANDOM_SEED, the caller's RNG untouched."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(RANDOM_SEED)
        return build()
