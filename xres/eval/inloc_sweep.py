"""The InLoc sweep: per (resolution, query), localise the query against its shortlist.

Per resolution and query: match the query with each of its (at most 10) shortlisted cutouts
through the method at that resolution; lift the cutout keypoints to world points (XYZcut and
the scan's ``P_after``); robust PnP (:mod:`xres.eval.pose`); rank the cutouts and take the
best one's pose as ``P{1}``. How each step is done is an :class:`InLocPipeline`:

- the default, :data:`OFFICIAL_PIPELINE`, is the published one (the official
  ``eval_inloc_compute_poses.m`` on the InLoc demo code): nearest-pixel lifting with the
  official coordinates, the official LO-RANSAC P3P settings, and dense pose verification
  (:mod:`xres.eval.densepv`) re-ranking the cutouts by their DensePV score (descending,
  ties in shortlist order; ``topNscore`` holds the scores);
- :data:`XRES_PIPELINE` is xres's own earlier one: bilinear lifting, xres's PnP settings,
  the cutouts ranked by PnP inliers (those with a pose first, ties in shortlist order).

DensePV reads each cutout's scan (``database/scans/...ptx.mat``) when first needed and keeps
it, moved to the world frame, within a memory budget (``scan_cache_gb``; the least recently
used go first), and keeps the last renders; before any work the sweep checks that the scan
folder exists.

Every (resolution, query) result is written to the ``inloc_rows`` table of the run's store
as soon as it exists and committed on its own, keyed (resolution, query): a rerun skips the
keys already there, whatever their status (as for HPatches). Per-cutout problems (missing
image or ``.mat``, bad alignment, no matches, too few inliers) are recorded in the row and
the query goes on with its other cutouts; a query none of whose cutouts gives a pose is
stored with ``status = 'failed'`` and the reasons, and the sweep goes on. Structural problems
(no queries, unreadable shortlist or ground truth) raise :class:`XresError` before any work.

``store`` is an :class:`xres.store.RunStore` (anything with a ``conn`` sqlite3 connection),
or a ``sqlite3.Connection``.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import time
from collections import OrderedDict
from collections.abc import Callable, Collection, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from xres.data.inloc import (
    NAN_POSE,
    SCAN_DIR,
    ImgListEntry,
    alignment_path,
    cutout_path,
    find_queries,
    query_path,
    read_alignment,
    read_ground_truth,
    read_scan,
    read_shortlist,
    read_xyzcut,
    scan_path,
    write_benchmark_txt,
    write_imglist,
    xyz_path,
)
from xres.errors import XresError
from xres.eval.inloc_score import InLocScore, score_entries
from xres.eval.pose import (
    OFFICIAL_PNP,
    XRES_PNP,
    PnPOptions,
    estimate_pose,
    lift_keypoints,
    lift_keypoints_nearest,
    official_query_intrinsics,
    query_intrinsics,
)

if TYPE_CHECKING:
    from xres.methods.base import Method
    from xres.store import RunStore

TABLE = "inloc_rows"
SHORTLIST_TOP = 10
DEFAULT_TOP = 5000
STATUSES = ("ok", "failed", "oom")
LIFTINGS = ("official", "bilinear")
PNPS = ("official", "xres")
RANKINGS = ("densepv", "inliers")


@dataclass(frozen=True)
class InLocPipeline:
    """How a query is localised from its matches (see the module docstring).

    Attributes:
        lifting: ``official`` (nearest XYZcut pixel, ``x_norm = x / W``, query principal
            point ``W / 2``) or ``bilinear`` (xres: bilinear XYZcut, principal point
            ``(W - 1) / 2``).
        pnp: ``official`` (:data:`xres.eval.pose.OFFICIAL_PNP`) or ``xres``
            (:data:`xres.eval.pose.XRES_PNP`).
        rank: ``densepv`` (official) or ``inliers`` (xres).
        dsift: dense SIFT backend of DensePV: ``auto``, ``vlfeat`` or ``opencv``
            (:mod:`xres.eval.dsift`).
    """

    lifting: str = "official"
    pnp: str = "official"
    rank: str = "densepv"
    dsift: str = "auto"

    def __post_init__(self):
        for name, allowed in (("lifting", LIFTINGS), ("pnp", PNPS), ("rank", RANKINGS)):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"InLoc {name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )

    @property
    def pnp_options(self) -> PnPOptions:
        return OFFICIAL_PNP if self.pnp == "official" else XRES_PNP

    def resolved(self) -> InLocPipeline:
        """The same with ``dsift`` resolved to the backend that will run (``auto`` ->
        ``vlfeat`` where installed, else ``opencv``); ``dsift`` is moot without DensePV.

        Raises:
            XresError: ``vlfeat`` asked for but not installed.
        """
        from xres.eval.dsift import resolve_backend

        if self.rank != "densepv":
            return dataclasses.replace(self, dsift="none")
        try:
            return dataclasses.replace(self, dsift=resolve_backend(self.dsift))
        except ValueError as exc:
            raise XresError(str(exc)) from None

    def describe(self) -> dict:
        """What the numbers depend on (a run's identity): the choices, the PnP settings
        and, with DensePV, the dense SIFT backend and its version."""
        from xres.eval.dsift import vlfeat_version

        p = self.resolved()
        d = {
            "lifting": p.lifting,
            "pnp": p.pnp,
            "rank": p.rank,
            "dsift": p.dsift,
            "pnp_settings": p.pnp_options.describe(),
        }
        if p.dsift == "vlfeat":
            d["vlfeat"] = vlfeat_version()
        if p.dsift == "opencv":
            import cv2

            d["opencv"] = cv2.__version__
        return d

    @property
    def name(self) -> str:
        """``official``, ``xres`` or the choices joined (``official+inliers``...)."""
        if (self.lifting, self.pnp, self.rank) == ("official", "official", "densepv"):
            return "official"
        if (self.lifting, self.pnp, self.rank) == ("bilinear", "xres", "inliers"):
            return "xres"
        return f"lifting={self.lifting},pnp={self.pnp},rank={self.rank}"


def pipeline_from_options(options: dict) -> InLocPipeline:
    """The pipeline of the sweep's options ``inloc_lifting``, ``inloc_pnp``, ``inloc_rank``
    and ``dsift`` (missing ones: the official choice), ``dsift`` resolved.

    Raises:
        XresError: an unknown choice, or ``dsift`` ``vlfeat`` without the library.
    """
    try:
        pipe = InLocPipeline(
            lifting=options.get("inloc_lifting") or "official",
            pnp=options.get("inloc_pnp") or "official",
            rank=options.get("inloc_rank") or "densepv",
            dsift=options.get("dsift") or "auto",
        )
    except ValueError as exc:
        raise XresError(str(exc)) from None
    return pipe.resolved()


OFFICIAL_PIPELINE = InLocPipeline()
XRES_PIPELINE = InLocPipeline(lifting="bilinear", pnp="xres", rank="inliers")

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS {TABLE} (
    resolution INTEGER NOT NULL,
    query      TEXT    NOT NULL,   -- 'IMG_0731.JPG'
    status     TEXT    NOT NULL CHECK (status IN ('ok', 'failed', 'oom')),
    reason     TEXT,
    top1       TEXT,               -- the cutout whose pose counts
    n_inliers  INTEGER NOT NULL,
    pose       TEXT,               -- JSON 3 x 4 [R | t] world to camera, NULL if none
    cutouts    TEXT    NOT NULL,   -- JSON list, shortlist order (see CutoutResult)
    seconds    REAL    NOT NULL,
    PRIMARY KEY (resolution, query)
);
"""


@dataclass
class CutoutResult:
    """One (query, cutout) attempt. ``P`` is None when no pose; ``reason`` says why."""

    name: str
    n_matches: int = 0
    n_lifted: int = 0
    n_inliers: int = 0
    P: np.ndarray | None = None
    reason: str | None = None
    score: float | None = None  # DensePV score; None when ranked by inliers
    pv_seconds: float = 0.0  # time spent in DensePV (render + dense SIFT)

    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "n_matches": self.n_matches,
            "n_lifted": self.n_lifted,
            "n_inliers": self.n_inliers,
            "P": None if self.P is None else np.asarray(self.P).tolist(),
            "reason": self.reason,
        }
        if self.score is not None:
            d["score"], d["pv_seconds"] = float(self.score), float(self.pv_seconds)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CutoutResult:
        return cls(
            d["name"],
            d["n_matches"],
            d["n_lifted"],
            d["n_inliers"],
            None if d["P"] is None else np.array(d["P"], dtype=float),
            d["reason"],
            d.get("score"),
            d.get("pv_seconds", 0.0),
        )


