"""Reductions of boolean masks along a dimension, as ``Tensor.any`` / ``Tensor.all``.

On the CPU, torch's ``any`` and ``all`` of a large boolean tensor take 20-40x as long as
``amax`` / ``amin`` of the same bytes read as uint8 (torch 2.13, a (100, 43000) mask: about
2 ms against 0.08 ms), and the full search reduces masks of that size thousands of times per
pair at 3840 px. The answers are the same.
"""

from __future__ import annotations

import torch


def any_along(mask: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """``mask.any(dim)`` (all dimensions where ``dim`` is None)."""
    if _empty(mask, dim):
        return mask.any() if dim is None else mask.any(dim=dim)
    bytes_ = mask.view(torch.uint8)
    return (bytes_.amax() if dim is None else bytes_.amax(dim=dim)).bool()


def all_along(mask: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """``mask.all(dim)`` (all dimensions where ``dim`` is None)."""
    if _empty(mask, dim):
        return mask.all() if dim is None else mask.all(dim=dim)
    bytes_ = mask.view(torch.uint8)
    return (bytes_.amin() if dim is None else bytes_.amin(dim=dim)).bool()


def _empty(mask: torch.Tensor, dim: int | None) -> bool:
    # amax / amin refuse an empty reduction, where any / all answer False / True
    return mask.numel() == 0 or (dim is not None and mask.shape[dim] == 0)
