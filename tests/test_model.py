"""The model's pure functions on tiny inputs with exact answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xres.config import ModelConfig
from xres.errors import XresError
from xres.model import extract, reweight
from xres.model.backbone import FeatureExtraction, _merge, conv_in_bands
from xres.model.correlation import correlation_4d, l2_normalise
from xres.model.mutual import Conv4d, NeighConsensus, mutual_matching, swap_ab
from xres.model.resize import min_resolution, resized_shape, round_resolution, to_network_input
from xres.model.xrcnet import XRCNet


def tol(dtype):
    return {torch.float32: 1e-5, torch.float64: 1e-12}[dtype]


def test_l2_normalise_unit_norm(device, dtype):
    f = torch.randn(2, 8, 3, 5, device=device, dtype=dtype)
    n = l2_normalise(f).norm(dim=1)
    assert torch.allclose(n, torch.ones_like(n), atol=1e-5)


def test_correlation_is_every_dot_product(device, dtype):
    a = torch.randn(1, 4, 2, 3, device=device, dtype=dtype)
    b = torch.randn(1, 4, 3, 2, device=device, dtype=dtype)
    c = correlation_4d(a, b)
    assert c.shape == (1, 1, 2, 3, 3, 2)
    assert torch.allclose(
        c[0, 0, 1, 2, 0, 1], (a[0, :, 1, 2] * b[0, :, 0, 1]).sum(), atol=tol(dtype)
    )


def test_mutual_matching_exact_values(device, dtype):
    # hA*wA = 2 cells, hB*wB = 2 cells: corr = [[4, 1], [2, 8]]
    corr = torch.tensor([[4.0, 1.0], [2.0, 8.0]], device=device, dtype=dtype).view(1, 1, 1, 2, 1, 2)
    out = mutual_matching(corr).view(2, 2)
    eps = 1e-5
    max_over_A = torch.tensor([4.0, 8.0], dtype=dtype)  # per B cell
    max_over_B = torch.tensor([4.0, 8.0], dtype=dtype)  # per A cell
    c = torch.tensor([[4.0, 1.0], [2.0, 8.0]], dtype=dtype)
    expected = c * (c / (max_over_B[:, None] + eps)) * (c / (max_over_A[None, :] + eps))
    assert torch.allclose(out.cpu(), expected, rtol=tol(dtype))
    # a mutual best pair keeps (almost) its value; the others shrink
    assert out[0, 0] == pytest.approx(4.0, rel=1e-4) and out[0, 1] < 1.0 / 8


def test_conv4d_matches_a_naive_loop(dtype):
    torch.manual_seed(0)
    conv = Conv4d(2, 3, 3).to(dtype)
    x = torch.randn(1, 2, 3, 4, 3, 4, dtype=dtype)
    y = conv(x)
    k = 3
    w = conv.weight.permute(1, 2, 0, 3, 4, 5)  # -> (out, in, k, k, k, k)
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1, 1, 1, 1, 1))
    naive = torch.zeros_like(y)
    for i in range(3):
        for j in range(4):
            for m in range(3):
                for n in range(4):
                    patch = xp[0, :, i : i + k, j : j + k, m : m + k, n : n + k]
                    naive[0, :, i, j, m, n] = (w * patch).flatten(1).sum(1) + conv.bias
    assert torch.allclose(y, naive, atol=100 * tol(dtype))


def test_consensus_is_symmetric_in_A_and_B():
    torch.manual_seed(0)
    nc = NeighConsensus((3, 3), (4, 1))
    x = torch.rand(1, 1, 3, 4, 4, 3)
    assert torch.allclose(nc(swap_ab(x)), swap_ab(nc(x)), atol=1e-6)


@pytest.mark.parametrize(
    "backbone,channels", [("resnet18fpn_3_256_4", 256), ("resnet101fpn_3_1024_4", 1024)]
)
def test_backbone_strides(backbone, channels):
    fe = FeatureExtraction(backbone).eval()
    with torch.no_grad():
        fine, coarse = fe(torch.randn(1, 3, 64, 96))
    assert fine.shape == (1, channels, 16, 24)
    assert coarse.shape[-2:] == (4, 6)


@pytest.mark.parametrize("kernel,shape", [(3, (1, 8, 37, 23)), (1, (1, 8, 16, 20))])
def test_convolution_in_bands_gives_the_same_numbers(kernel, shape, dtype):
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(8, 16, kernel, padding=kernel // 2).to(dtype)
    x = torch.randn(shape, dtype=dtype)
    with torch.no_grad():
        whole = conv(x)
        for band_bytes in (1, 16 * 23 * 8 * 5, 1 << 30):  # 1 row, a few rows, one band
            bands = conv_in_bands(conv, x, band_bytes)
            if dtype == torch.float32:
                assert torch.equal(bands, whole)
            else:  # float64: oneDNN on an AMD EPYC sums a band of rows in another order
                torch.testing.assert_close(bands, whole, rtol=1e-13, atol=1e-14)


def test_merge_in_place_by_channels_gives_the_same_numbers(monkeypatch):
    import xres.model.backbone as backbone

    torch.manual_seed(0)
    for size, small in (((30, 22), (15, 11)), ((75, 90), (38, 45))):
        lateral, upper = torch.randn(1, 200, *size), torch.randn(1, 200, *small)
        expected = lateral + torch.nn.functional.interpolate(
            upper, size=size, mode="bilinear", align_corners=True
        )
        monkeypatch.setattr(backbone, "BAND_BYTES", size[0] * size[1] * 4 * 70)  # 64 at a time
        with torch.no_grad():
            assert torch.equal(_merge(lateral.clone(), upper), expected)


def test_unknown_backbone_is_an_error_listing_the_known():
    with pytest.raises(XresError, match="resnet18fpn_3_256_4"):
        FeatureExtraction("vgg16")


@pytest.mark.parametrize(
    "h,w,r,expected",
    [
        (400, 600, 400, (256, 400)),
        (400, 600, 640, (416, 640)),
        (512, 512, 512, (512, 512)),
        (1200, 1600, 1000, (736, 992)),
    ],
)
def test_resized_shape(h, w, r, expected):
    assert resized_shape(h, w, r) == expected


def test_too_small_resolution():
    assert min_resolution(400, 600) == 24
    resized_shape(400, 600, 24)
    with pytest.raises(XresError, match="too small"):
        resized_shape(400, 600, 23)
    assert round_resolution(1610) == 1600


def test_network_input_is_normalised_then_resized():
    img = np.full((32, 48, 3), 255, np.uint8)
    x = to_network_input(img, 48)
    assert x.shape == (1, 3, 32, 48)
    assert torch.allclose(x[0, 0], torch.full((32, 48), (1 - 0.485) / 0.229))


def test_bilinear_corners_weights_and_damping():
    # fine (6, 5) -> coarse (1.5, 1.25) in a 4x4 coarse grid
    w, cells = reweight.bilinear_corners(torch.tensor([[6, 5]]), 4, 4, 4)
    assert cells.tolist() == [[1 * 4 + 1, 1 * 4 + 2, 2 * 4 + 1, 2 * 4 + 2]]
    assert torch.allclose(w, torch.tensor([[0.5 * 0.75, 0.5 * 0.75, 0.5 * 0.25, 0.5 * 0.25]]))
    # x == 0 halves the weights, (0, 0) removes them (the official interpolator's masking)
    w0, _ = reweight.bilinear_corners(torch.tensor([[0, 4], [0, 0]]), 4, 4, 4)
    assert w0[0].sum() == pytest.approx(0.5) and w0[1].sum() == 0
    # beyond the last coarse cell the upper corner is clamped
    w1, c1 = reweight.bilinear_corners(torch.tensor([[15, 15]]), 4, 4, 4)
    assert c1.max() == 15 and w1.sum() == pytest.approx(1.0)


def test_dense_matches_find_an_identical_image():
    # one-hot features: every fine cell is only like itself, every coarse cell too
    feats = torch.eye(64).view(1, 64, 8, 8)
    coarse = torch.eye(4).view(1, 4, 2, 2)
    corr = mutual_matching(correlation_4d(coarse, coarse))
    queries = extract.select_queries(corr, (8, 8), 4, "full")
    assert queries.shape == (64, 2)

    def best(q, source_is_A):
        return reweight.dense_best_matches(corr, feats, feats, q, 4, source_is_A)

    matches, scores = extract.mutual_matches(best, queries, 100, 4)
    assert len(matches) == 64
    assert torch.equal(matches[:, :2], matches[:, 2:])
    assert torch.all(scores[:-1] >= scores[1:])
    # (0, 0) is masked by the interpolator: score 0, last; centre-aligned pixel (2, 2)
    assert scores[-1] == 0 and matches[-1].tolist() == [2.0, 2.0, 2.0, 2.0]
    top3 = extract.mutual_matches(best, queries, 3, 4)[1]
    assert torch.equal(top3, scores[:3])


def test_partial_selection_takes_top_half_coarse_cells_in_official_order():
    corr = torch.zeros(1, 1, 2, 2, 2, 2)
    corr.view(4, 4)[:, 0] = torch.tensor([0.1, 0.9, 0.5, 0.2])  # max per A cell
    q = extract.select_queries(corr, (8, 8), 4, "partial")
    assert q.shape == (2 * 16, 2)
    # first the (0, 0) offsets of cells 1 then 2, then offset (1, 0) ...
    assert q[:4].tolist() == [[4, 0], [0, 4], [5, 0], [1, 4]]


def test_forward_shapes_half_and_nc():
    model = XRCNet(ModelConfig(nc_learned=True, nc_channels=(2, 1))).eval()
    with torch.no_grad():
        corr, fa, fb = model(torch.randn(1, 3, 64, 64), torch.randn(1, 3, 48, 64))
    assert (
        corr.shape == (1, 1, 4, 4, 3, 4) and fa.shape[-2:] == (16, 16) and fb.shape[-2:] == (12, 16)
    )