@dataclass
class InLocRow:
    """One (resolution, query) result, as stored."""

    resolution: int
    query: str
    status: str = "ok"
    reason: str | None = None
    top1: str | None = None
    n_inliers: int = 0
    P: np.ndarray | None = None
    cutouts: list[CutoutResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ranked_by_densepv(self) -> bool:
        return any(c.score is not None for c in self.cutouts)

    def to_imglist_entry(self) -> ImgListEntry:
        """The ImgList entry, the best cutout first with its pose as ``P{1}``; NaN poses
        where none was found. Rows with DensePV scores: by score, descending, ties in
        shortlist order (a cutout without pose scored 0), ``topNscore`` the scores; other
        rows: those with a pose first, by inliers, ties in shortlist order, ``topNscore``
        the inlier counts."""
        if self.ranked_by_densepv:
            order = sorted(
                range(len(self.cutouts)), key=lambda i: (-(self.cutouts[i].score or 0.0), i)
            )
        else:
            order = sorted(
                range(len(self.cutouts)),
                key=lambda i: (-(self.cutouts[i].P is not None), -self.cutouts[i].n_inliers, i),
            )
        cs = [self.cutouts[i] for i in order]
        return ImgListEntry(
            self.query,
            [c.name for c in cs],
            np.array(
                [
                    float(c.score or 0.0) if self.ranked_by_densepv else float(c.n_inliers)
                    for c in cs
                ]
            ),
            [NAN_POSE.copy() if c.P is None else np.asarray(c.P, float) for c in cs],
        )


@dataclass
class InLocSweepResult:
    """Rows per resolution, and scores per resolution when a ground truth was given."""

    rows: dict[int, list[InLocRow]]
    scores: dict[int, InLocScore] | None = None
    note: str | None = None
    computed: int = 0
    skipped: int = 0

    def imglist(self, resolution: int) -> list[ImgListEntry]:
        return [r.to_imglist_entry() for r in self.rows[resolution]]


# -- the store ---------------------------------------------------------------------------
def _conn(store) -> sqlite3.Connection:
    conn = store if isinstance(store, sqlite3.Connection) else getattr(store, "conn", None)
    if not isinstance(conn, sqlite3.Connection):
        raise TypeError(
            f"expected a RunStore (with .conn) or a sqlite3.Connection, got {type(store).__name__}"
        )
    return conn


def ensure_table(store: RunStore | sqlite3.Connection) -> None:
    """Create ``inloc_rows`` in the run's database if it is not there."""
    _conn(store).executescript(_SCHEMA)


def done_keys(store: RunStore | sqlite3.Connection) -> set[tuple[int, str]]:
    ensure_table(store)
    return {(int(r), q) for r, q in _conn(store).execute(f"SELECT resolution, query FROM {TABLE}")}


def add_row(store: RunStore | sqlite3.Connection, row: InLocRow) -> None:
    """Insert (or replace) one row and commit it."""
    if row.status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {row.status!r}")
    conn = _conn(store)
    with conn:
        conn.execute(
            f"INSERT OR REPLACE INTO {TABLE} VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                int(row.resolution),
                row.query,
                row.status,
                row.reason,
                row.top1,
                int(row.n_inliers),
                None if row.P is None else json.dumps(np.asarray(row.P).tolist()),
                json.dumps([c.to_dict() for c in row.cutouts]),
                float(row.seconds),
            ),
        )


