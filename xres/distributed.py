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
marker (default 30 s), and ``XRES_TEST_CRASH=RANK:N`` (tests) makes that rank ``os._exit(3)``
at its N-th match.
"""

from __future__ import annotations

import heapq
import io
import os
import shutil
import sqlite3
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

from xres.errors import XresError

SHARDS_DIR = "shards"
SHARD_JOURNAL = "delete"  # shards never use WAL: rank files on a filesystem of several hosts
LOGS_DIR = "logs"
COST_EXPONENT = 4.0
BACKEND = "gloo"
# forming the group waits this long (s) for every rank at most, then fails with one line
INIT_TIMEOUT_ENV = "XRES_DIST_INIT_TIMEOUT_S"
DEFAULT_INIT_TIMEOUT_S = 300
# collectives wait this long (s) for the slowest rank's set-up (dataset, model) at most
TIMEOUT_ENV = "XRES_DIST_TIMEOUT_S"
DEFAULT_TIMEOUT_S = 2 * 3600
# test hook: "RANK:N" makes that rank leave with os._exit(3) when it starts its N-th match
CRASH_ENV = "XRES_TEST_CRASH"

Key = tuple[int, str]


# -- the environment torchrun sets ---------------------------------------------------------
@dataclass(frozen=True)
class DistInfo:
    """This process's place in the group, from torchrun's environment variables."""

    rank: int
    world_size: int
    local_rank: int
    local_world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def env_info(environ: dict | None = None) -> DistInfo | None:
    """The group this process belongs to, or None for a single process (``WORLD_SIZE``
    unset or 1).

    Raises:
        XresError: the variables are not integers or out of range.
    """
    env = os.environ if environ is None else environ
    if env.get("WORLD_SIZE") in (None, "", "1"):
        return None
    try:
        world = int(env["WORLD_SIZE"])
        rank = int(env.get("RANK", "-1"))
        local_rank = int(env.get("LOCAL_RANK", str(rank)))
        local_world = int(env.get("LOCAL_WORLD_SIZE", str(world)))
    except ValueError:
        raise XresError(
            f"WORLD_SIZE/RANK/LOCAL_RANK must be integers (set by torchrun); got "
            f"WORLD_SIZE={env.get('WORLD_SIZE')!r} RANK={env.get('RANK')!r} "
            f"LOCAL_RANK={env.get('LOCAL_RANK')!r}"
        ) from None
    if world < 1 or not 0 <= rank < world or local_rank < 0:
        raise XresError(
            f"RANK must be in 0..WORLD_SIZE-1 and LOCAL_RANK >= 0; got RANK={rank} "
            f"WORLD_SIZE={world} LOCAL_RANK={local_rank} (launch with torchrun)"
        )
    return DistInfo(rank, world, local_rank, max(local_world, local_rank + 1))


def rank_device(spec: str | None, method: str, info: DistInfo) -> tuple[str, str]:
    """(this rank's device, the device recorded in the manifest) for ``--device spec``.

    ``cuda``/``auto`` give rank ``cuda:LOCAL_RANK`` (``cuda:0`` when a rank sees one GPU, as
    under Slurm's per-task GPU binding); ``cuda:N`` is kept as given; ``auto`` without CUDA
    and ``cpu`` give ``cpu``; SIFT always runs on the CPU. The manifest records the device
    type (``cuda``/``cpu``), so a run is the same run on any number of GPUs.
    """
    spec = (spec or "cpu").strip().lower()
    if spec == "cpu" or method == "sift":
        return "cpu", "cpu"
    import torch

    from xres.devices import parse_device

    if spec in ("cuda", "auto"):
        if not torch.cuda.is_available():
            if spec == "auto":
                return "cpu", "cpu"
            raise XresError(
                "--device cuda asked for but CUDA is not available on this rank; use --device cpu"
            )
        count = torch.cuda.device_count()
        index = 0 if count == 1 else info.local_rank
        if index >= count:
            raise XresError(
                f"rank {info.rank} has LOCAL_RANK {info.local_rank} but sees "
                f"{count} GPU(s); use --nproc-per-node {count} or fewer"
            )
        return f"cuda:{index}", "cuda"
    device = parse_device(spec)
    return str(device), device.type


def rank_devices(spec: str | None, info: DistInfo | None) -> list[str] | None:
    """This rank's devices of ``--devices`` (per-rank groups split by ';', devices by ',':
    ``cuda:0,cuda:1;cuda:2,cuda:3``); rank LOCAL_RANK takes group LOCAL_RANK, a single group
    is every rank's. None when not given."""
    if not spec:
        return None
    groups = [g for g in (part.strip() for part in spec.split(";")) if g]
    if not groups:
        raise XresError(f"--devices is empty; give e.g. cuda:0,cuda:1 (got {spec!r})")
    local = 0 if info is None else info.local_rank
    if len(groups) > 1 and (info is None or len(groups) != info.local_world_size):
        n = 1 if info is None else info.local_world_size
        raise XresError(
            f"--devices has {len(groups)} groups (split by ';') but there are {n} "
            f"process(es) on this node; give one group per process"
        )
    from xres.devices import parse_devices

    return [str(d) for d in parse_devices(groups[local if len(groups) > 1 else 0])]


# -- the process group ----------------------------------------------------------------------
def choose_backend(device: str | None = None, info: DistInfo | None = None) -> str:
    """The group's backend: gloo on every rank, whatever its device.

    Every rank of a group must choose the same backend, and a choice from each rank's device
    cannot be made to agree (``--device cuda:0`` on every rank, a ``--devices`` group per
    rank, CPU ranks beside GPU ones; NCCL also refuses two ranks on one GPU). The group
    carries only the plan and a few counters, which gloo moves through host memory."""
    return BACKEND


def _timeout(name: str, default: float) -> float:
    text = os.environ.get(name, "")
    try:
        value = float(text) if text.strip() else float(default)
    except ValueError:
        raise XresError(f"{name} must be a number of seconds, got {text!r}") from None
    if value <= 0:
        raise XresError(f"{name} must be positive, got {text!r}")
    return value


class Group:
    """The initialised process group of this rank: broadcast, counters, and the wait.

    Forming the group waits at most ``XRES_DIST_INIT_TIMEOUT_S`` (default 5 min): a rank
    that never comes (a failed restart, a wrong rendezvous address) gives a one-line error
    instead of a hang. The collectives of the set-up (rank 0 making the dataset or merging
    shards while the others wait) run on a second group that waits up to
    ``XRES_DIST_TIMEOUT_S`` (default 2 h).
    """

    def __init__(self, info: DistInfo, device: str | None = None):
        import torch.distributed as dist

        self.info, self.device = info, device
        self.rank, self.world_size = info.rank, info.world_size
        self.is_main = info.is_main
        self.backend = choose_backend(device, info)
        init_s = _timeout(INIT_TIMEOUT_ENV, DEFAULT_INIT_TIMEOUT_S)
        setup_s = _timeout(TIMEOUT_ENV, DEFAULT_TIMEOUT_S)
        try:
            dist.init_process_group(self.backend, timeout=timedelta(seconds=init_s))
            self._pg = dist.new_group(backend=self.backend, timeout=timedelta(seconds=setup_s))
        except (RuntimeError, ValueError, OSError) as exc:  # DistStoreError is a RuntimeError
            if dist.is_initialized():
                dist.destroy_process_group()
            first = " ".join(str(exc).split())[:200] or type(exc).__name__
            raise XresError(
                f"rank {self.rank}: the group of {self.world_size} ranks did not form within "
                f"{init_s:g} s ({first}); rows stored so far are kept and the next run merges "
                f"them; check that every rank started and the rendezvous address "
                f"(MASTER_ADDR:MASTER_PORT, torchrun --rdzv-endpoint), then rerun"
            ) from None
        self._dist = dist
        try:
            self._kv = dist.distributed_c10d._get_default_store()
        except (AttributeError, ValueError, RuntimeError):  # no counts; a barrier to wait
            self._kv = None
        self.token = ""
        self._log = None

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._dist.is_initialized():
            self._dist.destroy_process_group()

    def open_log(self, run_folder: Path) -> Path:
        """Open ``<run>/logs/rank-NNNNN.log``; the console messages of a rank other than 0
        go there from now on (with those it kept so far)."""
        from xres import console

        path = Path(run_folder) / LOGS_DIR / f"rank-{self.rank:05d}.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(path, "a", buffering=1)  # noqa: SIM115 (closed by close())
        if not self.is_main:
            if isinstance(console.err.file, io.StringIO):
                self._log.write(console.err.file.getvalue())
            console.err.file = self._log
        return path

    def log(self, message: str) -> None:
        """One timestamped line in this rank's log (nothing before :meth:`open_log`)."""
        if self._log is not None:
            self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} rank {self.rank}: {message}\n")

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank."""
        box = [obj]
        self._dist.broadcast_object_list(box, src=0, group=self._pg)
        return box[0]

    def gather(self, obj) -> list:
        """Every rank's ``obj``, in rank order, on every rank."""
        out = [None] * self.world_size
        self._dist.all_gather_object(out, obj, group=self._pg)
        return out

    def barrier(self) -> None:
        self._dist.barrier(group=self._pg)

    def from_main(self, step: Callable[[], object]):
        """``step()`` run on rank 0, its value on every rank. If it raises, rank 0 raises
        the error and every other rank a one-line ``rank 0 stopped: ...`` (none waits)."""
        value = None
        if self.is_main:
            try:
                value = {"value": step()}
            except BaseException as exc:
                self.broadcast({"error": _one_line(exc)})
                raise
        value = self.broadcast(value)
        if "error" in value:
            raise XresError(f"rank 0 stopped: {value['error']}")
        return value["value"]

    def agree(self, step: Callable[[], object]):
        """``step()`` on every rank; if it raises on any, every rank stops (that rank with its
        own error, the others with ``rank R stopped: ...``), so that no rank waits for one
        that has left."""
        try:
            value, error = step(), None
        except Exception as exc:  # noqa: BLE001 (re-raised below, after the others know)
            value, error = None, exc
        errors = self.gather(None if error is None else _one_line(error))
        if error is not None:
            raise error
        failed = [(rank, text) for rank, text in enumerate(errors) if text is not None]
        if failed:
            rank, text = failed[0]
            raise XresError(f"rank {rank} stopped: {text}")
        return value

    @contextmanager
    def main_first(self):
        """Rank 0 runs the block first (e.g. making a cached dataset), then the others."""
        if not self.is_main:
            self.barrier()
        yield
        if self.is_main:
            self.barrier()

    def add(self, name: str, n: int = 1) -> int:
        """Add ``n`` to the group-wide counter ``name`` (this plan's); its new value."""
        if self._kv is None:
            return 0
        return int(self._kv.add(f"xres/{self.token}/{name}", int(n)))

    def finished(self) -> None:
        """Tell rank 0 that this rank's share is stored (rank 0 waits in
        :meth:`wait_finished`; the other ranks may exit right after)."""
        if self._kv is not None:
            self.add("finished", 1)
        elif not self.is_main:
            self.barrier()

    def wait_finished(
        self, on_poll: Callable[[], None] = lambda: None, interval: float = 0.2
    ) -> None:
        """Rank 0: wait until every rank called :meth:`finished`, polling ``on_poll``."""
        if self._kv is None:
            self.barrier()
            return
        while self.add("finished", 0) < self.world_size:
            on_poll()
            time.sleep(interval)
        on_poll()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


