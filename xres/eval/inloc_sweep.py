"""The InLoc sweep: per (resolution, query), localise the query against its shortlist.

Per resolution and query: match the query with each of its (at most 10) shortlisted cutouts
through the method at that resolution; lift the cutout keypoints to world points (XYZcut,
bilinear, points without depth dropped; the scan's ``P_after``); robust PnP
(:mod:`xres.eval.pose`); the cutout whose pose has the most inliers comes first (the ImgList
convention: cutouts sorted by inliers, ties in shortlist order; its pose is ``P{1}``).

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

import json
import sqlite3
import time
from collections import OrderedDict
from collections.abc import Callable, Collection, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xres.data.inloc import (NAN_POSE, ImgListEntry, alignment_path, cutout_path,
                             find_queries, query_path, read_alignment, read_ground_truth,
                             read_shortlist, read_xyzcut, write_benchmark_txt,
                             write_imglist, xyz_path)
from xres.errors import XresError
from xres.eval.inloc_score import InLocScore, score_entries
from xres.eval.pose import PnPOptions, estimate_pose, lift_keypoints

TABLE = "inloc_rows"
SHORTLIST_TOP = 10
DEFAULT_TOP = 5000
STATUSES = ("ok", "failed", "oom")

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

    def to_dict(self) -> dict:
        return {"name": self.name, "n_matches": self.n_matches, "n_lifted": self.n_lifted,
                "n_inliers": self.n_inliers,
                "P": None if self.P is None else np.asarray(self.P).tolist(),
                "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict) -> CutoutResult:
        return cls(d["name"], d["n_matches"], d["n_lifted"], d["n_inliers"],
                   None if d["P"] is None else np.array(d["P"], dtype=float), d["reason"])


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

    def to_imglist_entry(self) -> ImgListEntry:
        """The ImgList entry: cutouts sorted by inliers (ties in shortlist order), the
        best first with its pose as ``P{1}``; NaN poses where none was found."""
        order = sorted(range(len(self.cutouts)),
                       key=lambda i: (-(self.cutouts[i].P is not None),
                                      -self.cutouts[i].n_inliers, i))
        cs = [self.cutouts[i] for i in order]
        return ImgListEntry(self.query, [c.name for c in cs],
                            np.array([float(c.n_inliers) for c in cs]),
                            [NAN_POSE.copy() if c.P is None else np.asarray(c.P, float)
                             for c in cs])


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
        raise TypeError(f"expected a RunStore (with .conn) or a sqlite3.Connection, got "
                        f"{type(store).__name__}")
    return conn


def ensure_table(store) -> None:
    """Create ``inloc_rows`` in the run's database if it is not there."""
    _conn(store).executescript(_SCHEMA)


def done_keys(store) -> set[tuple[int, str]]:
    ensure_table(store)
    return {(int(r), q) for r, q in _conn(store).execute(
        f"SELECT resolution, query FROM {TABLE}")}


def add_row(store, row: InLocRow) -> None:
    """Insert (or replace) one row and commit it."""
    if row.status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {row.status!r}")
    conn = _conn(store)
    with conn:
        conn.execute(
            f"INSERT OR REPLACE INTO {TABLE} VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (int(row.resolution), row.query, row.status, row.reason, row.top1,
             int(row.n_inliers), None if row.P is None else json.dumps(
                 np.asarray(row.P).tolist()),
             json.dumps([c.to_dict() for c in row.cutouts]), float(row.seconds)))


def read_rows(store, resolution: int | None = None) -> list[InLocRow]:
    """Stored rows, ordered by resolution then query."""
    ensure_table(store)
    sql = (f"SELECT resolution, query, status, reason, top1, n_inliers, pose, cutouts, "
           f"seconds FROM {TABLE}")
    args: tuple = ()
    if resolution is not None:
        sql += " WHERE resolution = ?"
        args = (int(resolution),)
    sql += " ORDER BY resolution, query"
    return [InLocRow(int(r[0]), r[1], r[2], r[3], r[4], int(r[5]),
                     None if r[6] is None else np.array(json.loads(r[6]), dtype=float),
                     [CutoutResult.from_dict(d) for d in json.loads(r[7])], float(r[8]))
            for r in _conn(store).execute(sql, args)]


def stored_resolutions(store) -> list[int]:
    ensure_table(store)
    return [int(r[0]) for r in _conn(store).execute(
        f"SELECT DISTINCT resolution FROM {TABLE} ORDER BY resolution")]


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
            return _Cutout(read_image(cutout_path(self.root, name)),
                           read_xyzcut(xyz_path(self.root, name)),
                           read_alignment(alignment_path(self.root, name)))
        except (XresError, OSError) as exc:
            return exc


