"""XRCNet behind the method interface: a checkpoint, a device, and the matcher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from xres.methods.base import Matches
from xres.model.checkpoint import LoadedCheckpoint, load_checkpoint
from xres.model.matcher import match_pair


class XRCNetMethod:
    name = "xrcnet"

    def __init__(self, checkpoint: str | Path, device: str | torch.device = "cpu",
                 config: str | Path | None = None, selection: str = "partial"):
        from xres.devices import parse_device

        self.device = parse_device(device)
        self.loaded: LoadedCheckpoint = load_checkpoint(checkpoint, config)
        self.model = self.loaded.model.to(self.device)
        if self.device.type == "cuda" and self.model.NeighConsensus is not None:
            self.model.NeighConsensus.half()  # fp16 correlation path, as the official code
        self.selection = selection

    def describe(self) -> dict:
        return {"method": self.name, "checkpoint": str(self.loaded.path),
                "checkpoint_sha256": self.loaded.sha256, "config": self.loaded.config.to_dict(),
                "selection": self.selection,
                "precision": "fp16 correlation" if self.device.type == "cuda" else "fp32"}

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int,
              top: int) -> Matches:
        result = match_pair(self.model, image_A, image_B, resolution, top, self.selection,
                            self.device)
        return result.to_native()
