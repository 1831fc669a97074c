"""The runs under a runs folder: which exist, which changed last, and one line about each.

A run is a folder with a ``results.sqlite`` (:mod:`xres.store`). Its *last change* is the
newest modification time of the store's files (``results.sqlite`` and its WAL journal, which
SQLite writes first), so a run resumed a minute ago is the most recent even when it was
created long before the others. ``xres plot`` and ``xres report`` without RUN act on
:func:`latest_run`; ``xres runs`` prints :func:`run_info` of each.
"""

from __future__ import annotations

import datetime
from pathlib import Path

from xres.errors import XresError
from xres.store import DB_NAME, RunStore

DEFAULT_RUNS_DIR = Path("xres-runs")  # the default of ``xres sweep --runs-dir``


def last_change(folder: Path) -> float:
    """Newest mtime (seconds since the epoch) of the run's store files."""
    times = [p.stat().st_mtime for p in (folder / DB_NAME, folder / f"{DB_NAME}-wal") if p.exists()]
    return max(times) if times else 0.0


def find_runs(runs_dir: str | Path) -> list[Path]:
    """Run folders directly under ``runs_dir``, most recently changed first (ties: by name)."""
    runs_dir = Path(runs_dir).expanduser()
    if not runs_dir.is_dir():
        return []
    folders = [p for p in runs_dir.iterdir() if (p / DB_NAME).is_file()]
    return sorted(folders, key=lambda p: (-last_change(p), p.name))


def latest_run(runs_dir: str | Path) -> Path:
    """The most recently changed run under ``runs_dir``.

    Raises:
        XresError: there is none (says how to make one or name one).
    """
    found = find_runs(runs_dir)
    if not found:
        raise XresError(
            f"no run under {runs_dir} (no folder with {DB_NAME}); start one with "
            f"'xres sweep', or give RUN or --runs-dir DIR"
        )
    return found[0]


def run_info(folder: Path) -> dict:
    """What ``xres runs`` shows of one run: name, method, checkpoint, dataset, resolutions,
    rows done and expected (None when the run does not store its pairs), X (None when no
    resolution is complete) and the last change (ISO time, local)."""
    from xres.eval.results import run_results

    with RunStore.open(folder, readonly=True) as store:
        manifest = store.manifest
        inloc = manifest.get("dataset") == "inloc"
        table = "inloc_rows" if inloc else "pair_rows"
        tables = {
            r[0] for r in store.conn.execute("SELECT name FROM sqlite_master WHERE type='table'")
        }
        done = (
            store.conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
            if table in tables
            else 0
        )
        resolutions = [int(r) for r in manifest.get("resolutions") or ()]
        pairs = manifest.get("pairs") or []
        total = len(resolutions) * len(pairs) if pairs and not inloc else None
        x = None
        if not inloc and done:
            x = run_results(store.rows(), manifest, bootstrap=0)["optimal"].get("overall")
    options = manifest.get("options") or {}
    config = manifest.get("method_config") or {}
    checkpoint = options.get("checkpoint")
    if checkpoint:
        checkpoint = Path(str(checkpoint)).name
    elif config.get("weights_sha256") or config.get("checkpoint_sha256"):
        checkpoint = (
            "sha256 " + str(config.get("weights_sha256") or config.get("checkpoint_sha256"))[:12]
        )
    changed = datetime.datetime.fromtimestamp(last_change(folder))
    return {
        "name": folder.name,
        "folder": str(folder),
        "method": manifest.get("method"),
        "checkpoint": checkpoint,
        "dataset": manifest.get("dataset"),
        "resolutions": resolutions,
        "done": int(done),
        "total": total,
        "x": x,
        "last_change": changed.isoformat(timespec="seconds"),
    }


def format_resolutions(resolutions: list[int]) -> str:
    """``720..3840 by 200 (17)`` for an even range, else the list."""
    if not resolutions:
        return "-"
    steps = {b - a for a, b in zip(resolutions, resolutions[1:])}
    if len(resolutions) > 3 and len(steps) == 1:
        return f"{resolutions[0]}..{resolutions[-1]} by {steps.pop()} ({len(resolutions)})"
    return ",".join(map(str, resolutions))
