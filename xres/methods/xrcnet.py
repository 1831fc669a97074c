"""XRCNet behind the method interface: a checkpoint, a device (or several), and the matcher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from xres.methods.base import Matches
from xres.model.checkpoint import LoadedCheckpoint, load_checkpoint
from xres.model.matcher import extract_features, match_pair
from xres.model.resize import resized_shape, to_network_input
from xres.model.workspace import Workspace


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
        self._kept = None  # (key, ImageFeatures) of the last image matched with reuse_A
        # the whole coarse correlation's buffer, kept from one pair to the next
        self._workspace = Workspace()

    # match(..., reuse_A=KEY) keeps image A's features for the next pair with the same KEY
    reuses_features = True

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

    def prepare_inputs(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int) -> dict:
        """The CPU-side work of a match, done ahead (a sweep's loader thread): the device
        plan and both network inputs, made on the backbone's device as ``match`` would."""
        placement = self.placement_for(image_A, image_B, resolution)
        device = placement.device("backbone") if placement is not None else self.device
        return {
            "placement": placement,
            "inputs": (
                to_network_input(image_A, resolution, device),
                to_network_input(image_B, resolution, device),
            ),
        }

    @property
    def held_bytes(self) -> int:
        """Bytes kept between pairs for the next match (the coarse correlation's buffer):
        resident before a pair starts, and part of its peak memory."""
        return self._workspace.nbytes

    def forget_features(self) -> None:
        """Drop the features kept for ``reuse_A`` and the coarse correlation's buffer (the
        end of a sweep's resolution, an out-of-memory pair's included: the next resolution
        needs a larger buffer)."""
        self._kept = None
        self._workspace.release()

    def match(
        self,
        image_A: np.ndarray,
        image_B: np.ndarray,
        resolution: int,
        top: int,
        reuse_A=None,
        prepared: dict | None = None,
    ) -> Matches:
        """Matches in native pixels. ``reuse_A``: a key naming image A (its path): the
        features of the last image A matched with the same key and resolution are used
        again instead of running the backbone on it (same matches). ``prepared``: what
        :meth:`prepare_inputs` returned for these images."""
        prepared = prepared or {}
        placement = (
            prepared["placement"]
            if "placement" in prepared
            else self.placement_for(image_A, image_B, resolution)
        )
        self.last_timings = {}
        features_A = features_B = None  # None: match_pair runs the backbone on the image
        if reuse_A is not None or "inputs" in prepared:
            features_A, features_B = self._features(
                *prepared.get("inputs", (image_A, image_B)), resolution, placement, reuse_A
            )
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
            features_A=features_A,
            features_B=features_B,
            workspace=self._workspace,
        )
        self.last_placement = placement
        return result.to_native()

    def _features(self, x_A, x_B, resolution: int, placement, reuse_A):
        """Both images' features (A's kept ones where ``reuse_A`` names the last A), timed
        into ``last_timings["backbone"]`` (match_pair adds what is still running on CUDA)."""
        import time

        device = placement.device("backbone") if placement is not None else self.device
        start = time.perf_counter()
        self.model.FeatureExtraction.to(device)
        key = (reuse_A, int(resolution), str(device))
        if reuse_A is not None and self._kept is not None and self._kept[0] == key:
            features_A = self._kept[1]
        else:
            self._kept = None  # freed before the next image's features are made
            features_A = extract_features(self.model, x_A, resolution, device, self.path)
            if reuse_A is not None:
                self._kept = (key, features_A)
        features_B = extract_features(self.model, x_B, resolution, device, self.path)
        self.last_timings["backbone"] = time.perf_counter() - start
        return features_A, features_B
