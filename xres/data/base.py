"""The dataset interface the sweep runs on: a dataset is a list of image pairs with a
ground-truth homography each.

- :class:`Pair`: ``name`` like ``v_abc/1-2``, ``split`` ``'i'`` (illumination) or ``'v'``
  (viewpoint), ``path_A`` (image 1), ``path_B`` (image k), ``homography`` (a path to a 3x3
  text file or an array) mapping image-1 pixels to image-k pixels. ``pair.load()`` reads
  both images (uint8 RGB) and the homography; a missing or corrupt file raises
  FileNotFoundError / XresError, which the sweep records as a failed pair with the reason.
- :class:`Dataset`: ``name``, ``pairs()``, ``fingerprint()`` (a hash that changes when the
  selected files change: stored in the run manifest so a resume on other data is refused),
  ``info()`` (JSON-able description for the manifest), ``notes`` (messages for the user) and
  ``content_files()`` (the files whose content the run fingerprints).

A new dataset is one module with a ``Dataset`` subclass, plus one line in ``DATASETS``.
"""

from __future__ import annotations

import hashlib
import importlib
from abc import ABC, abstractmethod
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xres.data.images import read_image
from xres.errors import XresError

# dataset name -> "module:factory"; the factory takes keyword options and returns a Dataset
DATASETS = {
    "hpatches": "xres.data.hpatches:HPatches",
    "synthetic": "xres.data.synthetic:open_synthetic",
}


@dataclass(frozen=True)
class Pair:
    """Image 1 of a sequence against image k; ``homography`` maps image-1 to image-k pixels."""

    name: str
    split: str
    path_A: Path
    path_B: Path
    homography: Path | np.ndarray = field(compare=False)

    @property
    def sequence(self) -> str:
        return self.name.split("/")[0]

    def load(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image_A, image_B, H): uint8 RGB (H, W, 3) twice and a (3, 3) float64 homography."""
        H = (
            read_homography(self.homography)
            if isinstance(self.homography, (str, Path))
            else check_homography(np.asarray(self.homography, dtype=np.float64), "array")
        )
        return read_image(self.path_A), read_image(self.path_B), H


def image_1_key(pair) -> str:
    """What names a pair's image 1: its path, or for a pair without one its own name. The
    sweep computes an image's features once per key (``eval.sweep``) and the cost estimate
    counts one backbone pass per key (``eval.estimate``)."""
    path = getattr(pair, "path_A", None)
    return f"path:{path}" if path is not None else f"pair:{pair.name}"


def read_homography(path: str | Path) -> np.ndarray:
    """Read a 3x3 homography text file (HPatches ``H_1_k``: 3 lines of 3 numbers)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"homography file not found: {path}")
    try:
        H = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise XresError(
            f"corrupt homography file {path}: {exc} (expected 3 lines of 3 numbers)"
        ) from None
    return check_homography(H, str(path))


def check_homography(H: np.ndarray, source: str) -> np.ndarray:
    if H.shape != (3, 3):
        raise XresError(f"corrupt homography {source}: shape {H.shape}, expected 3x3")
    if not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise XresError(f"corrupt homography {source}: not finite or singular")
    return H


class Dataset(ABC):
    """A set of pairs with ground-truth homographies."""

    name: str = "dataset"

    def __init__(self) -> None:
        self.notes: list[str] = []

    @abstractmethod
    def pairs(self) -> list[Pair]: ...

    @abstractmethod
    def fingerprint(self) -> str: ...

    def info(self) -> dict:
        return {"name": self.name}

    def content_files(self) -> tuple[Path, list[Path]] | None:
        """(root, files) whose content a run records so a resume on changed files is
        refused (:meth:`xres.store.RunStore.check_files`); None: not tracked."""
        return None


def fingerprint_files(root: Path, files: Iterable[Path], extra: str = "") -> str:
    """sha256 (16 hex) of the relative names and sizes of ``files`` (missing ones as -1)."""
    h = hashlib.sha256(extra.encode())
    for f in sorted(files):
        size = f.stat().st_size if f.exists() else -1
        h.update(f"{f.relative_to(root).as_posix()}\t{size}\n".encode())
    return h.hexdigest()[:16]


def open_dataset(name: str, **options: Any) -> Dataset:
    """Build a dataset by name (``hpatches``, ``synthetic``) with its keyword options."""
    if name not in DATASETS:
        raise XresError(f"unknown dataset {name!r}; expected one of {', '.join(DATASETS)}")
    module, factory = DATASETS[name].split(":")
    return getattr(importlib.import_module(module), factory)(**options)
