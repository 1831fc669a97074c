"""The run store: one SQLite file per sweep run (stdlib ``sqlite3``, WAL journal).

A *run* is a folder, e.g. ``xres-runs/<name>/``::

    results.sqlite   manifest + one row per (resolution, pair)
    matches/         optional npz per pair (``--save-matches``): <resolution>/<seq>/1-<k>.npz

Everywhere a RUN argument is accepted, the folder or its ``results.sqlite`` may be given
(:func:`resolve_run`).

API::

    store = RunStore.create(path, manifest)   # new run; refuses if one is already there
    store = RunStore.open(path)               # existing run (folder or .sqlite)
    store.manifest                            # dict, JSON values (see MANIFEST_KEYS)
    store.check_compatible(manifest)          # XresError naming the keys that differ
    store.done_keys()                         # {(resolution, pair), ...} already stored
    store.add_row(PairRow(...))               # inserts and COMMITS this one row
    store.delete_rows(("oom", "failed"))      # deletes rows of these statuses (--retry)
    store.rows(resolution=None)               # [PairRow], ordered by resolution, pair
    store.resolutions()                       # sorted resolutions that have rows
    store.conn                                # the sqlite3.Connection: other tables may be
                                              # added to the same file (e.g. ``inloc_rows``)
    store.folder, store.db_path, store.matches_dir
    store.close()  /  with RunStore.open(p) as store: ...

Every row commits on its own, so a sweep killed at any moment loses at most the pair that was
being computed, and a rerun skips exactly the keys in ``done_keys()`` (the primary key
``(resolution, pair)`` makes a duplicate impossible). All statuses count as done: a pair that
failed (corrupt file) or ran out of memory is not retried by a plain resume; ``xres sweep
--resume RUN --retry oom,failed`` deletes those rows (:meth:`RunStore.delete_rows`) so that
the resume computes them again.

Manifest keys written by ``xres sweep`` (all JSON-serialisable): ``method`` (name),
``method_config`` (``method.describe()``: checkpoint sha256 and config for xrcnet),
``dataset`` (name), ``dataset_fingerprint``, ``dataset_info`` (root, sequence list, ...),
``resolutions`` (list[int]), ``top``, ``device``, ``xres_version``, ``torch_version``,
``created`` (ISO time), ``peak_memory`` (what ``peak_mem_bytes`` measures), ``pairs`` (the
selected pairs, ``[[name, split], ...]``: what a complete resolution has), ``protocol``
(``xres`` or ``official``: how matches are scaled back to native pixels, see
:mod:`xres.eval.protocol`), ``evaluation`` (the fixed settings of the evaluation code that
change numbers: the homography RANSAC, InLoc's shortlist). The keys in
``IDENTITY_KEYS`` define the results: resuming with any of them different is refused. A key
added after runs existed is read from an older manifest that lacks it as the value that run
was made with (``LEGACY_IDENTITY``, or the ``legacy`` the caller passes).

Rows (:class:`PairRow`): ``correct[t-1]`` is the number of the ``n_matches`` stored matches
whose reprojection error is <= t px (t = 1..10, native pixels of image k). ``h_error`` is the
mean corner error (native px of image k) of the RANSAC homography estimated from the matches
(``inf``: fewer than 4 matches or RANSAC failed; ``None``: not computed, e.g. a row of a store
made before schema version 2, whose ``pair_rows`` gets the column when the store is opened).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict, dataclass, field
from pathlib import Path

from xres.errors import XresError

DB_NAME = "results.sqlite"
MATCHES_DIR = "matches"
SCHEMA_VERSION = 2  # 2: pair_rows.h_error
THRESHOLDS = tuple(range(1, 11))
STATUSES = ("ok", "failed", "oom")
IDENTITY_KEYS = ("method", "method_config", "dataset", "dataset_fingerprint", "resolutions",
                 "top", "device", "protocol", "evaluation")
# identity keys that runs made before them lack, and the value such a run was made with
# ("evaluation" depends on the dataset: the sweep passes it, see xres.eval.sweep)
LEGACY_IDENTITY = {"protocol": "xres"}
PAIR_COLUMNS = ("resolution", "pair", "split", "status", "reason", "n_matches", "correct",
                "seconds", "peak_mem_bytes", "matches_path", "h_error")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS manifest (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL              -- JSON
);
CREATE TABLE IF NOT EXISTS pair_rows (
    resolution     INTEGER NOT NULL,
    pair           TEXT    NOT NULL, -- 'v_abc/1-2'
    split          TEXT    NOT NULL CHECK (split IN ('i', 'v')),
    status         TEXT    NOT NULL CHECK (status IN ('ok', 'failed', 'oom')),
    reason         TEXT,
    n_matches      INTEGER NOT NULL,
    correct        TEXT    NOT NULL, -- JSON list of 10 ints, thresholds 1..10 px
    seconds        REAL    NOT NULL,
    peak_mem_bytes INTEGER,
    matches_path   TEXT,             -- relative to the run folder
    h_error        REAL,             -- homography corner error, px (NULL: not computed)
    PRIMARY KEY (resolution, pair)
);
"""


