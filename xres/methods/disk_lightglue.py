"""DISK features matched by LightGlue (kornia.feature.DISK, kornia.feature.LightGlue), as an
xres method (``--method disk-lightglue``, ``pip install 'xres[kornia]'``).

Resolution rule: the longer side is ``resolution``, each side floored to a multiple of 16
(DISK's U-Net), bilinear, RGB in [0, 1]. Keypoint budget: DISK keeps at most
``max_keypoints`` (2048, LightGlue's usual budget) of its heatmap maxima per image (NMS window
5, score above 0), and LightGlue matches them (its filter threshold 0.1, adaptive depth and
width as released). DISK's keypoints are integer pixels, centres at integers; they go back to
native pixels with :func:`xres.methods.kornia_common.to_native`. Matches are ranked by
LightGlue's matching score, the ``top`` kept, best first.

Weights: ``--weights FILE``, a torch file ``{"disk": ..., "lightglue": ...}`` (DISK's state
dict, or its release's ``{"extractor": ...}``, and LightGlue's ``disk_lightglue.pth`` as
released: the old ``self_attn.N`` / ``cross_attn.N`` names are read as kornia's
``transformers.N.*``); without it random weights (seed 0). The sha256 of the file is in the
run's identity.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xres.errors import XresError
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

MULTIPLE = 16
MAX_KEYPOINTS = 2048
DESCRIPTOR_DIM = 128  # DISK's descriptors; LightGlue's "disk" input_dim
FILTER_THRESHOLD = 0.1  # LightGlue's released match threshold


def lightglue_names(state: dict, n_layers: int) -> dict:
    """LightGlue's released key names (``self_attn.N.``, ``cross_attn.N.``) as kornia's
    (``transformers.N.self_attn.``, ...); other keys unchanged."""
    renamed = {}
    for key, value in state.items():
        for kind in ("self_attn", "cross_attn"):
            for i in range(n_layers):
                old = f"{kind}.{i}."
                if key.startswith(old):
                    key = f"transformers.{i}.{kind}." + key[len(old) :]
                    break
        renamed[key] = value
    return renamed


class DiskLightGlueMethod:
    """kornia DISK + LightGlue; see the module docstring."""

    name = "disk-lightglue"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str = "cpu",
        max_keypoints: int = MAX_KEYPOINTS,
        filter_threshold: float = FILTER_THRESHOLD,
        **_,
    ):
        import torch

        kornia = import_kornia()
        feature = kornia.feature
        self.kornia_version = kornia.__version__
        self.device = str(device)
        self.max_keypoints = int(max_keypoints)
        self.disk = seeded(lambda: feature.DISK(desc_dim=DESCRIPTOR_DIM))
        # features=None: no download; the "disk" configuration is its input_dim
        self.glue = seeded(
            lambda: feature.LightGlue(
                features=None, input_dim=DESCRIPTOR_DIM, filter_threshold=float(filter_threshold)
            )
        )
        self.weights_sha256 = None
        if checkpoint is not None:
            path = Path(checkpoint)
            obj, self.weights_sha256 = load_weights(path)
            if not {"disk", "lightglue"} <= set(obj):
                raise XresError(
                    f"{path} must hold {{'disk': ..., 'lightglue': ...}} (see the "
                    f"README, kornia methods); it has {', '.join(map(str, obj))}"
                )
            disk = obj["disk"].get("extractor", obj["disk"])
            fit(self.disk, disk, path, "kornia's DISK ('disk')")
            glue = lightglue_names(obj["lightglue"], self.glue.conf.n_layers)
            # buffers derived from the config (confidence_thresholds) may be absent from the
            # released file: the model's own are the same numbers
            for key, buffer in self.glue.named_buffers():
                glue.setdefault(key, buffer)
            fit(self.glue, glue, path, "kornia's LightGlue ('lightglue')")
        dev = torch.device(self.device)
        self.disk.eval().to(dev)
        self.glue.eval().to(dev)

    def describe(self) -> dict:
        c = self.glue.conf
        return {
            "method": self.name,
            "kornia": self.kornia_version,
            "weights_sha256": self.weights_sha256,
            "weights": "file" if self.weights_sha256 else f"random (seed {RANDOM_SEED})",
            "resize": f"longer side = resolution, each side floored to a multiple of "
            f"{MULTIPLE}, bilinear, RGB",
            "max_keypoints": self.max_keypoints,
            "nms_window": 5,
            "lightglue": {
                "filter_threshold": c.filter_threshold,
                "depth_confidence": c.depth_confidence,
                "width_confidence": c.width_confidence,
                "n_layers": c.n_layers,
            },
            "score": "LightGlue matching score",
        }

    def _features(self, image: np.ndarray, resolution: int):
        import torch

        shape = resized_shape(*image.shape[:2], resolution, MULTIPLE)
        with torch.inference_mode():
            (feats,) = self.disk(
                to_tensor(image, shape, self.device, grey=False),
                n=self.max_keypoints,
                window_size=5,
                score_threshold=0.0,
            )
        return feats, shape

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int) -> Matches:
        import torch

        (fa, shape_A), (fb, shape_B) = (self._features(im, resolution) for im in (image_A, image_B))
        empty = Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        if fa.keypoints.shape[0] == 0 or fb.keypoints.shape[0] == 0:
            return empty

        def side(f, shape):
            size = torch.tensor([[shape[1], shape[0]]], device=f.keypoints.device)
            return {
                "keypoints": f.keypoints[None],
                "descriptors": f.descriptors[None],
                "image_size": size,
            }

        with torch.inference_mode():
            out = self.glue({"image0": side(fa, shape_A), "image1": side(fb, shape_B)})
        pairs = out["matches"][0].cpu().numpy()
        scores = out["scores"][0].double().cpu().numpy()
        if len(pairs) == 0:
            return empty
        order = np.argsort(-scores, kind="stable")[:top]
        kp_A = fa.keypoints.double().cpu().numpy()[pairs[order, 0]]
        kp_B = fb.keypoints.double().cpu().numpy()[pairs[order, 1]]
        return Matches(
            to_native(kp_A, image_A.shape[:2], shape_A),
            to_native(kp_B, image_B.shape[:2], shape_B),
            scores[order],
        )