_HELD: list = []


def hold_messages() -> None:
    """Keep this process's console messages (stderr) in memory until :meth:`Group.open_log`
    writes them to its log file: what ranks other than 0 do, so only rank 0 talks."""
    from xres import console

    _HELD.append(console.err.file)
    console.err.file = io.StringIO()


def release_messages() -> None:
    """Give the console its stderr back (after :func:`hold_messages`)."""
    from xres import console

    while _HELD:
        console.err.file = _HELD.pop()


@contextmanager
def session(info: DistInfo, device: str | None = None):
    """The process group for the block; the console's stderr is given back at the end."""
    try:
        group = Group(info, device)
    except BaseException:
        release_messages()  # every rank says why it stopped
        raise
    try:
        yield group
    finally:
        group.close()
        release_messages()


# -- planning -------------------------------------------------------------------------------
def measured_seconds(conn: sqlite3.Connection, table: str = "pair_rows") -> dict[int, float]:
    """Median seconds of the stored ``ok`` rows per resolution (empty when none)."""
    import statistics

    try:
        rows = conn.execute(
            f"SELECT resolution, seconds FROM {table} WHERE status = 'ok' AND seconds > 0"
        ).fetchall()
    except sqlite3.OperationalError:  # no such table yet
        return {}
    by_res: dict[int, list[float]] = {}
    for r, s in rows:
        by_res.setdefault(int(r), []).append(float(s))
    return {r: statistics.median(v) for r, v in by_res.items()}


