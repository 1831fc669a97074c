"""Devices parsed once at the entry point: ``cpu``, ``cuda``, ``cuda:1``, ``auto``."""

from __future__ import annotations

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
            raise XresError(f"device {spec!r} asked for but CUDA is not available here; use --device cpu")
        index = device.index or 0
        if index >= torch.cuda.device_count():
            raise XresError(f"device {spec!r} does not exist: {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise XresError(f"unsupported device {spec!r}: use cpu, cuda, cuda:N or auto")
    return device


def parse_devices(spec: str) -> list[torch.device]:
    """A comma-separated device list (``cuda:0,cuda:1``)."""
    return [parse_device(part) for part in spec.split(",") if part.strip()]
