"""Memory kept from one match to the next: the buffer of the whole coarse correlation.

A sweep matches hundreds of pairs at one resolution, and each in-memory match writes a new
C0 (7.46 GB at 3840 px). The pages of a new CPU tensor are faulted in as it is first written:
about 0.45 s for C0 at 3840 px on a machine that has them at hand, and 1.5 to 5 s on a
virtual machine whose balloon driver has handed the freed pages back to its host
(``benchmarks/bench_first_touch.py``). Writing each pair's C0 into the previous pair's buffer
skips that. The product and its bits are the same (the same GEMM into the same layout).

On other devices the workspace holds nothing: torch's CUDA caching allocator already keeps
freed blocks for the next tensor of that size.
"""

from __future__ import annotations

import torch


class Workspace:
    """One reusable CPU buffer, grown to the largest tensor asked of it.

    ``take`` hands out a view of the buffer; its caller must be done with that view before
    the next ``take`` (one match at a time, as a sweep's method matches its pairs).
    """

    def __init__(self) -> None:
        self._buffer: torch.Tensor | None = None

    @property
    def nbytes(self) -> int:
        """Bytes held between matches (0 when nothing is held)."""
        buffer = self._buffer
        return 0 if buffer is None else buffer.numel() * buffer.element_size()

    def take(self, numel: int, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
        """A 1-D tensor of ``numel`` elements with unspecified values: a view of the held
        buffer where it is large enough and of this dtype, else a new buffer (the old one is
        dropped first, so that the two are never held together)."""
        device = torch.device(device)
        if device.type != "cpu":
            return torch.empty(numel, dtype=dtype, device=device)
        held = self._buffer
        if held is None or held.dtype != dtype or held.numel() < numel:
            del held
            self._buffer = None  # the old buffer is freed before the new one is made
            self._buffer = torch.empty(numel, dtype=dtype)
        return self._buffer[:numel]

    def release(self) -> None:
        """Hand the buffer back (a match that will not use it: the tiled mode)."""
        self._buffer = None
