"""The process group of one rank: forming it within a timeout, broadcast and gather of small
objects, group-wide counters, and rank 0's wait for the others."""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

from xres.distributed.env import DistInfo, seconds_from_env
from xres.distributed.messages import release_messages
from xres.errors import XresError

BACKEND = "gloo"
LOGS_DIR = "logs"
# forming the group waits this long (s) for every rank at most, then fails with one line
INIT_TIMEOUT_ENV = "XRES_DIST_INIT_TIMEOUT_S"
DEFAULT_INIT_TIMEOUT_S = 300
# collectives wait this long (s) for the slowest rank's set-up (dataset, model) at most
TIMEOUT_ENV = "XRES_DIST_TIMEOUT_S"
DEFAULT_TIMEOUT_S = 2 * 3600


def choose_backend(device: str | None = None, info: DistInfo | None = None) -> str:
    """The group's backend: gloo on every rank, whatever its device.

    Every rank of a group must choose the same backend, and a choice from each rank's device
    cannot be made to agree (``--device cuda:0`` on every rank, a ``--devices`` group per
    rank, CPU ranks beside GPU ones; NCCL also refuses two ranks on one GPU). The group
    carries only the plan and a few counters, which gloo moves through host memory."""
    return BACKEND


class Group:
    """The initialised process group of this rank: broadcast, counters, and the wait.

    Forming the group waits at most ``XRES_DIST_INIT_TIMEOUT_S`` (default 5 min): a rank
    that never comes (a failed restart, a wrong rendezvous address) gives a one-line error
    instead of a hang. The collectives of the set-up (rank 0 making the dataset or merging
    shards while the others wait) run on a second group that waits up to
    ``XRES_DIST_TIMEOUT_S`` (default 2 h).
    """

    def __init__(self, info: DistInfo, device: str | None = None) -> None:
        import torch.distributed as dist

        self.info, self.device = info, device
        self.rank, self.world_size = info.rank, info.world_size
        self.is_main = info.is_main
        self.backend = choose_backend(device, info)
        init_s = seconds_from_env(INIT_TIMEOUT_ENV, DEFAULT_INIT_TIMEOUT_S)
        setup_s = seconds_from_env(TIMEOUT_ENV, DEFAULT_TIMEOUT_S)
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

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank."""
        box = [obj]
        self._dist.broadcast_object_list(box, src=0, group=self._pg)
        return box[0]

    def gather(self, obj: Any) -> list:
        """Every rank's ``obj``, in rank order, on every rank."""
        out = [None] * self.world_size
        self._dist.all_gather_object(out, obj, group=self._pg)
        return out

    def barrier(self) -> None:
        self._dist.barrier(group=self._pg)

    def from_main(self, step: Callable[[], Any]) -> Any:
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

    def agree(self, step: Callable[[], Any]) -> Any:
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
    def main_first(self) -> Iterator[None]:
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


@contextmanager
def session(info: DistInfo, device: str | None = None) -> Iterator[Group]:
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
