"""``xres heatmap``: the map of one query equals the dense re-weighted correlation (and its
argmax the dense match), the figure shows one overlay per resolution with the ground truth,
and the command runs on a tiny random model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_hpatches import make_tree

from xres.cli import cli
from xres.cli.heatmap import compute_maps
from xres.model import fast
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.mutual import mutual_matching
from xres.model.resize import to_network_input
from xres.model.reweight import (
    bilinear_corners,
    dense_best_matches,
    reweighted_correlation,
)
from xres.plot.heatmap import (
    QueryMap,
    cell_centre_native,
    heatmap_figure,
    peak,
    query_cell,
    query_map,
)

RATIO = 4


def features(seed, c, h, w):
    g = torch.Generator().manual_seed(seed)
    return l2_normalise(torch.randn(1, c, h, w, generator=g))


@pytest.mark.parametrize("budget", [0, 1 << 30])  # tiled statistics / whole tensor
def test_query_map_is_the_dense_reweighted_map(budget):
    coarse_A, coarse_B = features(0, 8, 3, 4), features(1, 8, 4, 5)
    fine_A, fine_B = features(2, 6, 12, 16), features(3, 6, 16, 20)
    corr = mutual_matching(mutual_matching(correlation_4d(coarse_A, coarse_B)))
    stats = fast.coarse_stats(coarse_A, coarse_B, budget)
    queries = torch.tensor([[0, 0], [0, 5], [7, 3], [15, 11], [9, 0]])
    dense = reweighted_correlation(corr, fine_A, fine_B, queries, RATIO)
    best, _ = dense_best_matches(corr, fine_A, fine_B, queries, RATIO)
    for i, q in enumerate(queries):
        weights, corners = bilinear_corners(q[None], RATIO, 3, 4)
        rows = fast.c2_rows(stats, corners[0]).reshape(4, 4, 5)
        m = query_map(rows, weights[0], fine_A, fine_B, q, RATIO)
        assert m.shape == (16, 20)
        np.testing.assert_allclose(m, dense[i].numpy(), rtol=1e-5, atol=1e-7)
        if dense[i].abs().max() > 0:
            assert peak(m)[0] == tuple(best[i].tolist())


def test_cells_and_native_pixels():
    # native 100 x 200 (h, w) resized to 48 x 96: a fine cell is 4 resized px = 8.33 native
    assert query_cell((0, 0), (100, 200), (48, 96), (12, 24), 4) == (0, 0)
    assert query_cell((199.9, 99.9), (100, 200), (48, 96), (12, 24), 4) == (23, 11)
    assert query_cell((25.0, 10.0), (100, 200), (48, 96), (12, 24), 4) == (3, 1)
    assert cell_centre_native((3, 1), (100, 200), (48, 96), 4) == pytest.approx(
        (14 * 200 / 96, 6 * 100 / 48)
    )


def test_figure_contents():
    rng = np.random.default_rng(0)
    image_A = rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)
    image_B = rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)
    maps = [
        QueryMap(r, rng.random((r // 8, r // 6)), (1, 2), (3, 4), (14.0, 18.0), 0.9)
        for r in (48, 96)
    ]
    plotted = heatmap_figure(image_A, image_B, (10, 12), maps, gt_point=(15.0, 20.0))
    axes = plotted.figure.axes
    assert len([ax for ax in axes if ax.get_visible() and ax.images]) == 3
    (query,) = [ln for ln in axes[0].get_lines() if ln.get_gid() == "query"]
    assert (query.get_xdata()[0], query.get_ydata()[0]) == (10, 12)
    for ax, m in zip(axes[1:], maps):
        (overlay,) = [im for im in ax.images if im.get_gid() == f"heatmap:{m.resolution}"]
        np.testing.assert_array_equal(overlay.get_array(), m.map)
        assert overlay.get_extent() == [0, 60, 40, 0]  # the whole native image B
        gids = {ln.get_gid(): ln for ln in ax.get_lines()}
        gt = gids[f"gt:{m.resolution}"]
        assert (gt.get_xdata()[0], gt.get_ydata()[0]) == (15.0, 20.0)
        assert f"{m.resolution} px" in ax.get_title()
        assert "2.2 px from ground truth" in ax.get_title()  # hypot(1, 2)
    assert plotted.table.rows[0][-1] == pytest.approx(np.hypot(1.0, 2.0))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from xres.model.checkpoint import save_xres_checkpoint
    from xres.model.xrcnet import XRCNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    save_xres_checkpoint(path, XRCNet().eval(), half=True)
    return path


def test_maps_of_the_model_equal_the_dense_forward(tiny_checkpoint, tmp_path):
    from xres.data.base import read_homography
    from xres.data.images import read_image
    from xres.model.checkpoint import load_checkpoint

    root = make_tree(tmp_path / "hp", sequences=("v_tiny",))
    image_A, image_B = (read_image(root / "v_tiny" / f"{k}.ppm") for k in (1, 3))
    model = load_checkpoint(tiny_checkpoint).model
    (m,) = compute_maps(model, image_A, image_B, (40.0, 30.0), [96], torch.device("cpu"))
    x_A, x_B = to_network_input(image_A, 96), to_network_input(image_B, 96)
    with torch.no_grad():
        corr, fine_A, fine_B = model(x_A, x_B)
        q = torch.tensor([m.query_cell])
        dense = reweighted_correlation(corr, fine_A, fine_B, q, 4)[0].numpy()
    assert m.query_cell == (10, 6)  # 96 x 72 resized to 96 x 64: (40, 30 * 64 / 72) / 4
    np.testing.assert_allclose(m.map, dense, rtol=1e-4, atol=1e-7)
    assert read_homography(root / "v_tiny" / "H_1_3").shape == (3, 3)

    out = tmp_path / "figs"
    args = [
        "heatmap",
        str(root / "v_tiny" / "1.ppm"),
        str(root / "v_tiny" / "3.ppm"),
        "-c",
        str(tiny_checkpoint),
        "--point",
        "40,30",
        "--resolutions",
        "64,96",
        "-H",
        str(root / "v_tiny" / "H_1_3"),
        "--out",
        str(out),
        "--csv",
        "--format",
        "png,pdf",
    ]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    stem = out / "heatmap_1_3_40_30"
    assert stem.with_suffix(".png").is_file() and stem.with_suffix(".pdf").is_file()
    rows = stem.with_suffix(".csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("resolution,")
    assert rows[2].split(",")[6:8] == ["43", "31.5"]  # ground truth: shifted by (3, 1.5)
    assert rows[2].split(",")[3] == f"{m.peak_native[0]:.6g}"


def test_bad_input(tiny_checkpoint, tmp_path):
    root = make_tree(tmp_path / "hp", sequences=("v_tiny",))
    base = [
        "heatmap",
        str(root / "v_tiny" / "1.ppm"),
        str(root / "v_tiny" / "2.ppm"),
        "-c",
        str(tiny_checkpoint),
        "--out",
        str(tmp_path),
    ]
    result = CliRunner().invoke(cli, [*base, "--point", "200,10"])
    assert result.exit_code == 2 and "outside image A (96x72 px" in result.stderr
    result = CliRunner().invoke(cli, [*base, "--point", "a,b"])
    assert result.exit_code == 2 and "X,Y" in result.stderr
    result = CliRunner().invoke(cli, [*base, "--point", "1,1", "--resolutions", "16"])
    assert result.exit_code == 2 and "too small" in result.stderr
