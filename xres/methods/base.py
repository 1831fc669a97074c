"""The method interface: what a matcher must provide to run in ``xres sweep``.

A method is an object with:

- ``name``: short identifier stored in the run manifest (``"xrcnet"``, ``"sift"``).
- ``describe() -> dict``: JSON-serialisable settings that define its results (checkpoint hash,
  config, ...). A run refuses to resume with a method whose description differs.
- ``match(image_A, image_B, resolution, top) -> Matches``: images are uint8 RGB (H, W, 3)
  in native size; the method resizes them itself (longer side ``resolution``) and returns
  at most ``top`` matches in NATIVE pixels, best first.

Adding a matcher is one module that defines such a class and one line in ``build_method``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Matches:
    """Matches in native pixels, best first.

    Attributes:
        keypoints_A: (N, 2) float64, x y in image A.
        keypoints_B: (N, 2) float64, x y in image B.
        scores: (N,) float64, higher is better.
    """

    keypoints_A: np.ndarray
    keypoints_B: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def save_npz(self, path) -> None:
        """Write the export format of the official scripts, to exactly ``path`` (numpy
        would add ``.npz`` to a name without it)."""
        with open(path, "wb") as f:
            np.savez(f, keypoints_A=self.keypoints_A, keypoints_B=self.keypoints_B,
                     scores=self.scores)


class Method(Protocol):
    name: str

    def describe(self) -> dict: ...

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int,
              top: int) -> Matches: ...