def read_rows(
    store: RunStore | sqlite3.Connection, resolution: int | None = None
) -> list[InLocRow]:
    """Stored rows, ordered by resolution then query."""
    ensure_table(store)
    sql = (
        f"SELECT resolution, query, status, reason, top1, n_inliers, pose, cutouts, "
        f"seconds FROM {TABLE}"
    )
    args: tuple = ()
    if resolution is not None:
        sql += " WHERE resolution = ?"
        args = (int(resolution),)
    sql += " ORDER BY resolution, query"
    return [
        InLocRow(
            int(r[0]),
            r[1],
            r[2],
            r[3],
            r[4],
            int(r[5]),
            None if r[6] is None else np.array(json.loads(r[6]), dtype=float),
            [CutoutResult.from_dict(d) for d in json.loads(r[7])],
            float(r[8]),
        )
        for r in _conn(store).execute(sql, args)
    ]


def stored_resolutions(store: RunStore | sqlite3.Connection) -> list[int]:
    ensure_table(store)
    return [
        int(r[0])
        for r in _conn(store).execute(
            f"SELECT DISTINCT resolution FROM {TABLE} ORDER BY resolution"
        )
    ]


# -- one query ---------------------------------------------------------------------------
@dataclass
class _Cutout:
    image: np.ndarray
    xyz: np.ndarray
    P_after: np.ndarray


