"""What a sweep will cost, before it runs: seconds and peak memory per resolution and in all,
and how the work splits over N processes (GPUs).

Calibration (:func:`calibrate`): one pair of the dataset is matched at two small resolutions
(:func:`calibration_resolutions`), untimed warm-up first, ``repeats`` times each keeping the
fastest. A method that reports its stages (XRCNet's ``last_timings``: backbone, coarse, fine)
is timed per stage; the rest of ``method.match`` is the stage ``other``; any other method is
one stage ``match``. The work around the match (loading, scoring) is the stage ``outside``.

Extrapolation (:func:`fit_stage`): each stage's seconds per pair follow
``a + b * P ** k`` in the pair's pixel count P at a resolution, with the stage's scaling
``k`` (``STAGE_EXPONENTS``): the backbone and the fine stage visit each pixel a bounded number
of times (k = 1), the coarse stage correlates every coarse cell with every other (k = 2).
The two calibration points give ``a`` (a fixed cost per pair) and ``b``; a negative one is
set to 0 and the other refitted through the larger point. Peak memory is fitted the same way
with k = 1. With feature reuse the backbone runs once per image, not twice per pair
(:func:`predict`: its per-pair time is halved and multiplied by the image passes).

N processes (:func:`split_over`): the jobs (resolution, pair) are shared as a torchrun sweep
shares them (:func:`xres.distributed.assign_jobs`, by predicted cost), and the longest share
is the time.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from xres.errors import XresError
from xres.model.resize import resized_shape

STAGE_EXPONENTS = {"backbone": 1.0, "coarse": 2.0, "fine": 1.0, "other": 1.0, "match": 1.0}
OUTSIDE_EXPONENT = 1.0  # loading and resizing the pair (scoring is a fixed cost: a)
MEMORY_EXPONENT = 1.0
# the calibration stays small next to the sweep: at most this, and half of it for the other
CALIBRATION_MAX = 320
CALIBRATION_MIN = 32


@dataclass(frozen=True)
class StageFit:
    """``seconds(P) = a + b * P ** exponent`` per pair, P the pair's pixels."""

    a: float
    b: float
    exponent: float

    def at(self, pixels: float) -> float:
        return self.a + self.b * float(pixels) ** self.exponent


def fit_stage(p1: float, t1: float, p2: float, t2: float, exponent: float) -> StageFit:
    """The ``a + b * P ** exponent`` through (p1, t1) and (p2, t2), p1 < p2, with a, b >= 0
    (a negative one is set to 0 and the other fitted through the larger point)."""
    if not 0 < p1 < p2:
        raise ValueError(f"expected 0 < p1 < p2, got {p1}, {p2}")
    x1, x2 = float(p1) ** exponent, float(p2) ** exponent
    b = (t2 - t1) / (x2 - x1)
    a = t1 - b * x1
    if b < 0:  # no growth measured: a fixed cost
        return StageFit(max(t2, 0.0), 0.0, exponent)
    if a < 0:  # no fixed cost: through the origin and the larger point
        return StageFit(0.0, max(t2, 0.0) / x2, exponent)
    return StageFit(a, b, exponent)


def pair_pixels(shape_A: Sequence[int], shape_B: Sequence[int], resolution: int) -> int:
    """Pixels of both images of a pair resized to ``resolution`` (longer side)."""
    ha, wa = resized_shape(*shape_A[:2], resolution)
    hb, wb = resized_shape(*shape_B[:2], resolution)
    return ha * wa + hb * wb