@dataclass
class PairRow:
    """One (resolution, pair) result. ``correct`` has 10 counts for thresholds 1..10 px."""

    resolution: int
    pair: str
    split: str
    status: str = "ok"
    reason: str | None = None
    n_matches: int = 0
    correct: list[int] = field(default_factory=lambda: [0] * len(THRESHOLDS))
    seconds: float = 0.0
    peak_mem_bytes: int | None = None
    matches_path: str | None = None
    h_error: float | None = None

    def __post_init__(self) -> None:
        if self.split not in ("i", "v"):
            raise ValueError(f"split must be 'i' or 'v', got {self.split!r}")
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        self.correct = [int(c) for c in self.correct]
        if len(self.correct) != len(THRESHOLDS):
            raise ValueError(f"correct must have {len(THRESHOLDS)} counts, "
                             f"got {len(self.correct)}")

    def to_dict(self) -> dict:
        return asdict(self)


def resolve_run(path: str | Path) -> Path:
    """The run folder of a RUN argument (the folder itself or its ``results.sqlite``)."""
    path = Path(path).expanduser()
    if path.suffix in (".sqlite", ".db") or path.is_file():
        return path.parent
    return path


class RunStore:
    """A run's SQLite store. Use :meth:`create` or :meth:`open`, not the constructor."""

    def __init__(self, folder: Path, conn: sqlite3.Connection):
        self.folder = folder
        self.db_path = folder / DB_NAME
        self.matches_dir = folder / MATCHES_DIR
        self.conn = conn

    # -- opening -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, manifest: dict, journal: str = "wal") -> RunStore:
        """Create a new run at ``path`` (folder or .sqlite) with ``manifest``; ``journal``:
        SQLite journal mode (``wal``, or ``delete`` for files written from several hosts).

        Raises:
            XresError: a run already exists there, or the folder cannot be written.
        """
        folder = resolve_run(path)
        if (folder / DB_NAME).exists():
            raise XresError(f"a run already exists at {folder}; resume it with --resume "
                            f"{folder} or choose another name with --run NEWNAME")
        try:
            folder.mkdir(parents=True, exist_ok=True)
            conn = _connect(folder / DB_NAME, journal)
        except (OSError, sqlite3.Error) as exc:
            raise XresError(f"cannot write the run folder {folder}: {exc}; choose a writable "
                            f"place with --runs-dir DIR") from None
        try:
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            with conn:
                conn.executemany("INSERT OR REPLACE INTO manifest VALUES (?, ?)",
                                 [(k, json.dumps(v)) for k, v in manifest.items()])
        except sqlite3.Error as exc:
            conn.close()
            raise XresError(f"cannot write the run store {folder / DB_NAME}: {exc}; choose "
                            f"a writable place with --runs-dir DIR") from None
        return cls(folder, conn)

    @classmethod
    def open(cls, path: str | Path, journal: str = "wal") -> RunStore:
        """Open an existing run (folder or its results.sqlite); ``journal`` as in
        :meth:`create`.

        Raises:
            FileNotFoundError: no run there.
            XresError: the file is not an xres run store.
        """
        folder = resolve_run(path)
        db = folder / DB_NAME
        if not db.exists():
            raise FileNotFoundError(f"no xres run at {folder} (expected {db}); list runs "
                                    f"with 'ls xres-runs' or start one with 'xres sweep'")
        try:
            conn = _connect(db, journal)
            tables = {r[0] for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.Error as exc:
            raise XresError(f"{db} is not a readable xres run store: {exc}") from None
        if not {"manifest", "pair_rows"} <= tables:
            conn.close()
            raise XresError(f"{db} is not an xres run store (tables manifest and pair_rows "
                            f"missing)")
        _migrate(conn)
        return cls(folder, conn)

    @staticmethod
    def exists(path: str | Path) -> bool:
        return (resolve_run(path) / DB_NAME).exists()

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- manifest ------------------------------------------------------------------------
    @property
    def manifest(self) -> dict:
        return {k: json.loads(v) for k, v in self.conn.execute("SELECT key, value FROM manifest")}

    def set_manifest(self, key: str, value) -> None:
        """Add or change one manifest entry (not an identity key of a run with rows)."""
        with self.conn:
            self.conn.execute("INSERT OR REPLACE INTO manifest VALUES (?, ?)",
                              (key, json.dumps(value)))

    def check_compatible(self, manifest: dict, keys: tuple[str, ...] = IDENTITY_KEYS,
                         legacy: dict | None = None) -> None:
        """Refuse (XresError) when ``manifest`` differs from the stored one on ``keys``.

        A key a manifest lacks counts as ``legacy[key]`` (default ``LEGACY_IDENTITY``): the
        value runs made before that key existed were made with.
        """
        stored = with_legacy(self.manifest, legacy)
        manifest = with_legacy(manifest, legacy)
        differ = identity_differences(stored, manifest, keys)
        if differ:
            detail = "; ".join(f"{k}: stored {_short(stored.get(k))}, now "
                               f"{_short(manifest.get(k))}" for k in differ)
            raise XresError(f"run {self.folder} was made with other settings ({detail}); "
                            f"start a new run with --run NEWNAME (nothing stored was changed)")

    # -- rows ----------------------------------------------------------------------------
    def done_keys(self) -> set[tuple[int, str]]:
        return {(int(r), p) for r, p in self.conn.execute(
            "SELECT resolution, pair FROM pair_rows")}

    def add_row(self, row: PairRow) -> None:
        """Insert (or replace) one row and commit it."""
        with self.conn:
            self.conn.execute(
                f"INSERT OR REPLACE INTO pair_rows ({', '.join(PAIR_COLUMNS)}) VALUES "
                f"({', '.join('?' * len(PAIR_COLUMNS))})",
                (int(row.resolution), row.pair, row.split, row.status, row.reason,
                 int(row.n_matches), json.dumps([int(c) for c in row.correct]),
                 float(row.seconds),
                 None if row.peak_mem_bytes is None else int(row.peak_mem_bytes),
                 row.matches_path, None if row.h_error is None else float(row.h_error)))

    def delete_rows(self, statuses, table: str = "pair_rows") -> dict[str, int]:
        """Delete (one transaction) the rows of ``table`` (``pair_rows``, or another table
        of this file with a ``status`` column, e.g. ``inloc_rows``) whose status is one of
        ``statuses``; returns the number deleted per status."""
        statuses = tuple(statuses)
        bad = [s for s in statuses if s not in STATUSES]
        if bad:
            raise ValueError(f"statuses must be among {STATUSES}, got {bad}")
        tables = {r[0] for r in self.conn.execute(
            "SELECT name FROM sqlite_master WHERE type='table'")}
        if table not in tables:
            return dict.fromkeys(statuses, 0)
        counts = {}
        with self.conn:
            for status in statuses:
                counts[status] = self.conn.execute(
                    f'DELETE FROM "{table}" WHERE status = ?', (status,)).rowcount
        return counts

    def rows(self, resolution: int | None = None) -> list[PairRow]:
        # a store opened read-only before its migration has no h_error column: NULL
        h_error = "h_error" if "h_error" in pair_columns(self.conn) else "NULL"
        sql = ("SELECT resolution, pair, split, status, reason, n_matches, correct, seconds, "
               f"peak_mem_bytes, matches_path, {h_error} FROM pair_rows")
        args: tuple = ()
        if resolution is not None:
            sql += " WHERE resolution = ?"
            args = (int(resolution),)
        sql += " ORDER BY resolution, pair"
        return [PairRow(resolution=r[0], pair=r[1], split=r[2], status=r[3], reason=r[4],
                        n_matches=r[5], correct=json.loads(r[6]), seconds=r[7],
                        peak_mem_bytes=r[8], matches_path=r[9], h_error=r[10])
                for r in self.conn.execute(sql, args)]

    def resolutions(self) -> list[int]:
        return [int(r[0]) for r in self.conn.execute(
            "SELECT DISTINCT resolution FROM pair_rows ORDER BY resolution")]


def with_legacy(stored: dict, legacy: dict | None = None) -> dict:
    """``stored`` with the identity keys it lacks set to their legacy values."""
    legacy = LEGACY_IDENTITY if legacy is None else {**LEGACY_IDENTITY, **legacy}
    return {**{k: v for k, v in legacy.items() if k not in stored}, **stored}


def identity_differences(stored: dict, manifest: dict,
                         keys: tuple[str, ...] = IDENTITY_KEYS) -> list[str]:
    """The identity keys on which two manifests differ (missing keys read as None)."""
    return [k for k in keys if _canon(stored.get(k)) != _canon(manifest.get(k))]


def pair_columns(conn: sqlite3.Connection, schema: str = "main") -> list[str]:
    return [r[1] for r in conn.execute(f"PRAGMA {schema}.table_info(pair_rows)")]


def _migrate(conn: sqlite3.Connection) -> None:
    """Schema 1 -> 2: add the nullable ``h_error`` column (old rows: not computed). A store
    that cannot be written (read-only file) stays as it is and reads ``h_error`` as None."""
    if "h_error" in pair_columns(conn):
        return
    try:
        with conn:
            conn.execute("ALTER TABLE pair_rows ADD COLUMN h_error REAL")
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    except sqlite3.OperationalError:
        pass


def _connect(db: Path, journal: str = "wal") -> sqlite3.Connection:
    if journal not in ("wal", "delete"):
        raise ValueError(f"journal must be 'wal' or 'delete', got {journal!r}")
    conn = sqlite3.connect(str(db), timeout=30)
    conn.execute(f"PRAGMA journal_mode={journal.upper()}")
    conn.execute("PRAGMA synchronous=NORMAL")
    return conn


def _canon(value) -> str:
    return json.dumps(value, sort_keys=True)


def _short(value, n: int = 60) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= n else text[: n - 3] + "..."
