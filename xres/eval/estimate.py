"""What a sweep will cost, before it runs: seconds and peak memory per resolution and in all,
and how the work splits over N processes (GPUs).

Calibration (:func:`calibrate`): a few pairs spread over the dataset (:func:`calibration_pairs`)
are matched at two small resolutions (:func:`calibration_resolutions`), untimed warm-up
first; per resolution the mean over the pairs of each stage's seconds (of the median over
``repeats``, where more than one: not the fastest, which is a shared machine's best
moment). A method that reports its stages (XRCNet's ``last_timings``: backbone, coarse,
fine) is timed per stage; the rest of ``method.match`` is the stage ``other``; any other
method is one stage ``match``. The work around the match (loading, scoring) is the stage
``outside``.

Extrapolation (:func:`fit_stage`): each stage's seconds per pair follow
``a + b * P ** k`` in the pair's pixel count P at a resolution. The scaling ``k`` is the one
the two calibration points measure (``log(t2 / t1) / log(P2 / P1)``, :func:`stage_exponent`)
where it is steeper than the stage's floor (``STAGE_EXPONENTS``: the backbone visits each
pixel a bounded number of times, k >= 1; the coarse stage correlates every coarse cell with
every other, k >= 2), and at most ``MAX_EXPONENT``. Measured this way because the fine stage's
pruned search grows faster than the pixels: on the demo checkpoint the stage took about
P ** 1.4-1.5 between 160 and 960 px (noisy), and a k = 1 model predicted
a 320..960 px sweep at 0.66x its actual time. With the measured k, ``a`` is 0 (a pure power law
through both points); with the floor's k, the two points give ``a`` (a fixed cost per pair)
and ``b``, and a negative one is set to 0 and the other refitted through the larger point.
Peak memory is fitted with k = 1.

Each pair is predicted at its own size (:class:`PairShape`, read from the image files'
headers, :func:`xres.data.images.image_size`; the calibration pair's where a header is not
readable). With feature reuse the backbone runs once per image, not twice per pair
(:func:`predict`: a pair's backbone time is split evenly between its two images, and image 1
is counted once per distinct image).

N processes (:func:`split_over`): the jobs (resolution, pair) are shared as a torchrun sweep
shares them (:func:`xres.distributed.assign_jobs`, by predicted cost), and the longest share
is the time.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from xres.errors import XresError

# each stage's floor exponent: the measured one is used where steeper (up to MAX_EXPONENT)
STAGE_EXPONENTS = {"backbone": 1.0, "coarse": 2.0, "fine": 1.0, "other": 1.0, "match": 1.0}
OUTSIDE_EXPONENT = 1.0  # loading and resizing the pair (scoring is a fixed cost: a)
MEMORY_EXPONENT = 1.0
MAX_EXPONENT = 2.0  # no stage is worse than all cells against all cells
# the calibration: the sweep's smallest resolution, within these, and twice it
CALIBRATION_MAX = 720
CALIBRATION_MIN = 32
CALIBRATION_PAIRS = 4  # spread over the dataset's pairs, at both resolutions: the scaling
LEVEL_PAIRS = 12  # more, at the smaller resolution only (cheap): the level of the costs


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


def stage_exponent(p1: float, t1: float, p2: float, t2: float, floor: float) -> float:
    """The scaling the points (p1, t1), (p2, t2) measure (``t ~ P ** k``), at least ``floor``
    and at most ``MAX_EXPONENT``; ``floor`` where a time is not positive."""
    if t1 <= 0 or t2 <= 0 or not 0 < p1 < p2:
        return floor
    measured = math.log(t2 / t1) / math.log(p2 / p1)
    return min(max(measured, floor), max(floor, MAX_EXPONENT))


def _image_pixels(shape: Sequence[int], resolution: int) -> int:
    """Pixels of an image of ``shape`` resized to ``resolution`` (longer side)."""
    from xres.model.resize import resized_shape  # torch: not at import (the CLI's help reads
    # this module's constants)

    h, w = resized_shape(*shape[:2], resolution)
    return h * w


def pair_pixels(shape_A: Sequence[int], shape_B: Sequence[int], resolution: int) -> int:
    """Pixels of both images of a pair resized to ``resolution`` (longer side)."""
    return _image_pixels(shape_A, resolution) + _image_pixels(shape_B, resolution)


def calibration_resolutions(resolutions: Sequence[int]) -> tuple[int, int]:
    """Two resolutions (multiples of 16): the sweep's smallest, within ``CALIBRATION_MIN`` ..
    ``CALIBRATION_MAX``, and twice it. Twice: four times the pixels, so that a stage's
    measured scaling is not lost in a shared machine's noise (at 160 and 320 px the points
    are a tenth of a second); at most 1440 px, small next to the 3840 px a paper's sweep
    reaches."""
    low = min(max(min(resolutions), CALIBRATION_MIN), CALIBRATION_MAX) // 16 * 16
    return low, 2 * low


@dataclass
class Calibration:
    """The measured points: per calibration resolution, the pair's pixels and seconds per
    stage (and ``outside``), and peak memory in bytes (None: not measured)."""

    shape_A: tuple[int, int]  # of the first calibration pair: the size of an unreadable header
    shape_B: tuple[int, int]
    points: dict[int, dict] = field(default_factory=dict)
    device: str = "cpu"
    pairs: list[str] = field(default_factory=list)  # the pairs measured
    level_pairs: list[str] = field(default_factory=list)  # at the smaller resolution only

    def fits(self) -> tuple[dict[str, StageFit], StageFit | None]:
        (r1, m1), (r2, m2) = sorted(self.points.items())
        p1, p2 = m1["pixels"], m2["pixels"]

        def fit(t1: float, t2: float, floor: float) -> StageFit:
            return fit_stage(p1, t1, p2, t2, stage_exponent(p1, t1, p2, t2, floor))

        stages = {
            name: fit(m1["stages"][name], m2["stages"][name], STAGE_EXPONENTS.get(name, 1.0))
            for name in m2["stages"]
        }
        stages["outside"] = fit(m1["outside"], m2["outside"], OUTSIDE_EXPONENT)
        memory = None
        if m1.get("peak_bytes") is not None and m2.get("peak_bytes") is not None:
            memory = fit_stage(p1, m1["peak_bytes"], p2, m2["peak_bytes"], MEMORY_EXPONENT)
        return stages, memory


def calibration_pairs(pairs: Sequence, n: int = CALIBRATION_PAIRS) -> list:
    """``n`` pairs spread evenly over ``pairs`` (the first and the last among them): a sweep's
    pairs differ in cost (on the synthetic set the fine stage of one pair grows as P^1.05,
    of another as P^1.7, between 320 and 960 px), so one pair does not stand for all."""
    if len(pairs) <= n:
        return list(pairs)
    step = (len(pairs) - 1) / (n - 1)
    return [pairs[round(i * step)] for i in range(n)]


def level_pairs(pairs: Sequence, scaling: Sequence, n: int = LEVEL_PAIRS) -> list:
    """Up to ``n`` more pairs spread over ``pairs``, other than the ``scaling`` ones, matched
    at the smaller calibration resolution only: how much a pair costs varies by 10x over a
    dataset (with the demo model, 1.5 to 16 s at 720 px on the synthetic set), and four pairs
    missed the mean by 30% there; these set the level, the four the scaling."""
    names = {p.name for p in scaling}
    return calibration_pairs([p for p in pairs if p.name not in names], n)


def calibrate(
    method,
    pairs: Sequence,
    resolutions: Sequence[int],
    device: str = "cpu",
    top: int = 2000,
    repeats: int = 1,
    level: Sequence = (),
) -> Calibration:
    """Match each of ``pairs`` (:func:`calibration_pairs`) at :func:`calibration_resolutions`
    ``repeats`` times, timing each stage: per resolution, the mean over the pairs (of each
    pair's median over the repeats) of the pixels and of each stage's seconds, and the
    largest peak memory (see the module docstring). A pair that fails is left out.

    ``level`` (:func:`level_pairs`): more pairs, matched at the smaller resolution only. The
    smaller point is then the mean over every pair, and each stage of the larger point is
    scaled by as much (its mean over all pairs / over ``pairs`` at the smaller resolution):
    the level of all, the scaling measured on ``pairs``.

    Raises:
        XresError: every pair failed (the first one's reason); out of memory propagates."""
    from xres.eval.sweep import warm_up

    warm_up(method)
    cal: Calibration | None = None
    failed: list[str] = []
    low, high = calibration_resolutions(resolutions)
    per_resolution: dict[int, list[dict]] = {low: [], high: []}
    for pair in pairs:
        measured = _measure_pair(method, pair, (low, high), device, top, repeats, failed)
        if measured is None:
            continue
        shapes, points = measured
        if cal is None:
            cal = Calibration(*shapes, device=device)
        cal.pairs.append(pair.name)
        for resolution, point in points.items():
            per_resolution[resolution].append(point)
    if cal is None:
        why = failed[0] if failed else "no pairs"
        raise XresError(f"the calibration failed: {why}")
    for resolution, points in per_resolution.items():
        cal.points[resolution] = _mean_point(points)
    more = []
    for pair in level:
        measured = _measure_pair(method, pair, (low,), device, top, repeats, [])
        if measured is not None:
            cal.level_pairs.append(pair.name)
            more.append(measured[1][low])
    if more:
        scaled = _mean_point(per_resolution[low] + more)
        # the peak memory keeps the scaling pairs' (its fit needs both points from them)
        scaled["peak_bytes"] = cal.points[low]["peak_bytes"]
        _rescale(cal.points[high], scaled, cal.points[low])
        cal.points[low] = scaled
    return cal


def _measure_pair(method, pair, resolutions, device, top, repeats, failed: list):
    """One pair's image shapes and, per resolution, its pixels, stage seconds (the median
    over ``repeats``), the time around the match and the peak memory; None (and the reason
    appended to ``failed``) where it does not load or a match fails."""
    from xres.eval.prefetch import Loaded
    from xres.eval.sweep import load_pair, score_pair

    try:
        image_A, image_B, _ = pair.load()
    except Exception as exc:  # noqa: BLE001 - a bad file is that pair's problem
        failed.append(f"{pair.name}: {exc}")
        return None
    shapes = tuple(image_A.shape[:2]), tuple(image_B.shape[:2])
    measured = {}
    for resolution in resolutions:
        runs = []
        for _ in range(max(1, repeats)):
            start = time.perf_counter()
            loaded = Loaded(value=load_pair(method, pair, resolution))
            row = score_pair(method, pair, loaded, resolution, top, device)
            if row.status != "ok":
                failed.append(f"{pair.name} at {resolution} px: {row.reason}")
                return None
            timings = dict(getattr(method, "last_timings", None) or {})
            stages = {k: float(timings[k]) for k in ("backbone", "coarse", "fine") if k in timings}
            if stages:
                stages["other"] = max(0.0, row.seconds - sum(stages.values()))
            else:
                stages = {"match": row.seconds}
            runs.append((stages, time.perf_counter() - start - row.seconds, row.peak_mem_bytes))
        peaks = [p for _, _, p in runs if p is not None]
        measured[resolution] = {
            "pixels": pair_pixels(*shapes, resolution),
            # the median of each stage: a sweep's pairs see the machine's typical speed
            "stages": {k: statistics.median(s[k] for s, _, _ in runs) for k in runs[0][0]},
            "outside": statistics.median(o for _, o, _ in runs),
            "peak_bytes": max(peaks) if peaks else None,
        }
    return shapes, measured


def _mean_point(points: list[dict]) -> dict:
    """The mean of pairs' points at one resolution (the largest peak memory, where every
    pair has one)."""
    peaks = [p["peak_bytes"] for p in points if p["peak_bytes"] is not None]
    return {
        "pixels": statistics.fmean(p["pixels"] for p in points),
        "stages": {
            k: statistics.fmean(p["stages"][k] for p in points) for k in points[0]["stages"]
        },
        "outside": statistics.fmean(p["outside"] for p in points),
        "peak_bytes": max(peaks) if len(peaks) == len(points) else None,
    }


def _rescale(point: dict, level: dict, measured: dict) -> None:
    """Scale the larger point's pixels, stages and outside time (in place) by the ratio of
    the smaller point over every pair (``level``) to the one over the scaling pairs
    (``measured``): the scaling between the two points is unchanged."""

    def ratio(a: float, b: float) -> float:
        return a / b if b > 0 else 1.0

    point["pixels"] *= ratio(level["pixels"], measured["pixels"])
    point["outside"] *= ratio(level["outside"], measured["outside"])
    for k in point["stages"]:
        point["stages"][k] *= ratio(level["stages"].get(k, 0.0), measured["stages"][k])


@dataclass
class ResolutionEstimate:
    resolution: int
    pairs: int
    match_s: float  # what the rows' ``seconds`` will add up to
    seconds: float  # match_s and the work around it (loading, scoring)
    peak_bytes: int | None
    stages: dict[str, float]  # seconds per stage, all pairs


@dataclass(frozen=True)
class PairShape:
    """A pair's two image sizes (rows, columns) and its image 1 (pairs that share it share
    its features)."""

    shape_A: tuple[int, int]
    shape_B: tuple[int, int]
    image_A: str


def pair_shapes(pairs: Sequence, fallback: tuple[tuple[int, int], tuple[int, int]]) -> list:
    """Each pair's :class:`PairShape` from its files' headers; an image whose header is not
    readable gets the size of ``fallback`` (the calibration pair's image 1 or image k)."""
    from xres.data.base import image_1_key
    from xres.data.images import image_size

    return [
        PairShape(
            image_size(pair.path_A) or fallback[0],
            image_size(pair.path_B) or fallback[1],
            image_1_key(pair),  # the sweep's feature reuse keys image 1 by it
        )
        for pair in pairs
    ]


def predict(
    cal: Calibration,
    resolutions: Sequence[int],
    pairs: Sequence[PairShape],
    reuse: bool = True,
) -> list[ResolutionEstimate]:
    """Per resolution, the predicted seconds of ``pairs``, each at its own size, and the peak
    memory of the largest; with ``reuse`` image 1's backbone pass is counted once per distinct
    ``image_A`` (see the module docstring)."""
    stages, memory = cal.fits()
    backbone = stages.get("backbone")
    out = []
    for resolution in resolutions:
        per_stage = dict.fromkeys(stages, 0.0)
        seen: set[str] = set()
        peak = 0
        for pair in pairs:
            pixels = pair_pixels(pair.shape_A, pair.shape_B, resolution)
            for name, fit in stages.items():
                if name != "backbone":
                    per_stage[name] += fit.at(pixels)
            if backbone is not None:  # each image's pass: half of a pair of two like it
                for shape, first in ((pair.shape_A, True), (pair.shape_B, False)):
                    if first and reuse and pair.image_A in seen:
                        continue
                    per_stage["backbone"] += backbone.at(2 * _image_pixels(shape, resolution)) / 2
                seen.add(pair.image_A)
            if memory is not None:
                peak = max(peak, int(memory.at(pixels)))
        match_s = sum(v for k, v in per_stage.items() if k != "outside")
        out.append(
            ResolutionEstimate(
                int(resolution),
                len(pairs),
                match_s,
                match_s + per_stage["outside"],
                None if memory is None else peak,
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
        "calibration_pairs": list(cal.pairs),
        "level_pairs": list(cal.level_pairs),
        "resolutions": {str(e.resolution): asdict(e) for e in estimates},
    }
