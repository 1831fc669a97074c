"""Sweeps over several processes, GPUs and nodes: ``torchrun ... -m xres sweep ...``.

``torchrun`` (``torch.distributed.run``) starts the processes and sets ``WORLD_SIZE``,
``RANK``, ``LOCAL_RANK``; ``xres sweep`` sees them (:func:`env_info`) and runs as one rank of
a group, formed before anything else (``--device cuda``/``auto`` gives rank
``cuda:LOCAL_RANK``). Every rank uses gloo (:func:`choose_backend`): the group only carries
the plan and a few counters, and a backend chosen per device could differ between ranks.
Nothing else schedules work.

Design: one store, each row exactly once, through per-rank *shards*.

1. Rank 0 opens (or creates) the run's store ``<run>/results.sqlite``, merges any shards
   left by an earlier, killed attempt (:func:`merge_shards`), and plans the jobs not yet
   stored: every (resolution, pair) -- or (resolution, query) for InLoc -- is a job with an
   expected cost (:func:`expected_costs`: the stored median seconds per resolution where the
   run has some, else ``resolution ** 4``, the 4D correlation's growth), and
   :func:`assign_jobs` hands them out greedily, longest first, to the least loaded rank
   (LPT). The plan is broadcast, so every rank runs exactly its share; jobs already stored
   (main store or a shard) are in nobody's share.
2. Each rank writes its rows, one commit per row, into its own shard
   ``<run>/shards/rank-NNNNN/results.sqlite`` (the store's schema and manifest, rollback
   journal: one writer per file, safe on a filesystem shared by the nodes). Matches
   (``--save-matches``) go to the run's ``matches/`` as in a single-process sweep.
3. When every rank has finished, rank 0 copies the shards' rows into the store in one
   transaction (``INSERT OR IGNORE`` on the key: the store's row wins) and deletes them.

Before any work every rank must see a marker rank 0 writes into the run folder
(:func:`check_shared_folder`): a folder the nodes do not share is refused with one line. After
the merge rank 0 refuses to print a table from a store that lacks some job of the run.
Rank 0 alone opens the run's store (WAL, one host); with ``--resume`` the others get its
settings through the group.

Hence a rank that dies loses only the job it was computing (that row is in no shard): the
rows it committed are merged by the next run, and the rerun -- of the same ``torchrun``
command, or a single-process ``xres sweep`` (which merges shards too) -- computes the rest.
``torchrun --max-restarts K`` restarts the whole worker group with the same command after a
failure, so it resumes like a rerun (a job that crashes its process every time uses up the
K restarts, then torchrun exits non-zero; out-of-memory is not a crash, it is stored as
``oom``).

Progress: ranks count their stored rows in the process group's key-value store (the
``torchrun`` rendezvous store); rank 0 shows the global bar. Every rank logs its jobs to
``<run>/logs/rank-NNNNN.log``; the messages of ranks other than 0 go there instead of
stderr. Multi-node runs need ``--runs-dir`` on a filesystem all nodes share (checked above).

Out of memory: a rank records the rest of *its* share of that resolution as ``oom``, as a
single process does for the rest of the resolution. The manifest records the device kind
(``cuda``, as a single process with ``--device cuda`` or ``auto`` does), so a rerun may use
another GPU count.

Environment: ``XRES_DIST_INIT_TIMEOUT_S`` bounds the forming of the group (default 300 s; then
one line and exit 2), ``XRES_DIST_TIMEOUT_S`` the collectives of the set-up (default 2 h; the
final wait polls and has none), ``XRES_DIST_SHARED_WAIT_S`` how long a rank looks for rank 0's
marker (default 30 s).

One module per job:

- :mod:`.env`: the environment torchrun sets (:class:`DistInfo`), each rank's device(s);
- :mod:`.group`: the process group (:class:`Group`, :func:`session`) and its timeouts;
- :mod:`.messages`: a rank's console messages held until its log file is open;
- :mod:`.plan`: the jobs' expected costs and each rank's share;
- :mod:`.folder`: the run folder every rank must see (rank 0's marker);
- :mod:`.shards`: per-rank shard stores and their merge into the run's store;
- :mod:`.share`: running one rank's share, the global progress bar, and the method hook
  (``share.method_hook``, None in production) through which tests make a rank crash;
- :mod:`.launcher`: the ``torchrun`` command line of ``--launcher torchrun``.
"""

from __future__ import annotations

from xres.distributed.env import DistInfo, Key, env_info, rank_device, rank_devices
from xres.distributed.folder import (
    DEFAULT_SHARED_WAIT_S,
    MARKER_PREFIX,
    SHARED_WAIT_ENV,
    check_shared_folder,
    marker_path,
    sees_marker,
    write_marker,
)
from xres.distributed.group import (
    BACKEND,
    DEFAULT_INIT_TIMEOUT_S,
    DEFAULT_TIMEOUT_S,
    INIT_TIMEOUT_ENV,
    LOGS_DIR,
    TIMEOUT_ENV,
    Group,
    choose_backend,
    session,
)
from xres.distributed.launcher import torchrun_command
from xres.distributed.messages import hold_messages, release_messages
from xres.distributed.plan import (
    COST_EXPONENT,
    assign_jobs,
    expected_costs,
    measured_seconds,
    missing_rows,
)
from xres.distributed.shards import (
    SHARD_JOURNAL,
    SHARDS_DIR,
    merge_shards,
    open_shard,
    row_count,
    shard_folder,
    shard_paths,
)
from xres.distributed.share import global_bar, progress_factory, run_share, with_test_hook

__all__ = [
    "BACKEND",
    "COST_EXPONENT",
    "DEFAULT_INIT_TIMEOUT_S",
    "DEFAULT_SHARED_WAIT_S",
    "DEFAULT_TIMEOUT_S",
    "INIT_TIMEOUT_ENV",
    "LOGS_DIR",
    "MARKER_PREFIX",
    "SHARDS_DIR",
    "SHARD_JOURNAL",
    "SHARED_WAIT_ENV",
    "TIMEOUT_ENV",
    "DistInfo",
    "Group",
    "Key",
    "assign_jobs",
    "check_shared_folder",
    "choose_backend",
    "env_info",
    "expected_costs",
    "global_bar",
    "hold_messages",
    "marker_path",
    "measured_seconds",
    "merge_shards",
    "missing_rows",
    "open_shard",
    "progress_factory",
    "rank_device",
    "rank_devices",
    "release_messages",
    "row_count",
    "run_share",
    "sees_marker",
    "session",
    "shard_folder",
    "shard_paths",
    "torchrun_command",
    "with_test_hook",
    "write_marker",
]
