"""xres: find the optimal test resolution X of dense correspondence networks.

Conventions (stated once, used everywhere):
- Coordinates are (x, y) pixels of the native image unless a name ends in ``_resized``.
- Homographies map image-1 pixels to image-k pixels (HPatches ``H_1_k``).
- Images enter as uint8 RGB arrays of shape (H, W, 3).
"""

import os

# Large CPU tensors in transparent huge pages: one page fault per 2 MB instead of per 4 KB.
# The backbone's activations and the coarse correlation are fresh tensors of hundreds of MB
# per image and pair; with it a match at 1200, 2400 and 3840 px took 10%, 22% and 26% less
# time on this project's CPU (docs/performance.md, "Huge pages"). PyTorch
# reads the setting once, at its first allocation of 2 MB or more, so it is set on import,
# before any such allocation; THP_MEM_ALLOC_ENABLE=0 in the environment turns it off.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"