def expected_costs(
    resolutions: Iterable[int],
    measured: dict[int, float] | None = None,
    exponent: float = COST_EXPONENT,
) -> dict[int, float]:
    """Expected seconds (or relative cost) of one job per resolution.

    Measured medians are used where there are some; other resolutions follow a power law
    ``a * r ** b`` fitted to them (``b`` = ``exponent`` with fewer than two measured
    resolutions; clamped to 1..6), or ``r ** exponent`` when nothing is measured.
    """
    import math

    resolutions = [int(r) for r in resolutions]
    measured = {int(r): float(s) for r, s in (measured or {}).items() if s > 0}
    if not measured:
        return {r: float(r) ** exponent for r in resolutions}
    xs = [math.log(r) for r in measured]
    ys = [math.log(s) for s in measured.values()]
    b = exponent
    if len(measured) >= 2 and max(xs) > min(xs):
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        b = min(6.0, max(1.0, b))
    a = sum(y - b * x for x, y in zip(xs, ys)) / len(xs)
    return {r: measured.get(r, math.exp(a + b * math.log(r))) for r in resolutions}


def assign_jobs(
    jobs: Sequence[Key],
    world_size: int,
    cost: dict[int, float] | Callable[[int], float] | None = None,
) -> list[list[Key]]:
    """Each rank's share of ``jobs`` (``(resolution, name)``), balanced by expected cost.

    Greedy longest-processing-time: jobs by decreasing cost (ties by key), each to the rank
    with the least cost so far (ties: the lowest rank); each share is returned sorted by key.
    Deterministic for the same jobs and world size.
    """
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    if callable(cost):
        cost_of = cost
    else:
        table = cost

        def cost_of(r: int) -> float:
            return float(r) ** COST_EXPONENT if table is None else table[int(r)]

    order = sorted(set(jobs), key=lambda k: (-cost_of(k[0]), k))
    loads = [(0.0, rank) for rank in range(world_size)]
    shares: list[list[Key]] = [[] for _ in range(world_size)]
    for key in order:
        load, rank = heapq.heappop(loads)
        shares[rank].append(key)
        heapq.heappush(loads, (load + cost_of(key[0]), rank))
    return [sorted(s) for s in shares]


