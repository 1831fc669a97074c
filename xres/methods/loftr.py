"""LoFTR (kornia.feature.LoFTR), detector-free dense matching, as an xres method (``--method
loftr``, ``pip install 'xres[kornia]'``).

Resolution rule: the longer side is ``resolution`` and each side is floored to a multiple of
8 (the coarse stride; the reference implementation needs it), bilinear, grey (ITU-R 601).
kornia returns the keypoints in the reference implementation's frame (pixel centre at
``x + 0.5``); they are moved to centres at integers, then to native pixels
(:func:`xres.methods.kornia_common.to_native`). Matches are ranked by LoFTR's confidence
(the coarse dual-softmax score, above its threshold 0.2), the ``top`` kept, best first.

Weights: ``--weights FILE``, kornia's ``loftr_outdoor.ckpt`` (a dict with ``state_dict``) or
a plain state dict; without it random weights (seed 0). The file's sha256 is in the run's
identity, not its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xres.methods.base import Matches
from xres.methods.kornia_common import (
    RANDOM_SEED,
    fit,
    import_kornia,
    load_weights,
    seeded,
    to_native,
    to_tensor,
)
from xres.model.resize import resized_shape

MULTIPLE = 8
THRESHOLD = 0.2  # kornia's default coarse threshold (the pretrained models' config)


class LoFTRMethod:
    """kornia LoFTR; see the module docstring."""

    name = "loftr"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str = "cpu",
        threshold: float = THRESHOLD,
        **_,
    ):
        import copy

        import torch

        kornia = import_kornia()
        from kornia.feature.loftr.loftr import default_cfg

        self.kornia_version = kornia.__version__
        self.device = str(device)
        self.threshold = float(threshold)
        config = copy.deepcopy(default_cfg)
        config["match_coarse"]["thr"] = self.threshold
        self.model = seeded(lambda: kornia.feature.LoFTR(pretrained=None, config=config))
        self.weights_sha256 = None
        if checkpoint is not None:
            obj, self.weights_sha256 = load_weights(checkpoint)
            state = obj.get("state_dict", obj)
            fit(self.model, state, Path(checkpoint), "kornia's LoFTR")
        self.model.eval().to(torch.device(self.device))

    def describe(self) -> dict:
        return {
            "method": self.name,
            "kornia": self.kornia_version,
            "weights_sha256": self.weights_sha256,
            "weights": "file" if self.weights_sha256 else f"random (seed {RANDOM_SEED})",
            "resize": f"longer side = resolution, each side floored to a multiple of "
            f"{MULTIPLE}, bilinear, grey",
            "coarse_threshold": self.threshold,
            "score": "LoFTR confidence",
            "keypoint_frame": "kornia LoFTR output - 0.5 (pixel centres at integers)",
        }

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int) -> Matches:
        import torch

        shapes = [resized_shape(*im.shape[:2], resolution, MULTIPLE) for im in (image_A, image_B)]
        batch = {
            "image0": to_tensor(image_A, shapes[0], self.device, grey=True),
            "image1": to_tensor(image_B, shapes[1], self.device, grey=True),
        }
        with torch.inference_mode():
            out = self.model(batch)
        kp_A = out["keypoints0"].double().cpu().numpy() - 0.5
        kp_B = out["keypoints1"].double().cpu().numpy() - 0.5
        scores = out["confidence"].double().cpu().numpy()
        order = np.argsort(-scores, kind="stable")[:top]
        return Matches(
            to_native(kp_A[order], image_A.shape[:2], shapes[0]),
            to_native(kp_B[order], image_B.shape[:2], shapes[1]),
            scores[order],
        )
