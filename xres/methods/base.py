"""The method interface: what a matcher must provide to run in ``xres sweep``.

A method is an object with:

- ``name``: short identifier stored in the run manifest (``"xrcnet"``, ``"sift"``).
- ``describe() -> dict``: JSON-serialisable settings that define its results (checkpoint hash,
  config, ...). A run refuses to resume with a method whose description differs.
- ``match(image_A, image_B, resolution, top) -> Matches``: images are uint8 RGB (H, W, 3)
  in native size; the method resizes them itself (longer side ``resolution``) and returns
  at most ``top`` matches in NATIVE pixels, best first.

Adding a matcher is one module that defines such a class and one line in ``build_method``.

The plugin contract (``--method module:Class`` or an entry point of group ``xres.methods``,
:mod:`xres.methods.registry`), checked when the method is built:

- the class (any callable) is called with keywords: ``device`` (``"cpu"``, ``"cuda:0"``, ...)
  always, ``checkpoint`` (an absolute ``Path``) and ``config`` when ``--checkpoint`` /
  ``--config`` are given, ``devices`` (a list) with ``--devices``; accept ``**kwargs`` to
  ignore those it does not use;
- ``name``: letters, digits, ``. _ -``; it names the run (``<dataset>-<name>-<hash>``);
- ``describe()``: a JSON-serialisable dict of everything that changes the matches: a version
  of the code, the weights' sha256 (never only a path: the same file elsewhere is the same
  run, another file at the same path is not), thresholds, input size rules. It is the run's
  ``method_config``: a resume with another description is refused;
- ``match(image_A, image_B, resolution, top)``: ``image_*`` uint8 RGB arrays (H, W, 3) of
  the native images; ``resolution`` the longer side in px the method should work at (it
  resizes itself and may round, e.g. to a multiple of 8: say so in ``describe()``); returns
  :class:`Matches` with at most ``top`` matches, best first, as float (N, 2) x y arrays in
  NATIVE pixels of each image (pixel centres at integers: x = 0 is the centre of the first
  column) and (N,) scores, higher is better. A ``ValueError`` (or ``XresError``) fails that
  pair, its message stored as the reason; ``MemoryError`` or a ``RuntimeError`` saying "out
  of memory" records it (and the rest of its resolution) as ``oom``; any other exception
  stops the sweep (the rows stored so far are kept).

Optional, for a cheaper sweep (:mod:`xres.eval.sweep`; XRCNet has both):

- ``reuses_features = True`` with ``match(..., reuse_A=KEY)``: KEY names image A (its path);
  the method may keep A's features for the next call with the same KEY (image 1 of an
  HPatches sequence is in five pairs) and must return the same matches as without;
  ``forget_features()`` drops what it kept, features and any buffer kept between pairs
  (the sweep calls it after each resolution);
- ``prepare_inputs(image_A, image_B, resolution) -> object`` with ``match(..., prepared=obj)``:
  the resize and other input work, run by the sweep's loader thread one pair ahead.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from xres.matches import Matches

__all__ = ["Matches", "Method"]


class Method(Protocol):
    name: str

    def describe(self) -> dict: ...

    def match(
        self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int
    ) -> Matches: ...
