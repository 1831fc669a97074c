"""xres: find the optimal test resolution X of dense correspondence networks.

Conventions (stated once, used everywhere):
- Coordinates are (x, y) pixels of the native image unless a name ends in ``_resized``.
- Homographies map image-1 pixels to image-k pixels (HPatches ``H_1_k``).
- Images enter as uint8 RGB arrays of shape (H, W, 3).
"""

__version__ = "0.1.0"
