"""The run store: one SQLite file per sweep run (stdlib ``sqlite3``, WAL journal).

A *run* is a folder, e.g. ``xres-runs/<name>/``::

    results.sqlite   manifest + one row per (resolution, pair)
    matches/         optional npz per pair (``--save-matches``): <resolution>/<seq>/1-<k>.npz

Everywhere a RUN argument is accepted, the folder or its ``results.sqlite`` may be given
(:func:`resolve_run`).

API::

    store = RunStore.create(path, manifest)   # new run; refuses if one is already there
    store = RunStore.open(path)               # existing run (folder or .sqlite)
    store = RunStore.open(path, readonly=True)  # for report/plot: needs no write access
    RunStore.is_blank(path)                   # a store whose creation never finished
    store.lock()                              # one writer per run (XresError if another)
    store.check_files(root, files)            # refuse content changed since the run began
    store.manifest                            # dict, JSON values (see MANIFEST_KEYS)
    store.check_compatible(manifest)          # XresError naming the keys that differ
    store.done_keys()                         # {(resolution, pair), ...} already stored
    store.add_row(PairRow(...))               # inserts and COMMITS this one row
    store.delete_rows(("oom", "failed"))      # deletes rows of these statuses (--retry)
    store.rows(resolution=None)               # [PairRow], ordered by resolution, pair
    store.add_cost(resolution, load_wait_s)   # the sweep's loader wait, summed per resolution
    store.costs()                             # {resolution: {"load_wait_s": s}}
    store.resolutions()                       # sorted resolutions that have rows
    store.conn                                # the sqlite3.Connection: other tables may be
                                              # added to the same file (e.g. ``inloc_rows``)
    store.folder, store.db_path, store.matches_dir
    store.close()  /  with RunStore.open(p) as store: ...

Creation is atomic: the schema and manifest are written into a temporary file that is
renamed to ``results.sqlite`` once complete, so a kill or a full disk during creation leaves
no half-made store (and one left by an older xres, with no manifest and no rows, counts as
blank: the same command makes it again). A sweep holds ``fcntl.flock`` on ``<run>/.lock``
(released by the kernel when the process dies), so a second sweep on the same run is
refused at once. The content of the dataset files is fingerprinted in the table
``dataset_files`` (blake2b per file, re-read only when its size or mtime changed), so a resume
on files changed since the run began is refused, naming them. Stored content is checked when
read: bad JSON, wrong lengths or an unknown status are one error naming the file.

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

import hashlib
import json
import os
import sqlite3
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from xres.errors import XresError

DB_NAME = "results.sqlite"
MATCHES_DIR = "matches"
SCHEMA_VERSION = 2  # 2: pair_rows.h_error
THRESHOLDS = tuple(range(1, 11))
STATUSES = ("ok", "failed", "oom")
IDENTITY_KEYS = (
    "method",
    "method_config",
    "dataset",
    "dataset_fingerprint",
    "resolutions",
    "top",
    "device",
    "protocol",
    "evaluation",
)
# identity keys that runs made before them lack, and the value such a run was made with
# ("evaluation" depends on the dataset: the sweep passes it, see xres.eval.sweep)
LEGACY_IDENTITY = {"protocol": "xres"}
PAIR_COLUMNS = (
    "resolution",
    "pair",
    "split",
    "status",
    "reason",
    "n_matches",
    "correct",
    "seconds",
    "peak_mem_bytes",
    "matches_path",
    "h_error",
)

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
LOCK_NAME = ".lock"
COSTS_TABLE = "sweep_costs"
_COSTS_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS {COSTS_TABLE} (
    resolution  INTEGER PRIMARY KEY,
    load_wait_s REAL NOT NULL       -- seconds the sweep waited for its loader, all calls
);
"""
FILES_TABLE = "dataset_files"
_FILES_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS {FILES_TABLE} (
    path     TEXT PRIMARY KEY,       -- relative to the dataset root
    size     INTEGER NOT NULL,
    mtime_ns INTEGER NOT NULL,
    digest   TEXT NOT NULL           -- blake2b (16 bytes, hex) of the content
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
            raise ValueError(f"correct must have {len(THRESHOLDS)} counts, got {len(self.correct)}")

    def to_dict(self) -> dict:
        return asdict(self)


def resolve_run(path: str | Path) -> Path:
    """The run folder of a RUN argument (the folder itself or its ``results.sqlite``)."""
    path = Path(path).expanduser()
    if path.suffix in (".sqlite", ".db") or path.is_file():
        return path.parent
    return path


def resolve_db(path: str | Path) -> Path:
    """The store file of a RUN argument: the file itself when one is named (``X.sqlite``),
    else the folder's ``results.sqlite``."""
    path = Path(path).expanduser()
    if path.suffix in (".sqlite", ".db") or path.is_file():
        return path
    return path / DB_NAME


def explain_sqlite_error(exc: BaseException, db: str | Path | None = None) -> str:
    """One line for an SQLite error: what happened to which file, and what to do."""
    where = f" {db}" if db is not None else ""
    text = " ".join(str(exc).split()) or type(exc).__name__
    low = text.lower()
    if "locked" in low or "busy" in low:
        return (
            f"the run store{where} is locked by another process ({text}); wait for it "
            f"to finish, then rerun the same command (stored rows are kept)"
        )
    if "full" in low:
        return (
            f"the disk holding the run store{where} is full ({text}); free some space, "
            f"then rerun the same command to continue (stored rows are kept)"
        )
    if "readonly" in low or "read-only" in low:
        return (
            f"the run store{where} cannot be written ({text}); make it writable or "
            f"copy the run folder somewhere writable and resume it there"
        )
    if "not a database" in low or "malformed" in low:
        return (
            f"the run store{where} is damaged ({text}); restore it from a copy or "
            f"start a new run with --run NEWNAME"
        )
    return f"the run store{where} failed ({text}); stored rows are kept"


class RunStore:
    """A run's SQLite store. Use :meth:`create` or :meth:`open`, not the constructor."""

    def __init__(self, folder: Path, conn: sqlite3.Connection, db_path: Path | None = None):
        self.folder = folder
        self.db_path = db_path or folder / DB_NAME
        self.matches_dir = folder / MATCHES_DIR
        self.conn = conn
        self._lock = None  # the open lock file while this store holds the run's lock

    # -- opening -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, manifest: dict, journal: str = "wal") -> RunStore:
        """Create a new run at ``path`` (folder or .sqlite) with ``manifest``; ``journal``:
        SQLite journal mode (``wal``, or ``delete`` for files written from several hosts).

        Raises:
            XresError: a run already exists there, or the folder cannot be written.
        """
        folder = resolve_run(path)
        db = folder / DB_NAME
        if db.exists() and not cls.is_blank(folder):
            raise XresError(
                f"a run already exists at {folder}; resume it with --resume "
                f"{folder} or choose another name with --run NEWNAME"
            )
        tmp = folder / f".{DB_NAME}.creating-{os.getpid()}"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp.unlink(missing_ok=True)
            conn = sqlite3.connect(str(tmp), timeout=30)
        except (OSError, sqlite3.Error) as exc:
            raise XresError(
                f"cannot write the run folder {folder}: {exc}; choose a writable "
                f"place with --runs-dir DIR"
            ) from None
        try:  # the whole store in a temporary file, renamed into place once complete
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            with conn:
                conn.executemany(
                    "INSERT OR REPLACE INTO manifest VALUES (?, ?)",
                    [(k, json.dumps(v)) for k, v in manifest.items()],
                )
            conn.close()
            for leftover in (db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
                leftover.unlink(missing_ok=True)  # of a blank store being replaced
            os.replace(tmp, db)
            conn = _connect(db, journal)
        except (OSError, sqlite3.Error) as exc:
            conn.close()
            tmp.unlink(missing_ok=True)
            raise XresError(
                f"cannot write the run store {db}: {exc}; free some space or "
                f"choose a writable place with --runs-dir DIR"
            ) from None
        return cls(folder, conn)

    @classmethod
    def open(cls, path: str | Path, journal: str = "wal", readonly: bool = False) -> RunStore:
        """Open an existing run (folder, its results.sqlite, or another .sqlite file);
        ``journal`` as in :meth:`create`.

        ``readonly``: for reading (report, plot): opened with SQLite's ``mode=ro``, so a run
        the user may read but not write works, and nothing is written (not even the schema
        migration: rows then read ``h_error`` as None).

        Raises:
            FileNotFoundError: no run there.
            XresError: the file is not an xres run store.
        """
        folder = resolve_run(path)
        db = resolve_db(path)
        if not db.exists():
            raise FileNotFoundError(
                f"no xres run at {folder} (expected {db}); list runs "
                f"with 'ls xres-runs' or start one with 'xres sweep'"
            )
        try:
            conn = _connect_readonly(db) if readonly else _connect(db, journal)
            tables = _tables(conn)
        except sqlite3.Error as exc:
            raise XresError(f"{db} is not a readable xres run store: {exc}") from None
        if not {"manifest", "pair_rows"} <= tables:
            conn.close()
            blank = (
                " (its creation was interrupted: rerun the command that made it)"
                if not tables
                else ""
            )
            raise XresError(
                f"{db} is not an xres run store (tables manifest and pair_rows missing){blank}"
            )
        if not readonly:
            _migrate(conn)
        store = cls(folder, conn, db)
        store.manifest  # noqa: B018 - checks its JSON now, naming the file
        return store

    @staticmethod
    def exists(path: str | Path) -> bool:
        return resolve_db(path).exists()

    @staticmethod
    def is_blank(path: str | Path) -> bool:
        """Whether the store there holds nothing: zero bytes, no tables, or neither manifest
        nor rows (a creation killed by an older xres). Such a store is made again."""
        db = resolve_db(path)
        if not db.exists():
            return False
        if db.stat().st_size == 0:
            return True
        try:
            conn = _connect_readonly(db)
            try:
                tables = _tables(conn)
                if not tables:
                    return True
                if not {"manifest", "pair_rows"} <= tables:
                    return False
                n = conn.execute(
                    "SELECT (SELECT COUNT(*) FROM manifest) + (SELECT COUNT(*) FROM pair_rows)"
                ).fetchone()[0]
                return n == 0
            finally:
                conn.close()
        except sqlite3.Error:
            return False

    @classmethod
    def open_for_writing(cls, path: str | Path, manifest: dict) -> tuple[RunStore, bool]:
        """(store, created): the run there, made with ``manifest`` when there is none or
        only a blank one, with its write lock held (taken before anything is created).

        Raises:
            XresError: another process holds the run's lock, or the folder is not writable.
        """
        folder = resolve_run(path)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise XresError(
                f"cannot write the run folder {folder}: {exc}; choose a writable "
                f"place with --runs-dir DIR"
            ) from None
        lock = _acquire_lock(folder)
        try:
            if cls.exists(folder) and not cls.is_blank(folder):
                store, created = cls.open(folder), False
            else:
                store, created = cls.create(folder, manifest), True
        except BaseException:
            lock.close()
            raise
        store._lock = lock
        return store, created

    def lock(self) -> None:
        """Hold the run's write lock (``<run>/.lock``; released at close, or by the kernel
        when the process dies).

        Raises:
            XresError: another process holds it.
        """
        if self._lock is None:
            self._lock = _acquire_lock(self.folder)

    def close(self) -> None:
        self.conn.close()
        if self._lock is not None:
            self._lock.close()  # releases the flock
            self._lock = None

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- manifest ------------------------------------------------------------------------
    @property
    def manifest(self) -> dict:
        out = {}
        for key, value in self.conn.execute("SELECT key, value FROM manifest"):
            try:
                out[key] = json.loads(value)
            except (TypeError, ValueError):
                raise XresError(
                    f"{self.db_path} is damaged: manifest entry {key!r} is not "
                    f"JSON; restore the file from a copy or start a new run "
                    f"with --run NEWNAME"
                ) from None
        return out

    def set_manifest(self, key: str, value: object) -> None:
        """Add or change one manifest entry (not an identity key of a run with rows)."""
        try:
            with self.conn:
                self.conn.execute(
                    "INSERT OR REPLACE INTO manifest VALUES (?, ?)", (key, json.dumps(value))
                )
        except sqlite3.Error as exc:
            raise XresError(explain_sqlite_error(exc, self.db_path)) from None

    def check_compatible(
        self, manifest: dict, keys: tuple[str, ...] = IDENTITY_KEYS, legacy: dict | None = None
    ) -> None:
        """Refuse (XresError) when ``manifest`` differs from the stored one on ``keys``.

        A key a manifest lacks counts as ``legacy[key]`` (default ``LEGACY_IDENTITY``): the
        value runs made before that key existed were made with.
        """
        stored = with_legacy(self.manifest, legacy)
        manifest = with_legacy(manifest, legacy)
        differ = identity_differences(stored, manifest, keys)
        if differ:
            detail = "; ".join(
                f"{k}: stored {_short(stored.get(k))}, now {_short(manifest.get(k))}"
                for k in differ
            )
            raise XresError(
                f"run {self.folder} was made with other settings ({detail}); "
                f"start a new run with --run NEWNAME (nothing stored was changed)"
            )

    # -- rows ----------------------------------------------------------------------------
    def done_keys(self) -> set[tuple[int, str]]:
        try:
            return {
                (int(r), str(p))
                for r, p in self.conn.execute("SELECT resolution, pair FROM pair_rows")
            }
        except (TypeError, ValueError):
            raise XresError(
                f"{self.db_path} is damaged: a row's resolution is not an "
                f"integer; restore the file from a copy or delete that row"
            ) from None

    def add_row(self, row: PairRow) -> None:
        """Insert (or replace) one row and commit it.

        Raises:
            XresError: SQLite could not write (locked, disk full, read-only), saying what to
                do; the rows committed before are kept.
        """
        try:
            with self.conn:
                self.conn.execute(
                    f"INSERT OR REPLACE INTO pair_rows ({', '.join(PAIR_COLUMNS)}) VALUES "
                    f"({', '.join('?' * len(PAIR_COLUMNS))})",
                    (
                        int(row.resolution),
                        row.pair,
                        row.split,
                        row.status,
                        row.reason,
                        int(row.n_matches),
                        json.dumps([int(c) for c in row.correct]),
                        float(row.seconds),
                        None if row.peak_mem_bytes is None else int(row.peak_mem_bytes),
                        row.matches_path,
                        None if row.h_error is None else float(row.h_error),
                    ),
                )
        except sqlite3.Error as exc:
            raise XresError(explain_sqlite_error(exc, self.db_path)) from None

    def delete_rows(self, statuses: Iterable[str], table: str = "pair_rows") -> dict[str, int]:
        """Delete (one transaction) the rows of ``table`` (``pair_rows``, or another table
        of this file with a ``status`` column, e.g. ``inloc_rows``) whose status is one of
        ``statuses``; returns the number deleted per status."""
        statuses = tuple(statuses)
        bad = [s for s in statuses if s not in STATUSES]
        if bad:
            raise ValueError(f"statuses must be among {STATUSES}, got {bad}")
        if table not in _tables(self.conn):
            return dict.fromkeys(statuses, 0)
        counts = {}
        try:
            with self.conn:
                for status in statuses:
                    counts[status] = self.conn.execute(
                        f'DELETE FROM "{table}" WHERE status = ?', (status,)
                    ).rowcount
        except sqlite3.Error as exc:
            raise XresError(explain_sqlite_error(exc, self.db_path)) from None
        return counts

    # -- costs ---------------------------------------------------------------------------
    def add_cost(self, resolution: int, load_wait_s: float) -> None:
        """Add the seconds one sweep call waited for its loader at ``resolution`` (a resume
        adds its own) and commit."""
        try:
            with self.conn:
                self.conn.execute(_COSTS_SCHEMA)
                self.conn.execute(
                    f"INSERT INTO {COSTS_TABLE} (resolution, load_wait_s) VALUES (?, ?) "
                    f"ON CONFLICT(resolution) DO UPDATE SET "
                    f"load_wait_s = load_wait_s + excluded.load_wait_s",
                    (int(resolution), float(load_wait_s)),
                )
        except sqlite3.Error as exc:
            raise XresError(explain_sqlite_error(exc, self.db_path)) from None

    def costs(self) -> dict[int, dict]:
        """``{resolution: {"load_wait_s": seconds}}`` (empty for a run made before them)."""
        if COSTS_TABLE not in _tables(self.conn):
            return {}
        return {
            int(r): {"load_wait_s": float(w)}
            for r, w in self.conn.execute(f"SELECT resolution, load_wait_s FROM {COSTS_TABLE}")
        }

    def rows(self, resolution: int | None = None) -> list[PairRow]:
        # a store opened read-only before its migration has no h_error column: NULL
        h_error = "h_error" if "h_error" in pair_columns(self.conn) else "NULL"
        sql = (
            "SELECT resolution, pair, split, status, reason, n_matches, correct, seconds, "
            f"peak_mem_bytes, matches_path, {h_error} FROM pair_rows"
        )
        args: tuple = ()
        if resolution is not None:
            sql += " WHERE resolution = ?"
            args = (int(resolution),)
        sql += " ORDER BY resolution, pair"
        return [self._row(r) for r in self.conn.execute(sql, args)]

    def _row(self, r: tuple) -> PairRow:
        """A stored row, checked: damaged content is an XresError naming the file."""
        try:
            correct = json.loads(r[6])
            if not isinstance(correct, list):
                raise ValueError(f"correct is {type(correct).__name__}, expected a list")
            row = PairRow(
                resolution=int(r[0]),
                pair=str(r[1]),
                split=r[2],
                status=r[3],
                reason=r[4],
                n_matches=int(r[5]),
                correct=correct,
                seconds=float(r[7]),
                peak_mem_bytes=r[8],
                matches_path=r[9],
                h_error=None if r[10] is None else float(r[10]),
            )
            if row.n_matches < 0 or any(c < 0 or c > row.n_matches for c in row.correct):
                raise ValueError(f"counts {row.correct} do not fit {row.n_matches} matches")
        except (TypeError, ValueError) as exc:
            raise XresError(
                f"{self.db_path} is damaged: row ({r[0]}, {r[1]}): {exc}; "
                f"restore the file from a copy or delete that row"
            ) from None
        return row

    # -- content of the dataset's files --------------------------------------------------
    def check_files(
        self, root: str | Path, files: Iterable[str | Path], readonly: bool = False
    ) -> None:
        """Refuse (XresError, naming them) files whose content changed since the run
        recorded them; record the new ones. A file is re-read only when its size or mtime
        differs from the recorded one."""
        root = Path(root)
        try:
            self.conn.executescript(_FILES_SCHEMA)
            known = {
                p: (size, mtime, digest)
                for p, size, mtime, digest in self.conn.execute(
                    f"SELECT path, size, mtime_ns, digest FROM {FILES_TABLE}"
                )
            }
        except sqlite3.Error as exc:
            raise XresError(explain_sqlite_error(exc, self.db_path)) from None
        changed, updates = [], []
        for f in sorted({Path(f) for f in files}):
            try:
                stat = f.stat()
            except OSError:
                continue  # a missing file fails its pairs (and changes the fingerprint)
            rel = f.relative_to(root).as_posix() if f.is_relative_to(root) else str(f)
            old = known.get(rel)
            if old is not None and old[:2] == (stat.st_size, stat.st_mtime_ns):
                continue
            digest = file_digest(f)
            if old is not None and old[2] != digest:
                changed.append(rel)
            else:
                updates.append((rel, stat.st_size, stat.st_mtime_ns, digest))
        if changed:
            shown = ", ".join(changed[:5]) + (
                f", ... {len(changed) - 5} more" if len(changed) > 5 else ""
            )
            raise XresError(
                f"run {self.folder} was computed on other content: {len(changed)} "
                f"file(s) of {root} changed since ({shown}); restore them, or "
                f"start a new run with --run NEWNAME (nothing stored was changed)"
            )
        if updates:
            try:
                with self.conn:
                    self.conn.executemany(
                        f"INSERT OR REPLACE INTO {FILES_TABLE} VALUES (?, ?, ?, ?)", updates
                    )
            except sqlite3.Error as exc:
                raise XresError(explain_sqlite_error(exc, self.db_path)) from None

    def resolutions(self) -> list[int]:
        return sorted({r for r, _ in self.done_keys()})


def _acquire_lock(folder: Path):
    """The open ``<folder>/.lock`` with an exclusive ``flock`` on it, this pid written in."""
    import fcntl

    path = folder / LOCK_NAME
    try:
        handle = open(path, "a+")  # noqa: SIM115 - held open for the lock's life
    except OSError as exc:
        raise XresError(
            f"cannot write the lock file {path}: {exc}; the run folder must be "
            f"writable to sweep into it"
        ) from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        holder = handle.read(32).strip() or "?"
        handle.close()
        raise XresError(
            f"run {folder} is being written by another xres process (pid "
            f"{holder}); wait for it to finish, or stop it, then rerun the same "
            f"command to continue"
        ) from None
    handle.truncate(0)
    handle.write(str(os.getpid()))
    handle.flush()
    return handle


def file_digest(path: Path) -> str:
    """blake2b (16 bytes) of a file's content, hex."""
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _tables(conn: sqlite3.Connection) -> set[str]:
    return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}


def with_legacy(stored: dict, legacy: dict | None = None) -> dict:
    """``stored`` with the identity keys it lacks set to their legacy values."""
    legacy = LEGACY_IDENTITY if legacy is None else {**LEGACY_IDENTITY, **legacy}
    return {**{k: v for k, v in legacy.items() if k not in stored}, **stored}


def identity_differences(
    stored: dict, manifest: dict, keys: tuple[str, ...] = IDENTITY_KEYS
) -> list[str]:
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


def _connect_readonly(db: Path) -> sqlite3.Connection:
    """``mode=ro``: no write, no journal-mode change. A WAL store in a folder the user
    cannot write (no ``-shm`` to create) is read as ``immutable``."""
    from urllib.parse import quote

    uri = f"file:{quote(str(db.resolve()))}?mode=ro"
    conn = sqlite3.connect(uri, uri=True, timeout=30)
    try:
        _tables(conn)
        return conn
    except sqlite3.OperationalError:
        conn.close()
        if os.access(db.parent, os.W_OK):
            raise
    return sqlite3.connect(uri + "&immutable=1", uri=True, timeout=30)


def _canon(value) -> str:
    return json.dumps(value, sort_keys=True)


def _short(value, n: int = 60) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= n else text[: n - 3] + "..."
