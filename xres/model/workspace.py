"""Memory kept from one match to the next: the buffers of the whole coarse correlation and
of its strip maxima.

A sweep matches hundreds of pairs at one resolution, and each in-memory match writes a new
C0 (7.46 GB at 3840 px). The pages of a new CPU tensor are faulted in as it is first written:
about 0.45 s for C0 at 3840 px on a machine that has them at hand, and 1.5 to 5 s on a
virtual machine whose balloon driver has handed the freed pages back to its host
(``benchmarks/bench_first_touch.py``). Writing each pair's C0 into the previous pair's buffer
skips that. The product and its bits are the same (the same GEMM into the same layout).
The strip maxima (two tensors of 467 MB at 3840 px) are written once per match too: in the
in-memory mode they are kept in their own slots. The tiled mode, for little memory, keeps
nothing between pairs.

On other devices the workspace holds nothing: torch's CUDA caching allocator already keeps
freed blocks for the next tensor of that size.
"""

from __future__ import annotations

import math

import torch

CORRELATION = "correlation"
ROW_STRIPS = "row strips"
COLUMN_STRIPS = "column strips"


class Workspace:
    """Reusable CPU buffers, one per named slot, each grown to the largest tensor asked of it.

    ``take`` hands out a view of a slot's buffer; its caller must be done with that view
    before the next ``take`` of that slot (one match at a time, as a sweep's method matches
    its pairs). The slots in use: ``CORRELATION`` (C2, kept whole) and ``ROW_STRIPS`` /
    ``COLUMN_STRIPS`` (its strip maxima, 1/16 of it each).
    """

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    @property
    def nbytes(self) -> int:
        """Bytes held between matches, in all slots (0 when nothing is held)."""
        return sum(self.nbytes_of(slot) for slot in self._buffers)

    def nbytes_of(self, slot: str) -> int:
        """Bytes held in one slot."""
        buffer = self._buffers.get(slot)
        return 0 if buffer is None else buffer.numel() * buffer.element_size()

    def take(
        self,
        numel: int,
        dtype: torch.dtype,
        device: torch.device | str,
        slot: str = CORRELATION,
    ) -> torch.Tensor:
        """A 1-D tensor of ``numel`` elements with unspecified values: a view of the slot's
        buffer where it is large enough and of this dtype, else a new buffer (the old one is
        dropped first, so that the two are never held together)."""
        device = torch.device(device)
        if device.type != "cpu":
            return torch.empty(numel, dtype=dtype, device=device)
        held = self._buffers.get(slot)
        if held is None or held.dtype != dtype or held.numel() < numel:
            del held
            self._buffers.pop(slot, None)  # the old buffer is freed before the new one is made
            self._buffers[slot] = torch.empty(numel, dtype=dtype)
        return self._buffers[slot][:numel]

    def release(self, slot: str | None = None) -> None:
        """Hand one slot's buffer back, or every slot's (None: the tiled mode,
        ``forget_features``)."""
        if slot is None:
            self._buffers.clear()
        else:
            self._buffers.pop(slot, None)


def empty(workspace: Workspace | None, slot: str, *shape: int) -> torch.Tensor:
    """A float32 CPU tensor of ``shape`` with unspecified values, from the workspace's slot
    where there is one."""
    if workspace is None:
        return torch.empty(*shape)
    return workspace.take(math.prod(shape), torch.float32, "cpu", slot).view(*shape)
