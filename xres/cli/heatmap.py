"""``xres heatmap A B --point x,y --resolutions ...``: the final re-weighted correlation of one
query point of A over B at each resolution, overlaid on B (the ground truth marked when
``--homography`` maps A to B). The one figure that runs the model; the maps are computed
here and drawn by :mod:`xres.plot.heatmap`, which takes arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import click

from xres.cli._errors import one_line_errors

if TYPE_CHECKING:  # heavy imports stay inside the command, so --help is instant
    import numpy as np
    import torch

    from xres.model.xrcnet import XRCNet
    from xres.plot.heatmap import QueryMap


@click.command("heatmap")
@click.argument("image_a", type=click.Path(path_type=Path))
@click.argument("image_b", type=click.Path(path_type=Path))
@click.option(
    "--point",
    "-p",
    required=True,
    metavar="X,Y",
    help="Query point in native pixels of IMAGE_A, e.g. 120,80.",
)
@click.option(
    "--resolutions",
    default="640",
    show_default=True,
    help="Comma-separated resolutions (longer side, px; multiples of 16).",
)
@click.option(
    "--checkpoint",
    "-c",
    type=click.Path(path_type=Path),
    default=None,
    help="Official .pth/.pth.tar or xres checkpoint [default: the shipped demo model].",
)
@click.option(
    "--config",
    type=click.Path(path_type=Path),
    default=None,
    help="Official-layout JSON config overriding the one the checkpoint names.",
)
@click.option(
    "--homography",
    "-H",
    type=click.Path(path_type=Path),
    default=None,
    help="3x3 text file mapping IMAGE_A pixels to IMAGE_B (HPatches H_1_k): marks "
    "the ground truth.",
)
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N or auto.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=Path("heatmaps"),
    show_default=True,
    help="Folder for the figure.",
)
@click.option(
    "--format",
    "formats",
    default="png",
    show_default=True,
    help="Comma-separated file formats: png, pdf, svg.",
)
@click.option(
    "--csv",
    "write_csv",
    is_flag=True,
    help="Also write the peak of each map (and its error) as CSV.",
)
@one_line_errors
def command(
    image_a: Path,
    image_b: Path,
    point: str,
    resolutions: str,
    checkpoint: Path | None,
    config: Path | None,
    homography: Path | None,
    device: str,
    out_dir: Path,
    formats: str,
    write_csv: bool,
) -> None:
    """Heatmap of the re-weighted correlation of POINT of IMAGE_A over IMAGE_B."""
    from xres.cli.plot import _note as note
    from xres.console import out
    from xres.data.base import read_homography
    from xres.data.images import read_image
    from xres.devices import parse_device
    from xres.errors import XresError
    from xres.eval.metrics import project
    from xres.eval.sweep import parse_resolutions
    from xres.model.checkpoint import load_checkpoint
    from xres.model.resize import resized_shape
    from xres.plot.heatmap import heatmap_figure
    from xres.plot.style import parse_formats, save

    fmts = parse_formats(formats)
    dev = parse_device(device)
    res_list, notes = parse_resolutions(resolutions=resolutions, device=str(dev))
    for message in notes:
        note(f"note: {message}")
    img_a, img_b = read_image(image_a), read_image(image_b)
    xy = _parse_point(point, img_a.shape[:2])
    for res in res_list:  # a too-small resolution fails here, before the model loads
        for img in (img_a, img_b):
            resized_shape(img.shape[0], img.shape[1], res)
    gt = None
    if homography is not None:
        gt = tuple(float(v) for v in project([xy], read_homography(homography))[0])
    if checkpoint is None:
        from xres.methods.registry import default_checkpoint

        checkpoint = default_checkpoint()
    loaded = load_checkpoint(checkpoint, config)
    model = loaded.model.to(dev)
    maps = compute_maps(model, img_a, img_b, xy, res_list, dev, note=lambda m: note(f"note: {m}"))
    if not maps:
        raise XresError(
            f"no resolution could be computed: out of memory at each of {res_list}; "
            "try smaller --resolutions"
        )
    heading = (
        f"{Path(image_a).name} -> {Path(image_b).name} | {Path(checkpoint).name} | "
        f"query ({xy[0]:g}, {xy[1]:g})"
    )
    stem = f"heatmap_{Path(image_a).stem}_{Path(image_b).stem}_{xy[0]:g}_{xy[1]:g}"
    plotted = heatmap_figure(img_a, img_b, xy, maps, gt, heading, stem=stem)
    for path in save(plotted, out_dir, fmts, write_csv):
        out.print(str(path), markup=False, highlight=False, soft_wrap=True)


def _parse_point(spec: str, shape: tuple[int, int]) -> tuple[float, float]:
    from xres.errors import XresError

    try:
        x, y = (float(v) for v in spec.replace(" ", "").split(","))
    except ValueError:
        raise XresError(
            f"--point must be X,Y in pixels of image A, like 120,80; got {spec!r}"
        ) from None
    h, w = shape
    if not (0 <= x < w and 0 <= y < h):
        raise XresError(
            f"--point {x:g},{y:g} is outside image A ({w}x{h} px: x in [0, {w}), y in [0, {h}))"
        )
    return x, y


def compute_maps(
    model: XRCNet,
    image_A: np.ndarray,
    image_B: np.ndarray,
    point: tuple[float, float],
    resolutions: Sequence[int],
    device: torch.device,
    note: Callable[[str], None] = print,
) -> list[QueryMap]:
    """One :class:`xres.plot.heatmap.QueryMap` per resolution (an out-of-memory resolution
    is skipped with a note). The first stages are the matcher's own (features, then the fast
    search's coarse statistics, :mod:`xres.model.searches`), so a map's argmax is the match
    of the query and no whole 4D tensor is held unless it fits the memory budget."""
    import torch

    from xres.devices import exact_precision, half_correlation
    from xres.eval.sweep import is_oom
    from xres.model import fast
    from xres.model.features import pair_features
    from xres.model.matcher import single_device, to_stages
    from xres.model.reweight import bilinear_corners
    from xres.model.searches import FastSearch
    from xres.plot.heatmap import (
        QueryMap,
        cell_centre_native,
        peak,
        query_cell,
        query_map,
    )

    cfg = model.config
    placement = single_device(device)
    half = half_correlation([device])  # fp16 correlation on CUDA, as the matcher
    maps = []
    for res in resolutions:
        try:
            with torch.no_grad(), exact_precision():
                # 1. features (raw fine maps: the map below reads them as they are)
                features = pair_features(model, image_A, image_B, res, device)
                features = to_stages(features, placement, half)
                # 2. coarse: the fast search's statistics of the filtered correlation
                search = FastSearch(model, placement)
                search.coarse(features)
                stats = search.stats
                ha, wa, hb, wb = stats.shape
                cell = query_cell(
                    point,
                    image_A.shape[:2],
                    features.resized_A,
                    features.fine_shape_A,
                    cfg.fine_stride,
                )
                q = torch.tensor([cell], device=device)
                weights, corners = bilinear_corners(q, cfg.fine_coarse_ratio, ha, wa)
                rows = fast.c2_rows(stats, corners[0], True).reshape(4, hb, wb)
                m = query_map(
                    rows, weights[0], features.fine_A, features.fine_B, q[0], cfg.fine_coarse_ratio
                )
        except Exception as exc:  # only out of memory is handled; the rest is re-raised
            if not is_oom(exc):
                raise
            note(f"{res} px: out of memory, left out ({' '.join(str(exc).split())[:120]})")
            continue
        top, value = peak(m)
        maps.append(
            QueryMap(
                res,
                m,
                cell,
                top,
                cell_centre_native(top, image_B.shape[:2], features.resized_B, cfg.fine_stride),
                value,
            )
        )
    return maps