# -- the run folder every rank must share -----------------------------------------------------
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
    wait_s = _timeout(SHARED_WAIT_ENV, DEFAULT_SHARED_WAIT_S) if wait_s is None else wait_s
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


def missing_rows(done: Iterable[Key], keys: Iterable[Key]) -> list[Key]:
    """The jobs of the run (``keys``) that the store still lacks after the merge."""
    have = set(done)
    return [k for k in keys if k not in have]


# -- shards ---------------------------------------------------------------------------------
def shard_folder(run_folder: Path, rank: int) -> Path:
    return Path(run_folder) / SHARDS_DIR / f"rank-{rank:05d}"


def shard_paths(run_folder: Path) -> list[Path]:
    """The shard databases under a run folder, in rank order."""
    from xres.store import DB_NAME

    base = Path(run_folder) / SHARDS_DIR
    return sorted(base.glob(f"rank-*/{DB_NAME}")) if base.is_dir() else []


def open_shard(run_folder: Path, rank: int, manifest: dict):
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


def _row_count(conn: sqlite3.Connection) -> int:
    """Rows of a store or shard, in every results table it has."""
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    return sum(
        conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
        for t in ("pair_rows", "inloc_rows")
        if t in tables
    )


def merge_shards(store, remove: bool = True) -> int:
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


