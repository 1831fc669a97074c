"""XRCNet behind the method interface: a checkpoint, a device (or several), and the matcher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from xres.methods.base import Matches
from xres.model.checkpoint import LoadedCheckpoint, load_checkpoint
from xres.model.matcher import match_pair
from xres.model.resize import resized_shape


class XRCNetMethod:
    """XRCNet matching.

    Args:
        checkpoint: official or xres checkpoint file.
        device: one device (``cpu``, ``cuda:0``, ``auto``) when ``devices`` is not given.
        devices: ``cuda:0,cuda:1,...``: the stages (backbone, coarse, fine) are placed on these
            by an automatic plan from each device's free memory, per resolution.
        memory_budget: bytes of 4D correlation the coarse stage may hold (default: 40% of the
            coarse device's free memory).
        path: ``fast`` (default) or ``dense`` (the straightforward reference). Same matches.
    """

    name = "xrcnet"

    def __init__(
        self,
        checkpoint: str | Path,
        device: str | torch.device = "cpu",
        config: str | Path | None = None,
        selection: str = "partial",
        devices: str | list | None = None,
        memory_budget: int | None = None,
        path: str = "fast",
    ):
        from xres.devices import half_correlation, parse_device, parse_slots

        if isinstance(devices, (list, tuple)):
            devices = ",".join(map(str, devices))
        self.slots = parse_slots(devices) if devices else None
        self.device = self.slots[0].device if self.slots else parse_device(device)
        self.loaded: LoadedCheckpoint = load_checkpoint(checkpoint, config)
        self.model = self.loaded.model.to(self.device)
        # one rule for one device and a split: fp16 correlation when every device is CUDA
        self.half = half_correlation(
            [s.device for s in self.slots] if self.slots else [self.device]
        )
        if self.half and self.model.NeighConsensus is not None:
            self.model.NeighConsensus.half()  # fp16 correlation path, as the official code
        self.selection = selection
        self.memory_budget = memory_budget
        self.path = path
        self.last_placement = None
        self.last_timings: dict = {}

    def describe(self) -> dict:
        """What defines the results (not the path or the device split: they give the same)."""
        precision = "fp16 correlation" if self.half else "fp32"
        return {
            "method": self.name,
            "checkpoint": str(self.loaded.path),
            "checkpoint_sha256": self.loaded.sha256,
            "config": self.loaded.config.to_dict(),
            "selection": self.selection,
            "precision": precision,
        }

    def placement_for(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int):
        from xres.devices import plan_placement, stage_memory

        if not self.slots:
            return None
        h, w = resized_shape(*image_A.shape[:2], resolution)
        hb, wb = resized_shape(*image_B.shape[:2], resolution)
        need = stage_memory(max(h, hb), max(w, wb))
        return plan_placement(self.slots, need)

    WARM_UP_PX = 256

    def warm_up(self) -> None:
        """One untimed match of a small fixed pair on this method's devices: the first call
        in a process pays for CUDA's context, cuBLAS/cuDNN handles and first-use kernel
        choices (``xres.eval.sweep`` calls it before the first timed pair)."""
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (self.WARM_UP_PX * 3 // 4, self.WARM_UP_PX, 3), dtype=np.uint8)
        placement = self.placement_for(image, image, self.WARM_UP_PX)
        match_pair(
            self.model,
            image,
            image[:, ::-1].copy(),
            self.WARM_UP_PX,
            10,
            self.selection,
            self.device,
            half=self.half,
            path=self.path,
            memory_budget=self.memory_budget,
            placement=placement,
        )

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int) -> Matches:
        placement = self.placement_for(image_A, image_B, resolution)
        self.last_timings = {}
        result = match_pair(
            self.model,
            image_A,
            image_B,
            resolution,
            top,
            self.selection,
            self.device,
            half=self.half,
            path=self.path,
            memory_budget=self.memory_budget,
            timings=self.last_timings,
            placement=placement,
        )
        self.last_placement = placement
        return result.to_native()
