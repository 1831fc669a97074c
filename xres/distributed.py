"""Sweeps over several processes, GPUs and nodes: ``torchrun ... -m xres sweep ...``.

``torchrun`` (``torch.distributed.run``) starts the processes and sets ``WORLD_SIZE``,
``RANK``, ``LOCAL_RANK``; ``xres sweep`` sees them (:func:`env_info`) and runs as one rank of
a group: gloo on CPU, nccl when each rank has its own GPU (``--device cuda``/``auto`` gives
rank ``cuda:LOCAL_RANK``), gloo where ranks may share one (:func:`choose_backend`). The group
only carries the plan and a few counters. Nothing else schedules work.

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
stderr. Multi-node runs need ``--runs-dir`` on a filesystem all nodes share (rank 0 checks
that it sees every row the other ranks wrote).

Out of memory: a rank records the rest of *its* share of that resolution as ``oom``, as a
single process does for the rest of the resolution. The manifest records the device type
(``cuda``, as a single process with ``--device cuda`` does), so a rerun may use another GPU count.

Environment: ``XRES_DIST_BACKEND`` (gloo/nccl) overrides the backend, ``XRES_DIST_TIMEOUT_S``
bounds the collectives of the set-up (default 2 h; the final wait polls and has none), and
``XRES_TEST_CRASH=RANK:N`` (tests) makes that rank ``os._exit(3)`` at its N-th match.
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
LOGS_DIR = "logs"
COST_EXPONENT = 4.0
# collectives wait this long (s) for the slowest rank's set-up (dataset, model) at most
TIMEOUT_ENV = "XRES_DIST_TIMEOUT_S"
DEFAULT_TIMEOUT_S = 2 * 3600
BACKEND_ENV = "XRES_DIST_BACKEND"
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
        raise XresError(f"WORLD_SIZE/RANK/LOCAL_RANK must be integers (set by torchrun); got "
                        f"WORLD_SIZE={env.get('WORLD_SIZE')!r} RANK={env.get('RANK')!r} "
                        f"LOCAL_RANK={env.get('LOCAL_RANK')!r}") from None
    if world < 1 or not 0 <= rank < world or local_rank < 0:
        raise XresError(f"RANK must be in 0..WORLD_SIZE-1 and LOCAL_RANK >= 0; got RANK={rank} "
                        f"WORLD_SIZE={world} LOCAL_RANK={local_rank} (launch with torchrun)")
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
            raise XresError("--device cuda asked for but CUDA is not available on this rank; "
                            "use --device cpu")
        count = torch.cuda.device_count()
        index = 0 if count == 1 else info.local_rank
        if index >= count:
            raise XresError(f"rank {info.rank} has LOCAL_RANK {info.local_rank} but sees "
                            f"{count} GPU(s); use --nproc-per-node {count} or fewer")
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
        raise XresError(f"--devices has {len(groups)} groups (split by ';') but there are {n} "
                        f"process(es) on this node; give one group per process")
    from xres.devices import parse_devices

    return [str(d) for d in parse_devices(groups[local if len(groups) > 1 else 0])]


# -- the process group ----------------------------------------------------------------------
def choose_backend(device: str, info: DistInfo, environ: dict | None = None) -> str:
    """``XRES_DIST_BACKEND`` if set; else gloo for CPU ranks, and nccl for CUDA ranks that
    surely have a GPU each (``cuda:LOCAL_RANK`` of several, or one rank per node). Ranks
    that may share a GPU (each sees one, or ``--device cuda:N``) use gloo, since NCCL
    refuses two ranks on one device; the group carries only the plan and the counters."""
    env = os.environ if environ is None else environ
    forced = env.get(BACKEND_ENV, "").strip().lower()
    if forced:
        if forced not in ("gloo", "nccl"):
            raise XresError(f"{BACKEND_ENV} must be gloo or nccl, got {forced!r}")
        return forced
    if not device.startswith("cuda"):
        return "gloo"
    import torch

    index = torch.device(device).index or 0
    own = info.local_world_size == 1 or (torch.cuda.device_count() > 1
                                         and index == info.local_rank)
    return "nccl" if own else "gloo"


class Group:
    """The initialised process group of this rank: broadcast, counters, and the wait."""

    def __init__(self, info: DistInfo, device: str):
        import torch.distributed as dist

        self.info, self.device = info, device
        self.rank, self.world_size = info.rank, info.world_size
        self.is_main = info.is_main
        self.backend = choose_backend(device, info)
        kwargs = {}
        if self.backend == "nccl":
            import torch

            torch.cuda.set_device(torch.device(device))
            kwargs["device_id"] = torch.device(device)
        timeout = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
        dist.init_process_group(self.backend, timeout=timedelta(seconds=timeout), **kwargs)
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
            self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} rank {self.rank}: "
                            f"{message}\n")

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank."""
        box = [obj]
        device = None
        if self.backend == "nccl":
            import torch

            device = torch.device(self.device)
        self._dist.broadcast_object_list(box, src=0, device=device)
        return box[0]

    def barrier(self) -> None:
        self._dist.barrier()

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

    def wait_finished(self, on_poll: Callable[[], None] = lambda: None,
                      interval: float = 0.2) -> None:
        """Rank 0: wait until every rank called :meth:`finished`, polling ``on_poll``."""
        if self._kv is None:
            self.barrier()
            return
        while self.add("finished", 0) < self.world_size:
            on_poll()
            time.sleep(interval)
        on_poll()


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
def session(info: DistInfo, device: str):
    """The process group for the block; the console's stderr is given back at the end."""
    group = Group(info, device)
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
        rows = conn.execute(f"SELECT resolution, seconds FROM {table} "
                            f"WHERE status = 'ok' AND seconds > 0").fetchall()
    except sqlite3.OperationalError:  # no such table yet
        return {}
    by_res: dict[int, list[float]] = {}
    for r, s in rows:
        by_res.setdefault(int(r), []).append(float(s))
    return {r: statistics.median(v) for r, v in by_res.items()}


