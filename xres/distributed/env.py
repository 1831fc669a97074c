"""The environment torchrun sets: this process's rank and group, and each rank's device(s)."""

from __future__ import annotations

import os
from dataclasses import dataclass

from xres.errors import XresError

Key = tuple[int, str]  # a job: (resolution, pair or query name)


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


def seconds_from_env(name: str, default: float) -> float:
    """A positive number of seconds from the environment variable ``name`` (``default``
    when unset or empty).

    Raises:
        XresError: the value is not a positive number.
    """
    text = os.environ.get(name, "")
    try:
        value = float(text) if text.strip() else float(default)
    except ValueError:
        raise XresError(f"{name} must be a number of seconds, got {text!r}") from None
    if value <= 0:
        raise XresError(f"{name} must be positive, got {text!r}")
    return value
