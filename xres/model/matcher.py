"""Two images -> matches, with an XRCNet model: the whole forward path for one pair.

images (native) -> resize -> features -> coarse 4D correlation -> mutual matching ->
queries -> DualRC re-weighting both ways -> mutual check -> top-N -> native pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xres.devices import exact_precision
from xres.errors import XresError
from xres.matches import Matches
from xres.model import extract, fast, reweight
from xres.model.correlation import correlation_4d
from xres.model.resize import to_network_input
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


PATHS = ("fast", "dense")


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
    placement=None,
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
    """
    from xres.devices import Placement, Slot

    if placement is None:
        device = torch.device(device)
        slot = Slot(str(device), device)
        placement = Placement({"backbone": slot, "coarse": slot, "fine": slot})
    if path not in PATHS:
        raise ValueError(f"unknown path {path!r}: not in {PATHS}")
    if path == "dense" and len({s.name for s in placement.stages.values()}) > 1:
        raise ValueError("the dense reference path runs on one device")
    dev_backbone, dev_coarse = placement.device("backbone"), placement.device("coarse")
    device = placement.device("fine")
    if half is None:
        from xres.devices import half_correlation

        half = half_correlation([s.device for s in placement.stages.values()])
    cfg = model.config
    clock = _Clock({s.device for s in placement.stages.values()}, timings)
    model.FeatureExtraction.to(dev_backbone)
    x_A = to_network_input(image_A, resolution, dev_backbone)
    x_B = to_network_input(image_B, resolution, dev_backbone)

    def features(x):
        fine, coarse = model.features(x)
        if not (bool(torch.isfinite(coarse).all()) and bool(torch.isfinite(fine).all())):
            # NaN/inf would make every later argmax meaningless (or an IndexError)
            raise XresError(
                f"the network gave non-finite (NaN or infinite) features at "
                f"{resolution} px; the checkpoint's weights are damaged or do "
                f"not fit this input"
            )
        if path == "fast":  # laid out cell by cell now, so the raw map is freed at once
            fine = fast.FineGrid(fine, cfg.fine_coarse_ratio)
        return fine, coarse

    fine_A, coarse_A = features(x_A)
    fine_B, coarse_B = features(x_B)
    clock.lap("backbone")
    coarse_A = placement.move("coarse features A", coarse_A, "backbone", "coarse")
    coarse_B = placement.move("coarse features B", coarse_B, "backbone", "coarse")
    fine_A = placement.move("fine features A", fine_A, "backbone", "fine")
    fine_B = placement.move("fine features B", fine_B, "backbone", "fine")
    if half:
        coarse_A, coarse_B = coarse_A.half(), coarse_B.half()
    fine_shape = (fine_A.hf, fine_A.wf) if path == "fast" else tuple(fine_A.shape[-2:])
    pair_bound = staged = None  # the dense reference runs both passes whole
    if path == "dense":
        corr = model.filter_correlation(correlation_4d(coarse_A, coarse_B))
        clock.lap("coarse")

        def best(queries, source_is_A):
            s, t = (fine_A, fine_B) if source_is_A else (fine_B, fine_A)
            return reweight.dense_best_matches(
                corr, s, t, queries.to(device), cfg.fine_coarse_ratio, source_is_A
            )

        queries = extract.select_queries(corr, fine_shape, cfg.fine_coarse_ratio, selection)
    else:
        budget = memory_budget if memory_budget is not None else default_budget(dev_coarse)
        filtered = None
        if model.NeighConsensus is not None:  # learned 4D convolutions need the whole tensor
            model.NeighConsensus.to(dev_coarse)
            filtered = model.filter_correlation(correlation_4d(coarse_A, coarse_B))
        stats = fast.coarse_stats(coarse_A, coarse_B, budget, filtered=filtered)
        clock.lap("coarse")
        stats = placement.move("coarse statistics", stats, "coarse", "fine")

        def best(queries, source_is_A):
            s, t = (fine_A, fine_B) if source_is_A else (fine_B, fine_A)
            return fast.fast_best_matches(
                stats, s, t, queries.to(device), cfg.fine_coarse_ratio, source_is_A
            )

        def staged(queries):  # the forward search, its step 2 held back
            return fast.StagedSearch(
                stats, fine_A, fine_B, queries.to(device), cfg.fine_coarse_ratio, True
            )

        def pair_bound(queries, to_B, score_AB):
            return fast.pair_bounds(stats, queries, to_B, score_AB, cfg.fine_coarse_ratio, fine_A)

        queries = extract.select_queries(
            None, fine_shape, cfg.fine_coarse_ratio, selection, coarse_max=stats.max2_row
        )
    matches, scores = extract.mutual_matches(
        best, queries.to(device), top, cfg.fine_stride, pair_bound, staged
    )
    result = PairMatches(
        matches.cpu().numpy().astype(np.float32),
        scores.float().cpu().numpy(),
        tuple(x_A.shape[-2:]),
        tuple(x_B.shape[-2:]),
        tuple(image_A.shape[:2]),
        tuple(image_B.shape[:2]),
    )
    clock.lap("fine")
    return result


def default_budget(device: torch.device) -> int:
    """Bytes of 4D correlation to hold at once: 40% of free memory (CPU RAM or GPU)."""
    if device.type == "cuda":  # free memory, PyTorch's unused cache counted as free
        from xres.devices import free_memory

        return int(free_memory(device) * 0.4)
    try:
        with open("/proc/meminfo") as f:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in f}
        return int(info.get("MemAvailable", 8 << 30) * 0.4)
    except OSError:
        return 4 << 30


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