# -- running a share ------------------------------------------------------------------------
class _CrashAt:
    """Test hook (``XRES_TEST_CRASH=RANK:N``): leaves the process at its N-th match."""

    def __init__(self, method, at: int):
        self._method, self._at, self._calls = method, at, 0
        self.name = method.name

    def describe(self):
        return self._method.describe()

    def warm_up(self):  # not a match: does not count
        if hasattr(self._method, "warm_up"):
            self._method.warm_up()

    def match(self, *args, **kwargs):
        self._calls += 1
        if self._calls == self._at:
            os._exit(3)
        return self._method.match(*args, **kwargs)


def with_test_hook(method, rank: int):
    """``method``, wrapped by the crash hook when ``XRES_TEST_CRASH`` names this rank."""
    spec = os.environ.get(CRASH_ENV, "")
    if ":" not in spec:
        return method
    who, at = spec.split(":", 1)
    return _CrashAt(method, int(at)) if int(who) == rank else method


def progress_factory(advance: Callable[..., None]):
    """A ``progress(total, description)`` context-manager factory yielding ``advance``
    (what :func:`xres.eval.inloc_sweep.run_inloc_sweep` takes)."""

    @contextmanager
    def progress(total: int, description: str):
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
    before = _row_count(shard.conn)
    advanced = [0]

    def advance(n: int = 1, label: str | None = None) -> None:
        advanced[0] += n
        group.add("done", n)
        group.log(f"{label or 'row'} ({advanced[0]}/{len(share)})")
        on_progress()

    group.log(f"{len(share)} job(s) on {group.device} ({group.backend}, {group.world_size} ranks)")
    try:
        run(shard, set(share), advance)
        stored = _row_count(shard.conn) - before
    finally:
        shard.close()
    group.add("rows", stored)
    group.finished()
    group.log(f"finished: {stored} row(s) stored in {shard_folder(run_folder, group.rank)}")
    return stored


def global_bar(group: Group, advance: Callable[..., None], start: int, label: str):
    """``poll()``: moves rank 0's bar to the group's count of stored rows."""
    shown = [start]

    def poll() -> None:
        now = start + group.add("done", 0)
        if now > shown[0]:
            advance(now - shown[0], label)
            shown[0] = now

    return poll


def torchrun_command(
    sweep_args: Sequence[str],
    nproc_per_node: str,
    nnodes: str = "1",
    rdzv_endpoint: str | None = None,
    max_restarts: int | None = None,
    rdzv_id: str = "xres-sweep",
) -> str:
    """The shell command that runs ``xres sweep SWEEP_ARGS`` under torchrun.

    One node: ``torchrun --standalone``; several: c10d rendezvous at ``rdzv_endpoint``
    (default ``"$MASTER_ADDR:29500"``, expanded by the shell).
    """
    import shlex

    parts = ["torchrun"]
    if str(nnodes) == "1" and rdzv_endpoint is None:
        parts += ["--standalone", "--nproc-per-node", str(nproc_per_node)]
    else:
        endpoint = shlex.quote(rdzv_endpoint) if rdzv_endpoint else '"$MASTER_ADDR:29500"'
        parts += [
            "--nnodes",
            shlex.quote(str(nnodes)),
            "--nproc-per-node",
            str(nproc_per_node),
            "--rdzv-backend",
            "c10d",
            "--rdzv-endpoint",
            endpoint,
            "--rdzv-id",
            rdzv_id,
        ]
    if max_restarts is not None:
        parts += ["--max-restarts", str(int(max_restarts))]
    parts += ["-m", "xres", "sweep"] + [shlex.quote(str(a)) for a in sweep_args]
    return " ".join(parts)
