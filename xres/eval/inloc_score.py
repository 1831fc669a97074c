"""InLoc scoring as in the published tables, and the data of the localisation figures.

The rule (``shared/reference/inloc/README.md``): for each ground-truth query of floor F, the
query's ``P{1}`` counts only if its top-1 cutout is on floor F and ``P{1}`` is not NaN;
position error = distance between the camera centres ``C = -R' t``; orientation error =
``acos((trace(R1^-1 R2) - 1) / 2)``; a query whose orientation error is over 10 degrees
counts as failed; the score is the percentage of the ground-truth queries (of each floor, and
of all floors together: ``"both"``) whose position error is below 0.25, 0.5 and 1 m. A query
missing from the result file counts as failed.

All functions are pure (entries and arrays in, arrays and dataclasses out); plotting lives
elsewhere and takes what :func:`localisation_curve` and :func:`bands_by_resolution` return.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xres.data.inloc import GroundTruthPose, ImgListEntry, read_ground_truth, read_imglist
from xres.errors import XresError
from xres.eval.pose import camera_centre

THRESHOLDS_M = (0.25, 0.5, 1.0)
MAX_ANGLE_DEG = 10.0
CURVE_THRESHOLDS_M = np.linspace(0.0, 2.0, 201)
ALL_FLOORS = "both"


@dataclass
class QueryError:
    """One ground-truth query's errors; ``inf`` when it failed, ``status`` says why.

    ``status`` is one of ``ok``, ``missing`` (not in the result file), ``wrong floor``
    (top-1 cutout on another floor), ``no pose`` (``P{1}`` NaN).
    """

    queryname: str
    floor: str
    position_m: float
    orientation_deg: float
    status: str = "ok"


def pose_error(P: np.ndarray, P_gt: np.ndarray) -> tuple[float, float]:
    """(position error in metres, orientation error in degrees) of pose ``P`` vs ``P_gt``."""
    P = np.asarray(P, dtype=np.float64)
    P_gt = np.asarray(P_gt, dtype=np.float64)
    position = float(np.linalg.norm(camera_centre(P) - camera_centre(P_gt)))
    try:
        rel = np.linalg.solve(P[:, :3], P_gt[:, :3])  # R1^-1 R2
    except np.linalg.LinAlgError:
        return position, float("inf")
    cos = np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)
    return position, float(np.degrees(np.arccos(cos)))


def query_errors(
    entries: Iterable[ImgListEntry], gt: Mapping[str, GroundTruthPose]
) -> list[QueryError]:
    """Errors of every ground-truth query (in ground-truth order) under the scoring rule."""
    by_name = {e.queryname: e for e in entries}
    out = []
    inf = float("inf")
    for name, g in gt.items():
        e = by_name.get(name)
        if e is None:
            out.append(QueryError(name, g.floor, inf, inf, "missing"))
        elif e.floor != g.floor:
            out.append(QueryError(name, g.floor, inf, inf, "wrong floor"))
        elif not np.all(np.isfinite(e.P1)):
            out.append(QueryError(name, g.floor, inf, inf, "no pose"))
        else:
            pos, ori = pose_error(e.P1, g.P)
            out.append(QueryError(name, g.floor, pos, ori))
    return out


def effective_errors(
    errors: Sequence[QueryError], max_angle_deg: float = MAX_ANGLE_DEG
) -> np.ndarray:
    """Position errors (N,), ``inf`` for failed queries and those over ``max_angle_deg``."""
    pos = np.array([e.position_m for e in errors], dtype=np.float64)
    ori = np.array([e.orientation_deg for e in errors], dtype=np.float64)
    return np.where(ori <= max_angle_deg, pos, np.inf)


def localised_percentage(
    errors: Sequence[QueryError] | np.ndarray,
    thresholds: Sequence[float] = THRESHOLDS_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> np.ndarray:
    """Percentage of queries with position error below each threshold (orientation within
    ``max_angle_deg``). ``errors`` is a list of :class:`QueryError` or already effective
    position errors (inf = failed). Returns (T,) float64; all 0 when there are no queries."""
    if isinstance(errors, np.ndarray):
        eff = errors.astype(np.float64).ravel()
    else:
        eff = effective_errors(errors, max_angle_deg)
    t = np.asarray(thresholds, dtype=np.float64)
    if eff.size == 0:
        return np.zeros(t.shape)
    return 100.0 * (eff[None, :] < t[:, None]).sum(axis=1) / eff.size


def localisation_curve(
    errors: Sequence[QueryError] | np.ndarray,
    thresholds: Sequence[float] = CURVE_THRESHOLDS_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> tuple[np.ndarray, np.ndarray]:
    """(thresholds (T,) m, percentage localised (T,)): the figure's curve (0..2 m)."""
    t = np.asarray(thresholds, dtype=np.float64)
    return t, localised_percentage(errors, t, max_angle_deg)