def calibration_resolutions(resolutions: Sequence[int]) -> tuple[int, int]:
    """Two small resolutions (multiples of 16): the sweep's smallest (at most
    ``CALIBRATION_MAX``) and half of it (at least ``CALIBRATION_MIN``)."""
    high = max(2 * CALIBRATION_MIN, min(min(resolutions), CALIBRATION_MAX)) // 16 * 16
    return max(CALIBRATION_MIN, high // 2 // 16 * 16), high


@dataclass
class Calibration:
    """The measured points: per calibration resolution, the pair's pixels and seconds per
    stage (and ``outside``), and peak memory in bytes (None: not measured)."""

    shape_A: tuple[int, int]
    shape_B: tuple[int, int]
    points: dict[int, dict] = field(default_factory=dict)
    device: str = "cpu"

    def fits(self) -> tuple[dict[str, StageFit], StageFit | None]:
        (r1, m1), (r2, m2) = sorted(self.points.items())
        p1, p2 = m1["pixels"], m2["pixels"]
        stages = {
            name: fit_stage(
                p1, m1["stages"][name], p2, m2["stages"][name], STAGE_EXPONENTS.get(name, 1.0)
            )
            for name in m2["stages"]
        }
        stages["outside"] = fit_stage(p1, m1["outside"], p2, m2["outside"], OUTSIDE_EXPONENT)
        memory = None
        if m1.get("peak_bytes") is not None and m2.get("peak_bytes") is not None:
            memory = fit_stage(p1, m1["peak_bytes"], p2, m2["peak_bytes"], MEMORY_EXPONENT)
        return stages, memory


def calibrate(
    method,
    pair,
    resolutions: Sequence[int],
    device: str = "cpu",
    top: int = 2000,
    repeats: int = 2,
) -> Calibration:
    """Match ``pair`` at :func:`calibration_resolutions` (fastest of ``repeats``), timing
    each stage (see the module docstring).

    Raises:
        XresError: the pair failed (its reason); out of memory propagates."""
    from xres.eval.prefetch import Loaded
    from xres.eval.sweep import load_pair, score_pair, warm_up

    warm_up(method)
    image_A, image_B, _ = pair.load()
    cal = Calibration(tuple(image_A.shape[:2]), tuple(image_B.shape[:2]), device=device)
    for resolution in calibration_resolutions(resolutions):
        best: dict | None = None
        for _ in range(max(1, repeats)):
            start = time.perf_counter()
            loaded = Loaded(value=load_pair(method, pair, resolution))
            row = score_pair(method, pair, loaded, resolution, top, device)
            if row.status != "ok":
                raise XresError(
                    f"the calibration pair {pair.name} failed at {resolution} px: {row.reason}"
                )
            seconds = row.seconds
            outside = time.perf_counter() - start - seconds
            timings = dict(getattr(method, "last_timings", None) or {})
            stages = {k: float(timings[k]) for k in ("backbone", "coarse", "fine") if k in timings}
            if stages:
                stages["other"] = max(0.0, seconds - sum(stages.values()))
            else:
                stages = {"match": seconds}
            point = {
                "pixels": pair_pixels(cal.shape_A, cal.shape_B, resolution),
                "stages": stages,
                "outside": outside,
                "peak_bytes": row.peak_mem_bytes,
            }
            if best is None:
                best = point
            else:  # the fastest of each stage, the largest peak
                best["stages"] = {k: min(v, point["stages"][k]) for k, v in best["stages"].items()}
                best["outside"] = min(best["outside"], outside)
                if best["peak_bytes"] is not None and row.peak_mem_bytes is not None:
                    best["peak_bytes"] = max(best["peak_bytes"], row.peak_mem_bytes)
        cal.points[resolution] = best
    return cal


@dataclass
class ResolutionEstimate:
    resolution: int
    pairs: int
    match_s: float  # what the rows' ``seconds`` will add up to
    seconds: float  # match_s and the work around it (loading, scoring)
    peak_bytes: int | None
    stages: dict[str, float]  # seconds per stage, all pairs


def predict(
    cal: Calibration,
    resolutions: Sequence[int],
    n_pairs: int,
    n_images_A: int | None = None,
    reuse: bool = True,
) -> list[ResolutionEstimate]:
    """Per resolution, the predicted seconds of ``n_pairs`` pairs (of the calibration pair's
    size) and the peak memory of one; with ``reuse`` and ``n_images_A`` distinct images 1,
    the backbone runs ``n_images_A + n_pairs`` times instead of ``2 * n_pairs``."""
    stages, memory = cal.fits()
    passes = n_images_A + n_pairs if reuse and n_images_A is not None else 2 * n_pairs
    out = []
    for resolution in resolutions:
        pixels = pair_pixels(cal.shape_A, cal.shape_B, resolution)
        per_stage = {}
        for name, fit in stages.items():
            per_pair = fit.at(pixels)
            if name == "backbone":  # one image's pass is half a pair's
                per_stage[name] = per_pair / 2 * passes
            else:
                per_stage[name] = per_pair * n_pairs
        match_s = sum(v for k, v in per_stage.items() if k != "outside")
        out.append(
            ResolutionEstimate(
                int(resolution),
                int(n_pairs),
                match_s,
                match_s + per_stage["outside"],
                None if memory is None else int(memory.at(pixels)),
                per_stage,
            )
        )
    return out


def split_over(estimates: Sequence[ResolutionEstimate], processes: int) -> float:
    """Seconds of the longest share when ``processes`` share the jobs by predicted cost."""
    from xres.distributed import assign_jobs

    per_job = {e.resolution: e.seconds / max(e.pairs, 1) for e in estimates}
    jobs = [(e.resolution, str(i)) for e in estimates for i in range(e.pairs)]
    shares = assign_jobs(jobs, processes, per_job)
    return max((sum(per_job[r] for r, _ in share) for share in shares), default=0.0)


def to_record(estimates: Sequence[ResolutionEstimate], cal: Calibration) -> dict:
    """What a run stores as its manifest's ``estimate`` (JSON)."""
    return {
        "device": cal.device,
        "calibration_px": sorted(cal.points),
        "resolutions": {str(e.resolution): asdict(e) for e in estimates},
    }
