"""The ResNet stem's max pooling: torch's ``MaxPool2d``, with a faster CPU pass for inference.

torch's CPU ``max_pool2d`` of an NCHW float32 map reads each window element by element: at
3840 px the stem's (64, 1920, 1440) map took 0.78 s per image on a 2-core EPYC, the numba
pass of ``pool_kernel`` 0.07 s, with the same bits (its docstring says why). It serves
inference only (no autograd), on the CPU, float32, contiguous NCHW, the stem's 3 x 3 / 2
window with padding 1; anything else, or ``KERNEL = False``, runs torch's.
"""

from __future__ import annotations

import torch
from torch import nn

KERNEL = True  # False: always torch's max_pool2d (the official network's operation)


class MaxPool(nn.MaxPool2d):
    """``nn.MaxPool2d`` (no weights: checkpoints are unchanged); see the module docstring."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if KERNEL and _kernel_applies(self, x):
            return max_pool_3x3_s2(x)
        return super().forward(x)


def _kernel_applies(pool: nn.MaxPool2d, x: torch.Tensor) -> bool:
    settings = (pool.kernel_size, pool.stride, pool.padding, pool.dilation)
    return (
        settings in ((3, 2, 1, 1), ((3, 3), (2, 2), (1, 1), (1, 1)))
        and not pool.ceil_mode
        and not pool.return_indices
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and x.dim() == 4
        and x.is_contiguous()
        and x.shape[-2] > 0
        and x.shape[-1] > 0
        and not (torch.is_grad_enabled() and x.requires_grad)
    )


def max_pool_3x3_s2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 3, 2, 1)`` of a contiguous CPU float32 (N, C, H, W), by the numba
    pass, bit for bit."""
    from xres.model import jit, pool_kernel

    n, c, h, w = x.shape
    out = x.new_empty(n, c, (h + 1) // 2, (w + 1) // 2)
    if out.numel():
        jit.threads()
        pool_kernel.max_pool_3x3_s2(
            jit.as_numpy(x.reshape(n * c, h, w)), jit.as_numpy(out.view(n * c, *out.shape[2:]))
        )
    return out
