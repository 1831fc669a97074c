"""Two images -> matches, with an XRCNet model: the whole forward path for one pair.

:func:`match_pair` reads as its five stages:

1. features: resize, backbone: fine (1/4) and coarse (1/16) features (:mod:`.features`);
2. coarse: the 4D correlation of the coarse features filtered by mutual matching (and
   learned consensus), whole (dense) or as tiled statistics (fast);
3. queries: the fine cells of A to match (:func:`.extract.select_queries`);
4. mutual: the DualRC re-weighted fine search both ways, mutual check, top-N
   (:func:`.extract.mutual_matches`);
5. native: resized pixels -> native pixels (:meth:`PairMatches.to_native`).

Stages 2 to 4 are a search's (:mod:`.searches`): :class:`~.searches.DenseSearch`, the
reference, or :class:`~.searches.FastSearch`, the default; both give the same matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xres.devices import Placement, Slot, exact_precision, half_correlation
from xres.matches import Matches
from xres.model import extract
from xres.model.features import ImageFeatures, PairFeatures, image_features, pair_features
from xres.model.searches import SEARCHES
from xres.model.searches import default_budget as default_budget
from xres.model.workspace import Workspace
from xres.model.xrcnet import XRCNet


@dataclass
class PairMatches:
    """Matches of one pair, in resized pixels and in native pixels."""

    matches_resized: np.ndarray  # (N, 4) xA yA xB yB
    scores: np.ndarray  # (N,)
    resized_A: tuple[int, int]  # (height, width)
    resized_B: tuple[int, int]
    native_A: tuple[int, int]
    native_B: tuple[int, int]

    def to_native(self) -> Matches:
        """x scaled by the width ratio, y by the height ratio, of each image."""
        m = self.matches_resized.astype(np.float64)
        sa = np.array([self.native_A[1] / self.resized_A[1], self.native_A[0] / self.resized_A[0]])
        sb = np.array([self.native_B[1] / self.resized_B[1], self.native_B[0] / self.resized_B[0]])
        return Matches(m[:, :2] * sa, m[:, 2:] * sb, self.scores.astype(np.float64))


PATHS = tuple(SEARCHES)  # ("fast", "dense")


@torch.no_grad()
@exact_precision()
def match_pair(
    model: XRCNet,
    image_A: np.ndarray,
    image_B: np.ndarray,
    resolution: int,
    top: int = 2000,
    selection: str = "partial",
    device: torch.device | str = "cpu",
    half: bool | None = None,
    path: str = "fast",
    memory_budget: int | None = None,
    timings: dict | None = None,
    placement: Placement | None = None,
    features_A: ImageFeatures | None = None,
    features_B: ImageFeatures | None = None,
    workspace: Workspace | None = None,
) -> PairMatches:
    """Match two uint8 RGB images at ``resolution`` (longer side).

    Args:
        path: ``fast`` (tiled coarse statistics + exact pruning, ``xres.model.fast``) or
            ``dense`` (the straightforward reference). Both return the same matches.
        half: fp16 coarse correlation (default: when every stage's device is CUDA,
            ``xres.devices.half_correlation``). Runs without TF32 (``exact_precision``).
        memory_budget: bytes of 4D correlation the fast path may hold (default: a share of
            the device's free memory).
        timings: filled with seconds per stage (backbone, coarse, fine) when given.
        placement: a ``xres.devices.Placement`` putting the stages on several devices (fast
            path); its ``moves`` list records what crossed between them. Default: all on
            ``device``.
        features_A, features_B: an image's features from :func:`extract_features` (same
            model, resolution and path), reused for each pair it is in; computed here when
            not given. The matches are the same either way.
        workspace: memory kept from one match to the next (``xres.model.workspace``): the
            fast path builds the whole coarse correlation in its buffer, so that a sweep's
            pairs do not each fault in a new one. The matches are the same either way.
    """
    placement = single_device(device) if placement is None else placement
    if path not in PATHS:
        raise ValueError(f"unknown path {path!r}: not in {PATHS}")
    search = SEARCHES[path](model, placement, memory_budget=memory_budget, workspace=workspace)
    if half is None:
        half = half_correlation([s.device for s in placement.stages.values()])
    clock = _Clock({s.device for s in placement.stages.values()}, timings)

    # 1. features: both images resized and through the backbone
    features = pair_features(
        model,
        image_A,
        image_B,
        resolution,
        placement.device("backbone"),
        search.layout,
        path,
        features_A,
        features_B,
    )
    clock.lap("backbone")
    features = to_stages(features, placement, half)

    # 2. coarse: the filtered coarse correlation (whole, or its statistics)
    search.coarse(features)
    clock.lap("coarse")
    search.to_fine_stage()

    # 3. queries: the fine cells of A, in the official order
    queries = search.queries(selection).to(placement.device("fine"))

    # 4. mutual: best match both ways, mutual check, top-N (resized pixels)
    matches, scores = extract.mutual_matches(
        search.best, queries, top, model.config.fine_stride, search.pair_bound, search.staged
    )

    # 5. native: the matches with both images' sizes, to scale them to native pixels
    result = PairMatches(
        matches.cpu().numpy().astype(np.float32),
        scores.float().cpu().numpy(),
        features.resized_A,
        features.resized_B,
        tuple(image_A.shape[:2]),
        tuple(image_B.shape[:2]),
    )
    clock.lap("fine")
    return result


@torch.no_grad()
@exact_precision()
def extract_features(
    model: XRCNet,
    image: np.ndarray | torch.Tensor,
    resolution: int,
    device: torch.device | str = "cpu",
    path: str = "fast",
) -> ImageFeatures:
    """Stage 1 for one image, laid out for ``path``'s search: what :func:`match_pair`
    computes for each image, to be passed to it again (``features_A``/``features_B``) for
    every pair the image is in. ``image``: uint8 RGB or its network input
    (``to_network_input(image, resolution, device)``, e.g. made by a loader thread).
    """
    if path not in PATHS:
        raise ValueError(f"unknown path {path!r}: not in {PATHS}")
    model.FeatureExtraction.to(device)
    search = SEARCHES[path](model, single_device(device))
    return image_features(model, image, resolution, device, search.layout, path)


def single_device(device: torch.device | str) -> Placement:
    """Every stage on ``device``."""
    device = torch.device(device)
    slot = Slot(str(device), device)
    return Placement({"backbone": slot, "coarse": slot, "fine": slot})


def to_stages(features: PairFeatures, placement: Placement, half: bool) -> PairFeatures:
    """The backbone's features moved to the stages that use them (coarse features to the
    ``coarse`` stage, fine ones to ``fine``), the coarse ones in fp16 when ``half``."""
    coarse_A = placement.move("coarse features A", features.coarse_A, "backbone", "coarse")
    coarse_B = placement.move("coarse features B", features.coarse_B, "backbone", "coarse")
    fine_A = placement.move("fine features A", features.fine_A, "backbone", "fine")
    fine_B = placement.move("fine features B", features.fine_B, "backbone", "fine")
    if half:
        coarse_A, coarse_B = coarse_A.half(), coarse_B.half()
    return features.replace(fine_A=fine_A, fine_B=fine_B, coarse_A=coarse_A, coarse_B=coarse_B)


class _Clock:
    """Seconds per stage, synchronising CUDA so a stage's time is its own."""

    def __init__(self, devices, timings):
        import time

        self.devices, self.timings, self.time = devices, timings, time
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.timings is None:
            return
        for device in self.devices:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
        now = self.time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now