class _CutoutCache:
    """The last few cutouts read (image, XYZcut, P_after); read errors are cached too."""

    def __init__(self, root: Path, size: int = 4):
        self.root, self.size = root, size
        self.items: OrderedDict[str, _Cutout | Exception] = OrderedDict()

    def get(self, name: str) -> _Cutout:
        if name not in self.items:
            self.items[name] = self._read(name)
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        self.items.move_to_end(name)
        item = self.items[name]
        if isinstance(item, Exception):
            raise item
        return item

    def _read(self, name: str) -> _Cutout | Exception:
        from xres.data.images import read_image

        try:
            return _Cutout(
                read_image(cutout_path(self.root, name)),
                read_xyzcut(xyz_path(self.root, name)),
                read_alignment(alignment_path(self.root, name)),
            )
        except (XresError, OSError) as exc:
            return exc


def _is_oom(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError":
        return True
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and (
        "out of memory" in text or "can't allocate memory" in text
    )


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


SCAN_CACHE_GB = 4.0


class _DensePV:
    """DensePV scores of (query, cutout, pose). Scans are kept once read, in the world frame
    (float32 XYZ and per-point grey, 16 bytes a point), the least recently used dropped
    beyond ``scan_cache_gb`` (the last one read is always kept); the last ``renders``
    renders are kept, and the query at 1/8 is made once per query."""

    def __init__(
        self, root: Path, backend: str, scan_cache_gb: float = SCAN_CACHE_GB, renders: int = 32
    ):
        self.root, self.backend = Path(root), backend
        self.max_bytes, self.n_renders = int(scan_cache_gb * 2**30), renders
        self.scans: OrderedDict[Path, tuple | Exception] = OrderedDict()
        self.renders: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.query: tuple[tuple, tuple[np.ndarray, np.ndarray]] | None = None
        self.scan_reads = 0

    @staticmethod
    def _lru_put(cache: OrderedDict, key, value, size: int) -> None:
        cache[key] = value
        cache.move_to_end(key)
        while len(cache) > size:
            cache.popitem(last=False)

    def _scan(self, name: str) -> tuple[Path, np.ndarray, np.ndarray]:
        from xres.eval.densepv import rgb2gray, transform

        path = scan_path(self.root, name)
        if path not in self.scans:
            self.scan_reads += 1
            try:
                scan = read_scan(path)
                P_after = read_alignment(alignment_path(self.root, name))
                xyz = transform(scan.xyz, P_after[:3, :3], P_after[:3, 3]).astype(np.float32)
                item: tuple | Exception = (xyz, rgb2gray(scan.rgb).astype(np.float32))
            except (XresError, OSError) as exc:
                item = exc
            self.scans[path] = item
            self._trim_scans(keep=path)
        self.scans.move_to_end(path)
        item = self.scans[path]
        if isinstance(item, Exception):
            raise item
        return (path, *item)

    def _trim_scans(self, keep: Path) -> None:
        def size(item):
            return 0 if isinstance(item, Exception) else sum(a.nbytes for a in item)

        total = sum(size(v) for v in self.scans.values())
        for path in list(self.scans):
            if total <= self.max_bytes:
                break
            if path != keep:
                total -= size(self.scans.pop(path))

    def small_query(self, query: str, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from xres.eval.densepv import small_query

        key = (query, image.shape)
        if self.query is None or self.query[0] != key:
            self.query = (key, small_query(image))
        return self.query[1]

    def score(self, query: str, image: np.ndarray, cutout: str, P: np.ndarray) -> float:
        """The DensePV score of pose ``P`` of ``query`` against ``cutout``'s scan.

        Raises:
            XresError, OSError: the scan or its alignment cannot be read.
        """
        from xres.eval.densepv import densepv_score, render_points

        grey_q, K = self.small_query(query, image)
        h, w = grey_q.shape
        path, xyz, grey = self._scan(cutout)
        key = (path, np.asarray(P, dtype=np.float64).tobytes(), w, h, K.tobytes())
        if key not in self.renders:
            self._lru_put(self.renders, key, render_points(xyz, grey, P, K, w, h), self.n_renders)
        self.renders.move_to_end(key)
        synth, valid = self.renders[key]
        return densepv_score(grey_q, synth, valid, self.backend)


def check_scan_folder(root: str | Path, pipeline: InLocPipeline) -> None:
    """Raise XresError when DensePV is to run and ``root`` has no scan folder."""
    folder = Path(root) / SCAN_DIR
    if pipeline.rank == "densepv" and not folder.is_dir():
        raise XresError(
            f"scan folder not found: {folder} (DensePV renders each cutout's "
            f"scan <floor>/<building>_scan_<scan>.ptx.mat from there); add the "
            f"InLoc scans, or rank by PnP inliers with --inloc-rank inliers"
        )


def localise_query(
    method: Method,
    root: Path,
    query: str,
    cutouts: Sequence[str],
    resolution: int,
    top: int = DEFAULT_TOP,
    pnp: PnPOptions | None = None,
    cache: _CutoutCache | None = None,
    pipeline: InLocPipeline | None = None,
    densepv: _DensePV | None = None,
) -> InLocRow:
    """Localise one query at one resolution against its cutouts (see module docstring).

    ``pipeline`` defaults to :data:`OFFICIAL_PIPELINE`; ``pnp``, when given, replaces its
    PnP settings.
    """
    from xres.data.images import read_image

    pipeline = (pipeline or OFFICIAL_PIPELINE).resolved()
    cache = cache or _CutoutCache(Path(root))
    pnp = pnp or pipeline.pnp_options
    official = pipeline.lifting == "official"
    start = time.perf_counter()
    row = InLocRow(int(resolution), query)
    try:
        image_q = read_image(query_path(root, query))
    except (XresError, OSError) as exc:
        row.status, row.reason = "failed", f"query: {_short(exc)}"
        row.cutouts = [CutoutResult(n, reason="query not read") for n in cutouts]
        return row
    # the query's features once for its cutouts (a method that reuses_features)
    reuse = {"reuse_A": f"query:{query}"} if getattr(method, "reuses_features", False) else {}
    height, width = image_q.shape[:2]
    K = (official_query_intrinsics if official else query_intrinsics)(width, height)
    for name in cutouts:
        res = CutoutResult(name)
        row.cutouts.append(res)
        try:
            cut = cache.get(name)
        except (XresError, OSError) as exc:
            res.reason = _short(exc)
            continue
        try:
            matches = method.match(image_q, cut.image, int(resolution), int(top), **reuse)
        except Exception as exc:  # out of memory is recorded and stops the query
            if _is_oom(exc):
                res.reason = f"out of memory: {_short(exc)}"
                row.status, row.reason = "oom", f"out of memory matching {name}"
                forget = getattr(method, "forget_features", None)
                if forget is not None:  # what it kept for this query, before the next
                    forget()
                break
            raise
        res.n_matches = len(matches)
        if res.n_matches == 0:
            res.reason = "no matches"
            continue
        ch, cw = cut.image.shape[:2]
        lift = lift_keypoints_nearest if official else lift_keypoints
        world, idx = lift(matches.keypoints_B, cut.xyz, cut.P_after, (cw, ch))
        res.n_lifted = int(idx.size)
        if idx.size < pnp.min_matches:
            res.reason = (
                f"{idx.size} of {res.n_matches} matches have depth; PnP needs {pnp.min_matches}"
            )
            continue
        est = estimate_pose(np.asarray(matches.keypoints_A)[idx], world, width, height, pnp, K=K)
        res.n_inliers, res.P, res.reason = est.num_inliers, est.P, est.reason
    if row.status != "oom" and pipeline.rank == "densepv":
        densepv = densepv or _DensePV(Path(root), pipeline.dsift)
        for res in row.cutouts:
            res.score = 0.0  # no pose (or no scan): 0, as in the official code
            if res.P is None:
                continue
            t0 = time.perf_counter()
            try:
                res.score = densepv.score(query, image_q, res.name, res.P)
            except (XresError, OSError) as exc:
                res.reason = f"DensePV: {_short(exc)}"
            res.pv_seconds = time.perf_counter() - t0
    row.seconds = time.perf_counter() - start
    if row.status == "oom":
        return row
    entry = row.to_imglist_entry()
    best = next((c for c in row.cutouts if c.P is not None and c.name == entry.top1), None)
    if best is None:
        row.status = "failed"
        detail = "; ".join(f"{c.name}: {c.reason}" for c in row.cutouts) or "empty shortlist"
        if any(c.P is not None for c in row.cutouts):
            row.reason = (
                f"the best DensePV score ({entry.top1}) has no pose (P{{1}} is NaN): {detail}"
            )
        else:
            row.reason = f"no usable matches (no cutout gave a pose): {detail}"
        row.top1 = entry.top1
    else:
        row.top1, row.n_inliers, row.P = best.name, best.n_inliers, best.P
    return row


# -- the sweep ---------------------------------------------------------------------------
@contextmanager
def _no_progress(total: int, description: str):
    yield lambda n=1, label=None: None


def run_inloc_sweep(
    store: RunStore | sqlite3.Connection,
    method: Method,
    resolutions: Sequence[int],
    root: str | Path,
    shortlist: str | Path,
    gt: str | Path | None = None,
    top: int = DEFAULT_TOP,
    progress: Callable | None = None,
    pnp: PnPOptions | None = None,
    n_cutouts: int = SHORTLIST_TOP,
    only: Collection[tuple[int, str]] | None = None,
    pipeline: InLocPipeline | None = None,
    scan_cache_gb: float = SCAN_CACHE_GB,
) -> InLocSweepResult:
    """Localise every shortlisted query at every resolution, storing each result as made.

    Args:
        store: the run's store (``RunStore``) or a sqlite3 connection.
        method: a Method (``match(query, cutout, resolution, top)``).
        resolutions: longer-side sizes, in order.
        root: the InLoc release folder (``query/``, ``database/``).
        shortlist: ImgList .mat with each query's cutouts (the first ``n_cutouts`` used).
        gt: ground truth .mat; without it the poses are stored and scoring is skipped.
        top: at most this many matches per (query, cutout).
        pnp: PnP settings replacing the pipeline's (default: the pipeline's).
        pipeline: how queries are localised (default :data:`OFFICIAL_PIPELINE`).
        scan_cache_gb: memory for the scans DensePV keeps (does not change a number).
        n_cutouts: cutouts per query taken from the shortlist.
        progress: ``progress(total, description)`` context manager yielding
            ``advance(n=1, label=None)`` (``xres.console.progress``); None for silence.
        only: just these ``(resolution, query)`` keys (a rank's share, see
            :mod:`xres.distributed`); None: every key. The result still has every stored
            row of the requested resolutions.

    Returns:
        Every stored row per requested resolution, and scores when ``gt`` is given.

    Raises:
        XresError: no queries under ``root``, unreadable shortlist or ground truth, no
            scan folder for DensePV, or dense SIFT backend ``vlfeat`` not installed.
    """
    root = Path(root)
    pipeline = (pipeline or OFFICIAL_PIPELINE).resolved()
    find_queries(root)  # structural: the release layout has queries at all
    check_scan_folder(root, pipeline)
    lists = read_shortlist(shortlist, top=n_cutouts)
    gt_map = read_ground_truth(gt) if gt is not None else None
    resolutions = [int(r) for r in resolutions]
    if not resolutions:
        raise XresError("no resolutions to sweep; pass at least one, e.g. --resolutions 1600")
    ensure_table(store)
    done = done_keys(store)
    keys = [(r, q) for r in resolutions for q in lists if only is None or (r, q) in only]
    todo = [key for key in keys if key not in done]
    skipped = len(keys) - len(todo)
    cache = _CutoutCache(root)
    densepv = _DensePV(root, pipeline.dsift, scan_cache_gb) if pipeline.rank == "densepv" else None
    progress = progress or _no_progress
    with progress(len(todo), "InLoc") as advance:
        for r, q in todo:
            row = localise_query(method, root, q, lists[q], r, top, pnp, cache, pipeline, densepv)
            add_row(store, row)
            advance(1, f"InLoc {r}px {q}")
    return collect_result(store, resolutions, lists, gt_map, computed=len(todo), skipped=skipped)


def collect_result(
    store: RunStore | sqlite3.Connection,
    resolutions: Sequence[int],
    lists: dict[str, list[str]],
    gt_map: dict | None,
    computed: int = 0,
    skipped: int = 0,
) -> InLocSweepResult:
    """The stored rows of the shortlisted queries per resolution, scored when ``gt_map``
    (:func:`xres.data.inloc.read_ground_truth`) is given."""
    by_res = {r: [row for row in read_rows(store, r) if row.query in lists] for r in resolutions}
    result = InLocSweepResult(by_res, computed=computed, skipped=skipped)
    if gt_map is None:
        result.note = "no ground truth given (--gt): poses stored, scoring skipped"
    else:
        result.scores = {r: score_entries(result.imglist(r), gt_map) for r in resolutions}
    return result


def score_store(store: RunStore | sqlite3.Connection, gt: str | Path) -> dict[int, InLocScore]:
    """Scores per stored resolution of a run against a ground-truth file."""
    gt_map = read_ground_truth(gt)
    return {
        r: score_entries([row.to_imglist_entry() for row in read_rows(store, r)], gt_map)
        for r in stored_resolutions(store)
    }


def export_results(
    store: RunStore | sqlite3.Connection, out_dir: str | Path, prefix: str = "inloc"
) -> list[Path]:
    """Write ``<prefix>_<res>.mat`` (official ImgList) and ``<prefix>_<res>.txt`` (online
    benchmark: ``name qw qx qy qz tx ty tz``) for each stored resolution."""
    out = Path(out_dir)
    paths = []
    for r in stored_resolutions(store):
        entries = [row.to_imglist_entry() for row in read_rows(store, r)]
        paths.append(write_imglist(out / f"{prefix}_{r}.mat", entries))
        paths.append(write_benchmark_txt(out / f"{prefix}_{r}.txt", entries))
    return paths


def dataset_fingerprint(root: str | Path) -> str:
    """A short hash of the names and sizes of the release files (queries, cutouts, XYZcut
    and alignment files) under ``root``: what a run's results depend on."""
    import hashlib

    root = Path(root)
    h = hashlib.sha256()
    for sub in ("query", "database"):
        for p in sorted((root / sub).rglob("*")):
            if p.is_file():
                h.update(f"{p.relative_to(root).as_posix()}\t{p.stat().st_size}\n".encode())
    return h.hexdigest()[:16]
