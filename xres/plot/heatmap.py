"""The final re-weighted correlation of one query point, overlaid on the target image at
each resolution (``xres heatmap``).

Coordinates: ``point`` is (x, y) in native pixels of image A; a map covers image B's fine
grid (one cell = ``stride`` resized pixels, 4 for XRCNet), which spans the whole resized image
and hence the whole native image: it is drawn with extent (0, W, H, 0) of native B. A fine
cell c has its centre at ``(c + 0.5) * stride`` resized pixels, as the matches do.

:func:`query_map` computes a map from arrays (the coarse correlation rows of the query's four
bilinear corner cells and the fine features), the same product as
:func:`xres.model.reweight.reweighted_correlation`; the model is run by the command, never
here. :func:`heatmap_figure` draws maps; ``gid``: ``query``, ``heatmap:<res>``,
``peak:<res>``, ``gt:<res>``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from xres.plot.style import Palette, Plotted, Table, pyplot


@dataclass
class QueryMap:
    """One resolution's map of the query over B's fine grid, and where it peaks."""

    resolution: int
    map: np.ndarray  # (HT, WT) fine grid of B
    query_cell: tuple[int, int]  # x y fine cell of A
    peak_cell: tuple[int, int]  # x y fine cell of B (argmax, lowest flat index on ties)
    peak_native: tuple[float, float]  # its centre in native pixels of B
    peak_value: float


def query_cell(
    point: Sequence[float],
    native_hw: tuple[int, int],
    resized_hw: tuple[int, int],
    fine_hw: tuple[int, int],
    stride: int,
) -> tuple[int, int]:
    """The fine cell (x, y) of A that holds ``point`` (native x, y), clamped to the grid."""
    sx = resized_hw[1] / native_hw[1]
    sy = resized_hw[0] / native_hw[0]
    cx = int(np.floor(point[0] * sx / stride))
    cy = int(np.floor(point[1] * sy / stride))
    return min(max(cx, 0), fine_hw[1] - 1), min(max(cy, 0), fine_hw[0] - 1)


def cell_centre_native(
    cell: Sequence[int], native_hw: tuple[int, int], resized_hw: tuple[int, int], stride: int
) -> tuple[float, float]:
    """Centre of fine cell (x, y) in native pixels."""
    return (
        (cell[0] + 0.5) * stride * native_hw[1] / resized_hw[1],
        (cell[1] + 0.5) * stride * native_hw[0] / resized_hw[0],
    )


def query_map(corner_rows, corner_weights, fine_S, fine_T, query_fine, ratio: int) -> np.ndarray:
    """The re-weighted correlation of one query over the target fine grid.

    Args:
        corner_rows: (4, hT, wT) final coarse correlation of the query's four corner cells
            (:func:`xres.model.reweight.bilinear_corners` order) over the target's cells.
        corner_weights: (4,) their bilinear weights (with the official damping).
        fine_S, fine_T: (1, C, HS, WS), (1, C, HT, WT) L2-normalised fine features.
        query_fine: (2,) long x y fine cell of the source.
        ratio: fine cells per coarse cell.
    Returns:
        (HT, WT) float32 numpy: normalised coarse map (nearest up-sampled) x cosine map.
    """
    import torch

    from xres.model.reweight import fine_correlation, normalise_rows

    rows = torch.as_tensor(corner_rows)
    weights = torch.as_tensor(corner_weights).to(rows.device).float()
    _, ht, wt = rows.shape
    coarse = (rows.reshape(1, 4, ht * wt).float() * weights.view(1, 4, 1)).sum(dim=1)
    coarse = normalise_rows(coarse).view(1, ht, wt)
    up = coarse.repeat_interleave(ratio, dim=1).repeat_interleave(ratio, dim=2)
    hf, wf = fine_T.shape[-2:]
    up = up[:, :hf, :wf]
    q = torch.as_tensor(query_fine).to(fine_S.device).long().view(1, 2)
    fine = fine_correlation(fine_S, fine_T, q).view(1, hf, wf)
    return (up * fine)[0].float().cpu().numpy()


def peak(map_: np.ndarray) -> tuple[tuple[int, int], float]:
    """((x, y) of the maximum, value); ties to the lowest flat index, as ``torch.max``."""
    index = int(np.argmax(map_))
    y, x = divmod(index, map_.shape[1])
    return (x, y), float(map_[y, x])


def heatmap_figure(
    image_A: np.ndarray,
    image_B: np.ndarray,
    point: Sequence[float],
    maps: Sequence[QueryMap],
    gt_point: Sequence[float] | None = None,
    heading: str = "",
    palette: Palette | None = None,
    stem: str = "heatmap",
) -> Plotted:
    """Image A with the query point, then image B with each resolution's map overlaid,
    its peak (x) and the ground truth (o, when given)."""
    plt = pyplot()
    from matplotlib.colors import PowerNorm

    palette = palette or Palette([m.resolution for m in maps])
    n = len(maps) + 1
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    hb, wb = image_B.shape[:2]
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(4.2 * cols, 4.2 * rows * hb / wb + 1.2),
        squeeze=False,
        layout="constrained",
    )
    axes = axes.ravel()
    ha, wa = image_A.shape[:2]
    ax = axes[0]
    ax.imshow(image_A, extent=(0, wa, ha, 0))
    ax.plot(
        [point[0]], [point[1]], marker="+", ms=16, mew=2.5, color="cyan", ls="none", gid="query"
    )
    ax.set_title(f"query ({point[0]:g}, {point[1]:g}) in A", fontsize=9)
    table = Table(
        [
            "resolution",
            "query_cell_x",
            "query_cell_y",
            "peak_x",
            "peak_y",
            "peak_value",
            "gt_x",
            "gt_y",
            "error_px",
        ]
    )
    for ax, m in zip(axes[1:], maps):
        ax.imshow(image_B, extent=(0, wb, hb, 0))
        vmax = max(float(np.max(m.map)), 1e-12)
        ax.imshow(
            m.map,
            cmap="inferno",
            alpha=0.6,
            extent=(0, wb, hb, 0),
            interpolation="nearest",
            norm=PowerNorm(0.5, vmin=0.0, vmax=vmax, clip=True),
            gid=f"heatmap:{m.resolution}",
        )
        ax.plot(
            [m.peak_native[0]],
            [m.peak_native[1]],
            marker="x",
            ms=12,
            mew=2.5,
            color="cyan",
            ls="none",
            gid=f"peak:{m.resolution}",
        )
        text = f"{m.resolution} px (grid {m.map.shape[1]}x{m.map.shape[0]})"
        error = None
        if gt_point is not None:
            ax.plot(
                [gt_point[0]],
                [gt_point[1]],
                marker="o",
                ms=13,
                mfc="none",
                mew=2,
                color="lime",
                ls="none",
                gid=f"gt:{m.resolution}",
            )
            error = float(np.hypot(m.peak_native[0] - gt_point[0], m.peak_native[1] - gt_point[1]))
            text += f"\npeak {error:.1f} px from ground truth"
        ax.set_title(text, fontsize=9, color=palette.resolution(m.resolution))
        table.add(
            m.resolution,
            m.query_cell[0],
            m.query_cell[1],
            m.peak_native[0],
            m.peak_native[1],
            m.peak_value,
            None if gt_point is None else float(gt_point[0]),
            None if gt_point is None else float(gt_point[1]),
            error,
        )
    for ax in axes:
        ax.set_axis_off()
    fig.suptitle(
        (heading + "\n" if heading else "") + "final re-weighted correlation of the "
        "query over B (x peak" + (", o ground truth)" if gt_point is not None else ")"),
        fontsize=10,
    )
    return Plotted(fig, table, stem)
