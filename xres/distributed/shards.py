"""Shard storage: each rank's rows in its own store, merged into the run's store by rank 0."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING

from xres.errors import XresError

if TYPE_CHECKING:
    from xres.store import RunStore

SHARDS_DIR = "shards"
SHARD_JOURNAL = "delete"  # shards never use WAL: rank files on a filesystem of several hosts


def shard_folder(run_folder: Path, rank: int) -> Path:
    return Path(run_folder) / SHARDS_DIR / f"rank-{rank:05d}"


def shard_paths(run_folder: Path) -> list[Path]:
    """The shard databases under a run folder, in rank order."""
    from xres.store import DB_NAME

    base = Path(run_folder) / SHARDS_DIR
    return sorted(base.glob(f"rank-*/{DB_NAME}")) if base.is_dir() else []


def open_shard(run_folder: Path, rank: int, manifest: dict) -> RunStore:
    """This rank's shard: a :class:`xres.store.RunStore` in ``<run>/shards/rank-NNNNN`` with
    the run's manifest and a rollback journal from its creation on (one self-contained file
    per writer; SQLite's WAL needs shared memory, which hosts do not share)."""
    from xres.store import RunStore

    folder = shard_folder(run_folder, rank)
    if RunStore.exists(folder):
        shard = RunStore.open(folder, journal=SHARD_JOURNAL)
        shard.check_compatible(manifest)
    else:
        shard = RunStore.create(folder, manifest, journal=SHARD_JOURNAL)
    return shard


def row_count(conn: sqlite3.Connection) -> int:
    """Rows of a store or shard, in every results table it has."""
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    return sum(
        conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
        for t in ("pair_rows", "inloc_rows")
        if t in tables
    )


def merge_shards(store: RunStore, remove: bool = True) -> int:
    """Copy the rows of every shard of ``store``'s run into it (the store's row wins on a
    key both have), one transaction per shard, then delete the shard. Returns the number of
    rows added.

    Raises:
        XresError: a shard was made with other settings than the store (it is left alone).
    """
    import json

    from xres.store import identity_differences, pair_columns, with_legacy

    conn: sqlite3.Connection = store.conn
    main = store.manifest
    added = 0
    for path in shard_paths(store.folder):
        try:
            with sqlite3.connect(str(path), timeout=30) as probe:  # rolls back a torn commit
                tables = {
                    r[0] for r in probe.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
                stored = (
                    {k: json.loads(v) for k, v in probe.execute("SELECT key, value FROM manifest")}
                    if "manifest" in tables
                    else {}
                )
            probe.close()
        except (sqlite3.Error, ValueError) as exc:
            raise XresError(
                f"shard {path} is damaged ({' '.join(str(exc).split())}); move "
                f"it away and rerun (the run's own rows are kept)"
            ) from None
        if not stored:  # killed while it was being created: no manifest, hence no rows
            if remove:
                shutil.rmtree(path.parent, ignore_errors=True)
            continue
        # a shard of an older xres lacks the newer identity keys: read as the run's legacy
        legacy = {k: main[k] for k in ("evaluation",) if k in main}
        differ = identity_differences(with_legacy(stored, legacy), with_legacy(main, legacy))
        if differ:
            raise XresError(
                f"shard {path} was made with other settings than the run "
                f"({', '.join(differ)}); move it away and rerun"
            )
        copy = [t for t in ("pair_rows", "inloc_rows") if t in tables]
        if "inloc_rows" in copy:
            from xres.eval.inloc_sweep import ensure_table

            ensure_table(conn)
        conn.execute("ATTACH DATABASE ? AS shard", (str(path),))
        try:
            before = conn.total_changes
            with conn:
                for table in copy:
                    if table == "pair_rows":  # by name: an older shard lacks newer columns
                        names = [c for c in pair_columns(conn, "shard") if c in pair_columns(conn)]
                        cols = ", ".join(names)
                        conn.execute(
                            f"INSERT OR IGNORE INTO main.pair_rows ({cols}) "
                            f"SELECT {cols} FROM shard.pair_rows"
                        )
                        continue
                    conn.execute(f"INSERT OR IGNORE INTO main.{table} SELECT * FROM shard.{table}")
            added += conn.total_changes - before
        finally:
            conn.execute("DETACH DATABASE shard")
        if remove:
            shutil.rmtree(path.parent, ignore_errors=True)
    base = Path(store.folder) / SHARDS_DIR
    if remove and base.is_dir() and not any(base.iterdir()):
        base.rmdir()
    return added