def expected_costs(resolutions: Iterable[int], measured: dict[int, float] | None = None,
                   exponent: float = COST_EXPONENT) -> dict[int, float]:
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


def assign_jobs(jobs: Sequence[Key], world_size: int,
                cost: dict[int, float] | Callable[[int], float] | None = None) -> list[list[Key]]:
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
    the run's manifest and a rollback journal (one self-contained file per writer)."""
    from xres.store import RunStore

    folder = shard_folder(run_folder, rank)
    if RunStore.exists(folder):
        shard = RunStore.open(folder)
        shard.check_compatible(manifest)
    else:
        shard = RunStore.create(folder, manifest)
    shard.conn.execute("PRAGMA journal_mode=DELETE")
    return shard


def merge_shards(store, remove: bool = True) -> int:
    """Copy the rows of every shard of ``store``'s run into it (the store's row wins on a
    key both have), one transaction per shard, then delete the shard. Returns the number of
    rows added.

    Raises:
        XresError: a shard was made with other settings than the store (it is left alone).
    """
    import json

    from xres.store import IDENTITY_KEYS, _canon

    conn: sqlite3.Connection = store.conn
    main = store.manifest
    added = 0
    for path in shard_paths(store.folder):
        try:
            with sqlite3.connect(str(path), timeout=30) as probe:  # rolls back a torn commit
                tables = {r[0] for r in probe.execute(
                    "SELECT name FROM sqlite_master WHERE type='table'")}
                stored = {k: json.loads(v) for k, v in probe.execute(
                    "SELECT key, value FROM manifest")} if "manifest" in tables else {}
            probe.close()
        except (sqlite3.Error, ValueError) as exc:
            raise XresError(f"shard {path} is damaged ({' '.join(str(exc).split())}); move "
                            f"it away and rerun (the run's own rows are kept)") from None
        if not stored:  # killed while it was being created: no manifest, hence no rows
            if remove:
                shutil.rmtree(path.parent, ignore_errors=True)
            continue
        differ = [k for k in IDENTITY_KEYS if _canon(stored.get(k)) != _canon(main.get(k))]
        if differ:
            raise XresError(f"shard {path} was made with other settings than the run "
                            f"({', '.join(differ)}); move it away and rerun")
        copy = [t for t in ("pair_rows", "inloc_rows") if t in tables]
        if "inloc_rows" in copy:
            from xres.eval.inloc_sweep import ensure_table

            ensure_table(conn)
        conn.execute("ATTACH DATABASE ? AS shard", (str(path),))
        try:
            before = conn.total_changes
            with conn:
                for table in copy:
                    conn.execute(f"INSERT OR IGNORE INTO main.{table} SELECT * FROM "
                                 f"shard.{table}")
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


def run_share(group: Group, run_folder: Path, manifest: dict, share: Sequence[Key],
              run: Callable, on_progress: Callable[[], None] = lambda: None) -> int:
    """Run this rank's ``share`` into its shard and count it in the group.

    ``run(shard, only, advance)`` runs the jobs ``only`` into ``shard`` calling
    ``advance(n=1, label=None)`` per stored row. Returns the rows this rank stored.
    """
    shard = open_shard(run_folder, group.rank, manifest)
    stored = [0]

    def advance(n: int = 1, label: str | None = None) -> None:
        stored[0] += n
        group.add("done", n)
        group.log(f"{label or 'row'} stored ({stored[0]}/{len(share)})")
        on_progress()

    group.log(f"{len(share)} job(s) on {group.device} ({group.backend}, {group.world_size} ranks)")
    try:
        run(shard, set(share), advance)
    finally:
        shard.close()
    group.add("rows", stored[0])
    group.finished()
    group.log(f"finished: {stored[0]} row(s) in {shard_folder(run_folder, group.rank)}")
    return stored[0]


def global_bar(group: Group, advance: Callable[..., None], start: int, label: str):
    """``poll()``: moves rank 0's bar to the group's count of stored rows."""
    shown = [start]

    def poll() -> None:
        now = start + group.add("done", 0)
        if now > shown[0]:
            advance(now - shown[0], label)
            shown[0] = now

    return poll


def torchrun_command(sweep_args: Sequence[str], nproc_per_node: str, nnodes: str = "1",
                     rdzv_endpoint: str | None = None, max_restarts: int | None = None,
                     rdzv_id: str = "xres-sweep") -> str:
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
        parts += ["--nnodes", shlex.quote(str(nnodes)), "--nproc-per-node",
                  str(nproc_per_node), "--rdzv-backend", "c10d", "--rdzv-endpoint", endpoint,
                  "--rdzv-id", rdzv_id]
    if max_restarts is not None:
        parts += ["--max-restarts", str(int(max_restarts))]
    parts += ["-m", "xres", "sweep"] + [shlex.quote(str(a)) for a in sweep_args]
    return " ".join(parts)
