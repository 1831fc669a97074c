"""The run folder every rank must share: rank 0 writes a marker, every rank must see it before
any work (a node's private folder would keep its rows from the run)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from xres.distributed.env import seconds_from_env
from xres.errors import XresError

if TYPE_CHECKING:
    from xres.distributed.group import Group

MARKER_PREFIX = ".xres-group-"
# a rank that does not see rank 0's marker at once looks again for this long (s): a network
# filesystem may show a new file to other hosts a little later (attribute caching)
SHARED_WAIT_ENV = "XRES_DIST_SHARED_WAIT_S"
DEFAULT_SHARED_WAIT_S = 30.0


def marker_path(run_folder: Path, token: str) -> Path:
    return Path(run_folder) / f"{MARKER_PREFIX}{token}"


def write_marker(run_folder: Path, token: str) -> Path:
    """Rank 0: the file every rank must see in the run folder before any work."""
    path = marker_path(run_folder, token)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(token)
    return path


def sees_marker(run_folder: Path, token: str, wait_s: float | None = None) -> bool:
    """Whether this rank sees rank 0's marker (with its token) in ``run_folder``; creates
    nothing."""
    wait_s = seconds_from_env(SHARED_WAIT_ENV, DEFAULT_SHARED_WAIT_S) if wait_s is None else wait_s
    path = marker_path(run_folder, token)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            if path.read_text() == token:
                return True
        except OSError:
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(min(1.0, wait_s / 10))


def check_shared_folder(group: Group, run_folder: Path, token: str) -> None:
    """Every rank checks that it sees rank 0's marker in the run folder, before any rank
    writes there; if one does not, every rank stops with the same one-line error (rows of a
    private folder would never reach the run).

    Raises:
        XresError: some rank does not see the folder rank 0 wrote.
    """
    seen = group.gather(group.is_main or sees_marker(run_folder, token))
    if group.is_main:
        marker_path(run_folder, token).unlink(missing_ok=True)
    blind = [rank for rank, ok in enumerate(seen) if not ok]
    if blind:
        ranks = ", ".join(map(str, blind))
        raise XresError(
            f"rank(s) {ranks} do not see the run folder {run_folder} that rank 0 "
            f"writes: --runs-dir must be on a filesystem every node shares (NFS, "
            f"Lustre, GPFS, ...; not a node's local disk or /tmp); nothing was "
            f"computed"
        )
