"""The one result every matcher returns: matches of two images in native pixels.

It sits at the bottom of the layers (numpy only), so the model, the methods and a dataset's own
matcher (:class:`xres.data.inloc_synth.SceneMatcher`) return the same type without importing
each other; :mod:`xres.methods.base` re-exports it beside the method interface.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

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

    def save_npz(self, path: str | os.PathLike) -> None:
        """Write the export format of the official scripts, to exactly ``path`` (numpy
        would add ``.npz`` to a name without it)."""
        with open(path, "wb") as f:
            np.savez(
                f, keypoints_A=self.keypoints_A, keypoints_B=self.keypoints_B, scores=self.scores
            )