def _is_oom(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError":
        return True
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and ("out of memory" in text
                                              or "can't allocate memory" in text)


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def localise_query(method, root: Path, query: str, cutouts: Sequence[str], resolution: int,
                   top: int = DEFAULT_TOP, pnp: PnPOptions | None = None,
                   cache: _CutoutCache | None = None) -> InLocRow:
    """Localise one query at one resolution against its cutouts (see module docstring)."""
    from xres.data.images import read_image

    cache = cache or _CutoutCache(Path(root))
    pnp = pnp or PnPOptions()
    start = time.perf_counter()
    row = InLocRow(int(resolution), query)
    try:
        image_q = read_image(query_path(root, query))
    except (XresError, OSError) as exc:
        row.status, row.reason = "failed", f"query: {_short(exc)}"
        row.cutouts = [CutoutResult(n, reason="query not read") for n in cutouts]
        return row
    height, width = image_q.shape[:2]
    for name in cutouts:
        res = CutoutResult(name)
        row.cutouts.append(res)
        try:
            cut = cache.get(name)
        except (XresError, OSError) as exc:
            res.reason = _short(exc)
            continue
        try:
            matches = method.match(image_q, cut.image, int(resolution), int(top))
        except Exception as exc:  # out of memory is recorded and stops the query
            if _is_oom(exc):
                res.reason = f"out of memory: {_short(exc)}"
                row.status, row.reason = "oom", f"out of memory matching {name}"
                break
            raise
        res.n_matches = len(matches)
        if res.n_matches == 0:
            res.reason = "no matches"
            continue
        ch, cw = cut.image.shape[:2]
        world, idx = lift_keypoints(matches.keypoints_B, cut.xyz, cut.P_after, (cw, ch))
        res.n_lifted = int(idx.size)
        if idx.size < 4:
            res.reason = f"{idx.size} of {res.n_matches} matches have depth; PnP needs 4"
            continue
        est = estimate_pose(np.asarray(matches.keypoints_A)[idx], world, width, height, pnp)
        res.n_inliers, res.P, res.reason = est.num_inliers, est.P, est.reason
    row.seconds = time.perf_counter() - start
    if row.status == "oom":
        return row
    entry = row.to_imglist_entry()
    best = next((c for c in row.cutouts if c.P is not None and c.name == entry.top1), None)
    if best is None:
        row.status = "failed"
        detail = "; ".join(f"{c.name}: {c.reason}" for c in row.cutouts) or "empty shortlist"
        row.reason = f"no usable matches (no cutout gave a pose): {detail}"
        row.top1 = entry.top1
    else:
        row.top1, row.n_inliers, row.P = best.name, best.n_inliers, best.P
    return row


# -- the sweep ---------------------------------------------------------------------------
@contextmanager
def _no_progress(total: int, description: str):
    yield lambda n=1, label=None: None


def run_inloc_sweep(store, method, resolutions: Sequence[int], root: str | Path,
                    shortlist: str | Path, gt: str | Path | None = None,
                    top: int = DEFAULT_TOP, progress: Callable | None = None,
                    pnp: PnPOptions | None = None,
                    n_cutouts: int = SHORTLIST_TOP,
                    only: Collection[tuple[int, str]] | None = None) -> InLocSweepResult:
    """Localise every shortlisted query at every resolution, storing each result as made.

    Args:
        store: the run's store (``RunStore``) or a sqlite3 connection.
        method: a Method (``match(query, cutout, resolution, top)``).
        resolutions: longer-side sizes, in order.
        root: the InLoc release folder (``query/``, ``database/``).
        shortlist: ImgList .mat with each query's cutouts (the first ``n_cutouts`` used).
        gt: ground truth .mat; without it the poses are stored and scoring is skipped.
        top: at most this many matches per (query, cutout).
        pnp: PnP settings (default :class:`PnPOptions`).
        n_cutouts: cutouts per query taken from the shortlist.
        progress: ``progress(total, description)`` context manager yielding
            ``advance(n=1, label=None)`` (``xres.console.progress``); None for silence.
        only: just these ``(resolution, query)`` keys (a rank's share, see
            :mod:`xres.distributed`); None: every key. The result still has every stored
            row of the requested resolutions.

    Returns:
        Every stored row per requested resolution, and scores when ``gt`` is given.

    Raises:
        XresError: no queries under ``root``, unreadable shortlist or ground truth.
    """
    root = Path(root)
    find_queries(root)  # structural: the release layout has queries at all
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
    progress = progress or _no_progress
    with progress(len(todo), "InLoc") as advance:
        for r, q in todo:
            row = localise_query(method, root, q, lists[q], r, top, pnp, cache)
            add_row(store, row)
            advance(1, f"InLoc {r}px {q}")
    return collect_result(store, resolutions, lists, gt_map, computed=len(todo),
                          skipped=skipped)


def collect_result(store, resolutions: Sequence[int], lists: dict[str, list[str]],
                   gt_map: dict | None, computed: int = 0,
                   skipped: int = 0) -> InLocSweepResult:
    """The stored rows of the shortlisted queries per resolution, scored when ``gt_map``
    (:func:`xres.data.inloc.read_ground_truth`) is given."""
    by_res = {r: [row for row in read_rows(store, r) if row.query in lists]
              for r in resolutions}
    result = InLocSweepResult(by_res, computed=computed, skipped=skipped)
    if gt_map is None:
        result.note = "no ground truth given (--gt): poses stored, scoring skipped"
    else:
        result.scores = {r: score_entries(result.imglist(r), gt_map) for r in resolutions}
    return result


def score_store(store, gt: str | Path) -> dict[int, InLocScore]:
    """Scores per stored resolution of a run against a ground-truth file."""
    gt_map = read_ground_truth(gt)
    return {r: score_entries([row.to_imglist_entry() for row in read_rows(store, r)], gt_map)
            for r in stored_resolutions(store)}


def export_results(store, out_dir: str | Path, prefix: str = "inloc") -> list[Path]:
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
