"""Running one rank's share of the jobs into its shard, and rank 0's bar over the group's rows.

:data:`method_hook`, None in production, lets a test wrap the method each rank runs (the
crash of a rank at its N-th match, ``tests/crash_rank.py``); nothing here reads the
environment for it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

from xres.distributed.env import Key
from xres.distributed.group import Group
from xres.distributed.shards import open_shard, row_count, shard_folder

# set by tests only: ``method_hook(method, rank)`` -> the method that rank runs
method_hook: Callable[[Any, int], Any] | None = None


def with_test_hook(method: Any, rank: int) -> Any:
    """``method`` as rank ``rank`` runs it: wrapped by :data:`method_hook` when a test set
    one, else unchanged."""
    return method if method_hook is None else method_hook(method, rank)


def progress_factory(
    advance: Callable[..., None],
) -> Callable[[int, str], AbstractContextManager[Callable[..., None]]]:
    """A ``progress(total, description)`` context-manager factory yielding ``advance``
    (what :func:`xres.eval.inloc_sweep.run_inloc_sweep` takes)."""

    @contextmanager
    def progress(total: int, description: str) -> Iterator[Callable[..., None]]:
        yield advance

    return progress


def run_share(
    group: Group,
    run_folder: Path,
    manifest: dict,
    share: Sequence[Key],
    run: Callable,
    on_progress: Callable[[], None] = lambda: None,
) -> int:
    """Run this rank's ``share`` into its shard and count it in the group.

    ``run(shard, only, advance)`` runs the jobs ``only`` into ``shard`` calling
    ``advance(n=1, label=None)`` per row (also for rows it skips as already stored). Returns
    the rows this rank added to its shard, which is what the group's ``rows`` counter counts
    (rows found in the shard were stored by an earlier attempt and are no work of this one).
    """
    shard = open_shard(run_folder, group.rank, manifest)
    before = row_count(shard.conn)
    advanced = [0]

    def advance(n: int = 1, label: str | None = None) -> None:
        advanced[0] += n
        group.add("done", n)
        group.log(f"{label or 'row'} ({advanced[0]}/{len(share)})")
        on_progress()

    group.log(f"{len(share)} job(s) on {group.device} ({group.backend}, {group.world_size} ranks)")
    try:
        run(shard, set(share), advance)
        stored = row_count(shard.conn) - before
    finally:
        shard.close()
    group.add("rows", stored)
    group.finished()
    group.log(f"finished: {stored} row(s) stored in {shard_folder(run_folder, group.rank)}")
    return stored


def global_bar(
    group: Group, advance: Callable[..., None], start: int, label: str
) -> Callable[[], None]:
    """``poll()``: moves rank 0's bar to the group's count of stored rows."""
    shown = [start]

    def poll() -> None:
        now = start + group.add("done", 0)
        if now > shown[0]:
            advance(now - shown[0], label)
            shown[0] = now

    return poll
