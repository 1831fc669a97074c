"""What every numba kernel of xres shares: its thread count, and tensors handed to it.

The kernels themselves (``xres.model.pool_kernel``, ``xres.model.fast.kernels``) are
imported lazily by their callers, so ``import xres`` does not pay for numba.
"""

from __future__ import annotations

import numba
import numpy as np
import torch


def threads() -> int:
    """Numba's threads for the next kernel: torch's (``--threads``, ``torch.set_num_threads``)."""
    count = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(count)
    return count


def as_numpy(tensor: torch.Tensor) -> np.ndarray:
    """The tensor's memory as a numpy array (no copy): CPU and contiguous."""
    return tensor.detach().numpy()
