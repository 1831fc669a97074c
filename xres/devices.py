"""Devices parsed once at the entry point: ``cpu``, ``cuda``, ``cuda:1``, ``auto``; the
precision rules that go with them; placing the model's stages on several devices.

Precision (recorded in a sweep's manifest, :func:`precision_settings`):

- fp32 everywhere on CPU. On CUDA the coarse correlation (and learned consensus) runs in
  fp16, as the official evaluation, when *every* device of the process is CUDA
  (:func:`half_correlation`): one rule for one device and for a ``--devices`` split, so a
  split over ``cpu,cuda:0`` runs (and records) fp32 whatever stage lands where.
- No TF32: matching runs inside :func:`exact_precision`, which turns TF32 off for matrix
  products and cuDNN convolutions (PyTorch enables it for cuDNN convolutions by default on
  Ampere and newer, about 1e-3 relative in the backbone), so a GPU's fp32 stages round as
  the CPU's do, and the fast path's bounds hold (``xres.model.fast.bound_margin``).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from xres.errors import XresError


def parse_device(spec: str | torch.device | None) -> torch.device:
    """A torch.device from a user string; ``auto`` = first CUDA device if any, else CPU."""
    if isinstance(spec, torch.device):
        return spec
    spec = (spec or "cpu").strip().lower()
    if spec == "auto":
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except RuntimeError:
        raise XresError(f"unknown device {spec!r}: use cpu, cuda, cuda:N or auto") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise XresError(
                f"device {spec!r} asked for but CUDA is not available here; use --device cpu"
            )
        index = device.index or 0
        if index >= torch.cuda.device_count():
            raise XresError(
                f"device {spec!r} does not exist: {torch.cuda.device_count()} CUDA device(s)"
            )
    elif device.type != "cpu":
        raise XresError(f"unsupported device {spec!r}: use cpu, cuda, cuda:N or auto")
    return device


def parse_devices(spec: str) -> list[torch.device]:
    """A comma-separated device list (``cuda:0,cuda:1``)."""
    return [parse_device(part) for part in spec.split(",") if part.strip()]


def half_correlation(devices) -> bool:
    """Whether the coarse correlation runs in fp16: when every device is CUDA (the official
    evaluation's setting), never on a list with a CPU in it."""
    devices = [parse_device(d) if not isinstance(d, torch.device) else d for d in devices]
    return bool(devices) and all(d.type == "cuda" for d in devices)


@contextmanager
def exact_precision():
    """No TF32 in fp32 matrix products and cuDNN convolutions within the block; the
    previous settings come back after it. Used as a decorator by the matcher."""
    matmul, cudnn = torch.backends.cuda.matmul, torch.backends.cudnn
    saved = (matmul.allow_tf32, cudnn.allow_tf32)
    matmul.allow_tf32 = cudnn.allow_tf32 = False
    try:
        yield
    finally:
        matmul.allow_tf32, cudnn.allow_tf32 = saved


def precision_settings(half: bool) -> dict:
    """The precision a match runs with (inside :func:`exact_precision`), for the manifest."""
    with exact_precision():
        return {
            "coarse_correlation": "fp16" if half else "fp32",
            "other_stages": "fp32",
            "tf32_matmul": bool(torch.backends.cuda.matmul.allow_tf32),
            "tf32_cudnn": bool(torch.backends.cudnn.allow_tf32),
        }


# --- placing the model's stages on devices (the paper's multi-GPU inference) ---------------

STAGES = ("backbone", "coarse", "fine")


@dataclass(frozen=True)
class Slot:
    """One entry of ``--devices``: a name (``cuda:1``, ``cpu#0``) and its torch device."""

    name: str
    device: torch.device


@dataclass
class Placement:
    """Which slot runs each stage; ``moves`` records what crossed between slots."""

    stages: dict  # stage -> Slot
    moves: list = field(default_factory=list)  # (tensor name, bytes, from slot, to slot)

    def device(self, stage: str) -> torch.device:
        return self.stages[stage].device

    def move(self, name: str, tensor, src: str, dst: str):
        """Bring ``tensor`` (or a CoarseStats) from stage ``src``'s slot to stage ``dst``'s."""
        a, b = self.stages[src], self.stages[dst]
        if a.name == b.name:
            return tensor
        nbytes = (
            tensor.nbytes()
            if hasattr(tensor, "nbytes") and callable(tensor.nbytes)
            else tensor.numel() * tensor.element_size()
        )
        self.moves.append((name, int(nbytes), a.name, b.name))
        return tensor.to(b.device)

    def describe(self) -> dict:
        return {stage: slot.name for stage, slot in self.stages.items()}


def parse_slots(spec: str | None) -> list[Slot]:
    """``--devices cuda:0,cuda:1`` -> slots; repeated entries get ``#k`` names (``cpu,cpu``
    gives two CPU slots, which runs everything on the CPU but exercises the placement)."""
    parts = [p.strip() for p in (spec or "cpu").split(",") if p.strip()]
    if not parts:
        raise XresError("--devices is empty: give e.g. cpu, cuda:0 or cuda:0,cuda:1")
    slots, seen = [], {}
    for part in parts:
        device = parse_device(part)
        key = str(device)
        seen[key] = seen.get(key, -1) + 1
        slots.append(Slot(key if parts.count(part) == 1 else f"{key}#{seen[key]}", device))
    return slots


def free_memory(device: torch.device) -> int:
    """Free bytes on a device. CUDA: the driver's free figure plus what PyTorch's caching
    allocator holds but no tensor uses (the driver counts that cache as used, so a plan or
    budget would otherwise shrink after a large pair, and the same pair run another way);
    CPU: MemAvailable."""
    if device.type == "cuda":
        cached = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(torch.cuda.mem_get_info(device)[0]) + max(0, int(cached))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 << 30


def stage_memory(height: int, width: int, channels: int = 256) -> dict:
    """Rough bytes each stage needs for a pair resized to (height, width)."""
    fine = (height // 4) * (width // 4)
    coarse = (height // 16) * (width // 16)
    return {
        "backbone": 2 * fine * channels * 4 * 8,  # activations of both images
        "coarse": coarse * coarse * 4,  # the whole 4D correlation
        "fine": 2 * fine * channels * 4 + (512 << 20),
    }  # fine features + working tiles


def plan_placement(
    slots: list[Slot], need: dict | None = None, free: dict | None = None
) -> Placement:
    """Assign stages to slots: the stage needing most memory goes to the slot with most free
    memory left, and so on (greedy); one slot takes everything.

    Args:
        need: bytes per stage (``stage_memory``); default: equal needs, stages in order.
        free: bytes per slot name; default: measured with ``free_memory``.
    """
    if len(slots) == 1:
        return Placement({stage: slots[0] for stage in STAGES})
    need = need or {stage: 1 for stage in STAGES}
    left = dict(free) if free else {s.name: free_memory(s.device) for s in slots}
    if len({s.device for s in slots}) == 1 and not free:
        share = left[slots[0].name] // len(slots)  # slots of one device share its memory
        left = {s.name: share for s in slots}
    by_name = {s.name: s for s in slots}
    stages, used = {}, set()
    for stage in sorted(STAGES, key=lambda st: -need[st]):
        # prefer a slot no stage uses yet, so several devices all work
        candidates = [s for s in slots if s.name not in used] or slots
        best = max(candidates, key=lambda s: left[s.name])
        stages[stage] = by_name[best.name]
        left[best.name] -= need[stage]
        used.add(best.name)
    return Placement({stage: stages[stage] for stage in STAGES})


def memory_budget_bytes(gigabytes: float | None) -> int | None:
    """``--memory-budget GB`` in bytes (GiB, as the budget is compared with tensor sizes);
    None stays None: the default share of free memory."""
    return None if gigabytes is None else int(gigabytes * (1 << 30))
