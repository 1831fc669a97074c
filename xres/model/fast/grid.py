"""Fine features laid out cell by cell, so that a coarse cell's r x r features are one block."""

from __future__ import annotations

import torch

from xres.model.fast import bounds, knobs


class FineGrid:
    """A fine feature map stored cell by cell: ``cells`` (L + 1, r*r, C), the r x r fine
    features of each coarse cell one contiguous block (row-major inside the cell), and an
    extra all-zero block standing for "no cell". Built once per image, used both ways."""

    def __init__(self, features: torch.Tensor, ratio: int):
        _, c, hf, wf = features.shape
        self.ratio, self.hf, self.wf = ratio, hf, wf
        self.h, self.w = hf // ratio, wf // ratio
        self.no_cell = self.h * self.w
        self.cells = features.new_zeros(self.no_cell + 1, ratio * ratio, c)
        self.cells[:-1].view(self.h, self.w, ratio, ratio, c).copy_(
            features[0].view(c, self.h, ratio, self.w, ratio).permute(1, 3, 2, 4, 0)
        )
        # (r*r,) flat offsets of a cell's positions from its origin, row-major
        positions = torch.arange(ratio, device=features.device)
        self.offsets = positions.repeat_interleave(ratio) * wf + positions.repeat(ratio)
        self._bounds = None
        self._means_t = None  # (C, L) the cells' means, transposed (``mean_products``)
        self._projections = {}
        self._mean_projections = {}
        # full-search blocks that probed by the cell-mean estimate first, and how many that
        # probe resolved (``cheap_probe_pays``)
        self._cheap_probes = [0, 0]

    def to(self, device: torch.device) -> FineGrid:
        moved = object.__new__(FineGrid)
        moved.__dict__.update(
            self.__dict__,
            cells=self.cells.to(device),
            offsets=self.offsets.to(device),
            _bounds=None,
            _means_t=None,
            _projections={},
            _mean_projections={},
            _cheap_probes=[0, 0],
        )
        return moved

    def nbytes(self) -> int:
        return self.cells.numel() * self.cells.element_size()

    @classmethod
    def of(cls, features, ratio: int) -> FineGrid:
        return features if isinstance(features, cls) else cls(features, ratio)

    @property
    def device(self) -> torch.device:
        return self.cells.device

    def gather(self, cells: torch.Tensor) -> torch.Tensor:
        """The fine features of coarse cells (n, m) -> (n, m * r * r, C)."""
        n, m = cells.shape
        flat = self.cells.view(self.cells.shape[0], -1)
        return torch.index_select(flat, 0, cells.reshape(-1)).view(n, m * self.ratio**2, -1)

    def flat_indices(self, cells: torch.Tensor) -> torch.Tensor:
        """Row-major flat fine indices of the r x r positions of cells (n, m) -> (n, m*r*r)."""
        return (self.origins(cells).unsqueeze(-1) + self.offsets).flatten(-2)

    def origins(self, cells: torch.Tensor) -> torch.Tensor:
        """Flat fine index of each cell's first (top-left) position, same shape as cells."""
        r = self.ratio
        return (cells // self.w) * (r * self.wf) + (cells % self.w) * r

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean fine feature of each cell (L, C) and the largest distance of the cell's fine
        features from it (L,): for a unit query q, ``|q . f| <= |q . mean| + radius``
        (``bounds.cell_cosine_bounds``)."""
        if self._bounds is None:
            self._bounds = bounds.cell_cosine_bounds(self.cells[:-1])
        return self._bounds

    def mean_products(self, queries: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """``q . mean`` of each of ``cells`` (m,) for queries (n, C): (n, m). Where the cells
        are at least half the grid, one product with every cell's mean (kept transposed, the
        product's fast layout) and its columns picked (100 queries, 43k cells as at 3840 px:
        23 ms against 51 ms for the gathered means, in a microbenchmark). Either way every
        entry is a float32 dot product of C terms: its rounding is inside the bounds' margin
        (``bounds._beats``)."""
        mean = self.bounds()[0]
        if 2 * cells.numel() < mean.shape[0]:
            return queries @ mean[cells].t()
        if self._means_t is None:
            self._means_t = mean.t().contiguous()
        return (queries @ self._means_t).index_select(1, cells)

    def mean_cosines(
        self, queries: torch.Tensor, cells: torch.Tensor, scored_unit: float
    ) -> bounds.MeanCosines:
        """``q . mean`` of each of ``cells`` (m,) for queries (n, C), or an estimate of it,
        and what bounds its magnitude (``bounds.MeanCosines``). With
        ``knobs.MEAN_PROJECTION_DIMS`` the estimate and bound of the means' projection on
        that many principal directions (``CellProjection.dot_bounds``): k + 1 multiply-adds
        a cell instead of C, where the full search of a flat map makes these products for
        most of the grid. Else (0, or more than half the channels) the exact products
        (``mean_products``) and their magnitude. The estimate only orders the probe
        (``search._needed_cells``), and either bound holds: the answers are the same."""
        dims = knobs.MEAN_PROJECTION_DIMS
        if dims < 1 or 2 * dims > self.cells.shape[-1]:
            exact = self.mean_products(queries, cells)
            zero = exact.new_zeros(max(exact.shape))
            return bounds.MeanCosines(exact, zero[: exact.shape[0]], zero[: exact.shape[1]], 0.0)
        key = (dims, scored_unit)
        if key not in self._mean_projections:  # one feature per cell: its mean
            means = self.bounds()[0].unsqueeze(1)
            self._mean_projections[key] = bounds.CellProjection(means, dims, scored_unit)
        return self._mean_projections[key].dot_bounds(queries, cells)

    def projection(self, dims: int, scored_unit: float) -> bounds.CellProjection | None:
        """The cells' bound from ``dims`` principal directions (``bounds.CellProjection``),
        built on first use; None where it cannot save work (``dims`` < 1, or more than half
        the channels)."""
        if dims < 1 or 2 * dims > self.cells.shape[-1]:
            return None
        key = (dims, scored_unit)
        if key not in self._projections:
            self._projections[key] = bounds.CellProjection(self.cells, dims, scored_unit)
        return self._projections[key]

    def cheap_probe_pays(self) -> bool:
        """Whether the full search should probe a large union by the cell-mean estimate before
        the projection's screen (``search._needed_cells``): yes for the first
        ``knobs.CHEAP_PROBE_TRIALS`` blocks, then while at least ``knobs.CHEAP_PROBE_SHARE`` of
        those probes left a small union. Only the order of the work depends on it."""
        tries, resolved = self._cheap_probes
        return tries < knobs.CHEAP_PROBE_TRIALS or resolved >= knobs.CHEAP_PROBE_SHARE * tries

    def record_cheap_probe(self, resolved: bool) -> None:
        self._cheap_probes[0] += 1
        self._cheap_probes[1] += int(resolved)