@dataclass
class InLocScore:
    """Percentages per floor (``DUC1``, ``DUC2``, ..., and ``"both"``), one per threshold.

    Attributes:
        thresholds: metres.
        percent: {floor: (T,) percentages}.
        counts: {floor: number of ground-truth queries}.
        errors: the per-query errors the percentages come from.
    """

    thresholds: tuple[float, ...]
    percent: dict[str, np.ndarray]
    counts: dict[str, int]
    max_angle_deg: float = MAX_ANGLE_DEG
    errors: list[QueryError] = field(default_factory=list, repr=False)

    @property
    def floors(self) -> list[str]:
        return list(self.percent)

    def curve(
        self, floor: str = ALL_FLOORS, thresholds: Sequence[float] = CURVE_THRESHOLDS_M
    ) -> tuple[np.ndarray, np.ndarray]:
        """Percentage localised vs distance threshold for one floor (or all)."""
        errs = [e for e in self.errors if floor == ALL_FLOORS or e.floor == floor]
        return localisation_curve(errs, thresholds, self.max_angle_deg)

    def to_dict(self) -> dict:
        return {
            "thresholds": list(self.thresholds),
            "max_angle_deg": self.max_angle_deg,
            "percent": {f: [float(v) for v in p] for f, p in self.percent.items()},
            "counts": dict(self.counts),
        }


def score_entries(
    entries: Iterable[ImgListEntry],
    gt: Mapping[str, GroundTruthPose],
    thresholds: Sequence[float] = THRESHOLDS_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> InLocScore:
    """Score result entries against the ground truth, per floor and for all floors."""
    errors = query_errors(entries, gt)
    floors = sorted({e.floor for e in errors})
    percent, counts = {}, {}
    for floor in [*floors, ALL_FLOORS]:
        errs = [e for e in errors if floor == ALL_FLOORS or e.floor == floor]
        percent[floor] = localised_percentage(errs, thresholds, max_angle_deg)
        counts[floor] = len(errs)
    return InLocScore(tuple(float(t) for t in thresholds), percent, counts, max_angle_deg, errors)


def score_file(
    result: str | Path,
    gt: str | Path | Mapping[str, GroundTruthPose],
    thresholds: Sequence[float] = THRESHOLDS_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> InLocScore:
    """Score an ``ImgList`` .mat file against a ground-truth file (or loaded mapping).

    Raises:
        XresError: no query of the file is in the ground truth (0% would say nothing).
    """
    gt_map = read_ground_truth(gt) if isinstance(gt, (str, Path)) else gt
    entries = list(read_imglist(result))
    if not any(e.queryname in gt_map for e in entries):
        example = (
            f" (e.g. {entries[0].queryname!r}; the ground truth has {next(iter(gt_map), 'none')!r})"
            if entries
            else ""
        )
        raise XresError(
            f"{result}: none of its {len(entries)} queries is in the ground "
            f"truth{example}; give the ground truth of the same query set"
        )
    return score_entries(entries, gt_map, thresholds, max_angle_deg)


def bands_by_resolution(
    scores: Mapping[int, InLocScore], floor: str = ALL_FLOORS
) -> tuple[np.ndarray, dict[float, np.ndarray]]:
    """The accuracy bands against resolution: (resolutions (R,), {threshold: (R,) %})."""
    res = np.array(sorted(scores), dtype=np.int64)
    if not len(res):
        return res, {}
    thresholds = scores[int(res[0])].thresholds
    bands = {
        t: np.array([scores[int(r)].percent[floor][i] for r in res])
        for i, t in enumerate(thresholds)
    }
    return res, bands


def best_resolutions(scores: Mapping[int, InLocScore]) -> dict[tuple[str, float], int]:
    """{(floor, threshold): the resolution with the highest percentage} (lowest on ties)."""
    best: dict[tuple[str, float], int] = {}
    if not scores:
        return best
    first = scores[min(scores)]
    for floor in first.floors:
        res, bands = bands_by_resolution(scores, floor)
        for t, values in bands.items():
            best[(floor, t)] = int(res[int(np.argmax(values))])
    return best
