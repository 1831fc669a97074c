"""OpenCV SIFT with mutual nearest neighbours: a baseline that needs no checkpoint.

Both images are resized like the network's input (longer side ``resolution``, each side
floored to a multiple of 16), SIFT keypoints and descriptors are computed on the grey
images, descriptors are matched by mutual nearest neighbour (L2), and the ``top`` matches
with the best Lowe ratio score ``1 - d1/d2`` are returned, best first, in NATIVE pixels
(pixel-centre convention: ``x_native = (x_resized + 0.5) * W / w - 0.5``).
"""

from __future__ import annotations

import numpy as np

from xres.methods.base import Matches
from xres.model.resize import resized_shape


class SiftMethod:
    """SIFT + mutual nearest neighbours; see the module docstring."""

    name = "sift"

    def __init__(self, n_features: int = 0, contrast_threshold: float = 0.04):
        self.n_features = int(n_features)
        self.contrast_threshold = float(contrast_threshold)

    def describe(self) -> dict:
        import cv2

        return {
            "method": self.name,
            "opencv": cv2.__version__,
            "n_features": self.n_features,
            "contrast_threshold": self.contrast_threshold,
            "matching": "mutual NN (L2)",
            "score": "1 - d1/d2",
        }

    def _features(self, image: np.ndarray, resolution: int):
        import cv2

        height, width = image.shape[:2]
        h, w = resized_shape(height, width, resolution)
        interp = cv2.INTER_AREA if w < width else cv2.INTER_LINEAR
        grey = cv2.cvtColor(cv2.resize(image, (w, h), interpolation=interp), cv2.COLOR_RGB2GRAY)
        sift = cv2.SIFT_create(nfeatures=self.n_features, contrastThreshold=self.contrast_threshold)
        kps, desc = sift.detectAndCompute(grey, None)
        xy = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        xy = (xy + 0.5) * np.array([width / w, height / h]) - 0.5
        return xy, (desc if desc is not None else np.zeros((0, 128), np.float32))

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int) -> Matches:
        import cv2

        xy_A, d_A = self._features(image_A, resolution)
        xy_B, d_B = self._features(image_B, resolution)
        empty = Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        if len(d_A) < 2 or len(d_B) < 2:
            return empty
        bf = cv2.BFMatcher(cv2.NORM_L2)
        ab = bf.knnMatch(d_A, d_B, k=2)
        ba = bf.match(d_B, d_A)
        back = {m.queryIdx: m.trainIdx for m in ba}
        ia, ib, score = [], [], []
        for pair in ab:
            if len(pair) < 2:
                continue
            m, second = pair
            if back.get(m.trainIdx) == m.queryIdx:
                ia.append(m.queryIdx)
                ib.append(m.trainIdx)
                score.append(1.0 - m.distance / max(second.distance, 1e-12))
        if not ia:
            return empty
        order = np.argsort(-np.asarray(score), kind="stable")[:top]
        ia, ib = np.asarray(ia)[order], np.asarray(ib)[order]
        return Matches(xy_A[ia], xy_B[ib], np.asarray(score, dtype=np.float64)[order])
