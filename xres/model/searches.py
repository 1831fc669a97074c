"""The two searches behind one interface: the coarse, query and fine stages of matching a pair.

- :class:`DenseSearch`, the reference: the whole filtered 4D correlation, and every fine
  query correlated with every fine target position (:func:`xres.model.reweight.dense_best_matches`).
- :class:`FastSearch`, the default: tiled coarse statistics and exact pruning
  (:mod:`xres.model.fast`; why it is exact is written there). The same matches.

A search is made for one pair and :func:`xres.model.matcher.match_pair` drives it stage by
stage (the interface, :class:`Search`):

1. ``layout(fine)``: each fine map as the search reads it, right after its backbone pass;
2. ``coarse(features)``: the coarse stage, on the ``coarse`` stage's device;
   ``to_fine_stage()`` then hands its result to the ``fine`` stage's device;
3. ``queries(selection)``: the fine cells of A to match, in the official order
   (:func:`xres.model.extract.select_queries`);
4. ``best(queries, source_is_A)``: each query's best match in the other image, for the
   mutual check (:func:`xres.model.extract.mutual_matches`), with ``pair_bound`` and
   ``staged`` where the search can bound the pairs' scores (None otherwise).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch

from xres.devices import Placement
from xres.model import extract, fast, reweight
from xres.model.correlation import correlation_4d
from xres.model.features import PairFeatures
from xres.model.workspace import Workspace
from xres.model.xrcnet import XRCNet


class Search(Protocol):
    """What :func:`xres.model.matcher.match_pair` calls on a search (see the module docstring)."""

    pair_bound: extract.PairBound | None
    staged: Callable[[torch.Tensor], Any] | None

    def layout(self, fine: torch.Tensor) -> Any: ...

    def coarse(self, features: PairFeatures) -> None: ...

    def to_fine_stage(self) -> None: ...

    def queries(self, selection: str) -> torch.Tensor: ...

    def best(
        self, queries: torch.Tensor, source_is_A: bool
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


class DenseSearch:
    """The straightforward reference on one device: the filtered 4D correlation held whole,
    both passes over every fine target position."""

    pair_bound = None  # no bounds: the backward pass runs on every pair
    staged = None

    def __init__(
        self,
        model: XRCNet,
        placement: Placement,
        memory_budget: int | None = None,
        workspace: Workspace | None = None,
    ):
        # memory_budget, workspace: not used, the reference holds the whole tensor whatever
        # its size, in memory of its own
        if len({slot.name for slot in placement.stages.values()}) > 1:
            raise ValueError("the dense reference path runs on one device")
        self.model, self.ratio = model, model.config.fine_coarse_ratio
        self.device = placement.device("fine")

    def layout(self, fine: torch.Tensor) -> torch.Tensor:
        return fine

    def coarse(self, features: PairFeatures) -> None:
        self.features = features
        self.corr = self.model.filter_correlation(
            correlation_4d(features.coarse_A, features.coarse_B)
        )

    def to_fine_stage(self) -> None:  # one device: nothing to hand over
        pass

    def queries(self, selection: str) -> torch.Tensor:
        return extract.select_queries(self.corr, self.features.fine_shape_A, self.ratio, selection)

    def best(self, queries: torch.Tensor, source_is_A: bool) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features
        source, target = (f.fine_A, f.fine_B) if source_is_A else (f.fine_B, f.fine_A)
        return reweight.dense_best_matches(
            self.corr, source, target, queries.to(self.device), self.ratio, source_is_A
        )


class FastSearch:
    """Tiled coarse statistics (the 4D tensor is held only when it fits ``memory_budget``
    bytes, or when learned consensus needs it) and the exact pruned fine search."""

    def __init__(
        self,
        model: XRCNet,
        placement: Placement,
        memory_budget: int | None = None,
        workspace: Workspace | None = None,
    ):
        self.model, self.ratio, self.placement = model, model.config.fine_coarse_ratio, placement
        self.device = placement.device("fine")
        self.memory_budget = memory_budget
        self.workspace = workspace

    def layout(self, fine: torch.Tensor) -> fast.FineGrid:
        return fast.FineGrid.of(fine, self.ratio)

    def coarse(self, features: PairFeatures) -> None:
        device = self.placement.device("coarse")
        held = 0 if self.workspace is None else self.workspace.nbytes
        budget = (
            self.memory_budget if self.memory_budget is not None else default_budget(device, held)
        )
        filtered = None
        if self.model.NeighConsensus is not None:  # learned 4D convolutions need the whole tensor
            self.model.NeighConsensus.to(device)
            filtered = self.model.filter_correlation(
                correlation_4d(features.coarse_A, features.coarse_B)
            )
        self.features = features
        self.stats = fast.coarse_stats(
            features.coarse_A,
            features.coarse_B,
            budget,
            filtered=filtered,
            workspace=self.workspace,
        )

    def to_fine_stage(self) -> None:
        self.stats = self.placement.move("coarse statistics", self.stats, "coarse", "fine")

    def queries(self, selection: str) -> torch.Tensor:
        return extract.select_queries(
            None,
            self.features.fine_shape_A,
            self.ratio,
            selection,
            coarse_max=self.stats.max2_row,
        )

    def best(self, queries: torch.Tensor, source_is_A: bool) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features
        source, target = (f.fine_A, f.fine_B) if source_is_A else (f.fine_B, f.fine_A)
        return fast.fast_best_matches(
            self.stats, source, target, queries.to(self.device), self.ratio, source_is_A
        )

    def staged(self, queries: torch.Tensor) -> fast.StagedSearch:
        """The forward search, its step 2 held back (see ``extract.mutual_matches``)."""
        f = self.features
        return fast.StagedSearch(
            self.stats, f.fine_A, f.fine_B, queries.to(self.device), self.ratio, True
        )

    def pair_bound(
        self, queries: torch.Tensor, to_B: torch.Tensor, score_AB: torch.Tensor
    ) -> torch.Tensor:
        """An upper bound on each pair's final score, should it be mutual."""
        return fast.pair_bounds(
            self.stats, queries, to_B, score_AB, self.ratio, self.features.fine_A
        )


SEARCHES = {"fast": FastSearch, "dense": DenseSearch}


def default_budget(device: torch.device, held: int = 0) -> int:
    """Bytes of 4D correlation to hold at once: 40% of free memory (CPU RAM or GPU).

    ``held``: bytes this process already holds for the correlation (a workspace's buffer,
    ``xres.model.workspace``), counted as free: the match writes into them. Without it, a
    sweep's second pair would see its first pair's buffer as used memory and could fall to
    the tiled mode."""
    free = free_bytes(device)
    return 4 << 30 if free is None else int((free + held) * 0.4)


def free_bytes(device: torch.device) -> int | None:
    """Free memory of ``device``: CUDA's free memory with PyTorch's unused cache counted as
    free, or the CPU's ``MemAvailable``; None where it cannot be read."""
    if device.type == "cuda":
        from xres.devices import free_memory

        return int(free_memory(device))
    try:
        with open("/proc/meminfo") as f:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in f}
        return info.get("MemAvailable", 8 << 30)
    except OSError:
        return None
