"""``xres train``: target construction, the loss, determinism, resume, data, backbone weights."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from xres.train import data as tdata
from xres.train.loss import bilinear_target, query_cells, target_distribution

TINY = {
    "image_size": 64,
    "batch_size": 2,
    "iterations": 2,
    "epochs": 1,
    "val_pairs": 2,
    "num_key": 16,
    "optimizer": "adam",
    "lr": 1e-3,
    "train_backbone": True,
    "seed": 3,
}


# -- target ------------------------------------------------------------------------------
def test_target_at_a_cell_centre_is_the_gaussian_kernel():
    # pixel (22, 14) is the centre of fine cell (5, 3): u = p / 4 - 0.5
    t = target_distribution(torch.tensor([[22.0, 14.0]]), 8, 10)[0]
    expected = torch.zeros(8, 10)
    expected[2:5, 4:7] = torch.tensor([[1, 2, 1], [2, 4, 2], [1, 2, 1]]) / 16
    assert torch.allclose(t, expected)
    assert t.sum().item() == pytest.approx(1.0)


def test_target_between_cells_is_bilinear_then_blurred():
    # u = (24 / 4 - 0.5, 15 / 4 - 0.5) = (5.5, 3.25): cells x 5, 6 and y 3, 4
    b = bilinear_target(torch.tensor([[24.0, 15.0]]), 8, 10)[0]
    expected = torch.zeros(8, 10)
    expected[3, 5] = expected[3, 6] = 0.5 * 0.75
    expected[4, 5] = expected[4, 6] = 0.5 * 0.25
    assert torch.allclose(b, expected)
    t = target_distribution(torch.tensor([[24.0, 15.0]]), 8, 10)[0]
    assert t.sum().item() == pytest.approx(1.0)
    assert t[3, 5].item() == pytest.approx((4 * 0.375 + 2 * 0.375 + 2 * 0.125 + 1 * 0.125) / 16)
    assert (t[:1] == 0).all() and (t[:, :3] == 0).all()


def test_target_at_the_border_keeps_its_mass_before_the_blur():
    b = bilinear_target(torch.tensor([[0.0, 0.0], [39.9, 31.9]]), 8, 10)
    assert b[0, 0, 0].item() == pytest.approx(1.0)
    assert b[1, 7, 9].item() == pytest.approx(1.0)
    assert torch.allclose(b.sum(dim=(1, 2)), torch.ones(2))


def test_query_cells_contain_the_pixel():
    cells = query_cells(torch.tensor([[0.0, 3.9], [22.0, 14.0], [100.0, -1.0]]), 8, 10)
    assert cells.tolist() == [[0, 0], [5, 3], [9, 0]]


# -- synthetic pairs ---------------------------------------------------------------------
def test_synthetic_pairs_are_exact_and_disjoint_from_the_eval_images():
    from xres.data.synthetic import EVAL_IMAGES

    train_photos, val_photos = tdata.photo_split()
    assert not set(train_photos) & set(EVAL_IMAGES)
    assert not set(val_photos) & set(EVAL_IMAGES)
    assert not set(train_photos) & set(val_photos)
    source = tdata.SyntheticPairs(train_photos[:1], 64, num_key=16)
    p = source.sample(np.random.default_rng(0))
    assert p.image_A.shape == p.image_B.shape == (64, 64, 3)
    assert len(p.queries_A) == len(p.targets_B) == 16
    assert np.allclose((p.queries_A - 2) % 4, 0)  # fine-cell centres
    assert ((p.targets_B >= 0) & (p.targets_B < 64)).all()
    again = source.sample(np.random.default_rng(0))
    assert np.array_equal(p.image_B, again.image_B)
    assert np.array_equal(p.targets_A, again.targets_A)


@pytest.mark.parametrize(
    "H, query, target",
    [
        (np.eye(3), (2.0, 6.0), (2.0, 6.0)),
        # x' = 2x in OpenCV's convention (centres at integers): 2 -> 1.5 -> 3 -> 3.5
        (np.diag([2.0, 2.0, 1.0]), (2.0, 6.0), (3.5, 11.5)),
        # a shift by one pixel is one pixel in either convention
        (np.array([[1.0, 0, 1], [0, 1, -1], [0, 0, 1]]), (2.0, 6.0), (3.0, 5.0)),
    ],
    ids=["identity", "scale-2", "shift"],
)
def test_correspondences_map_pixel_centres(H, query, target):
    src, dst = tdata.exact_correspondences(H, 32, 10**6, np.random.default_rng(0))
    i = np.flatnonzero((src == query).all(axis=1))
    assert len(i) == 1 and np.allclose(dst[i[0]], target)
    assert ((dst >= 0) & (dst < 32)).all()


def test_view_pairs_show_the_same_content_at_correspondences():
    # on a smooth image, the colour at a query in A is the colour at its target in B
    source = tdata.SyntheticPairs(("jacksboro_dem",), 128, num_key=64)
    rng = np.random.default_rng(4)
    views = 0
    for _ in range(6):
        p = source.sample(rng)
        a = p.image_A.astype(np.float64).mean(axis=2)
        b = cv2.GaussianBlur(p.image_B.astype(np.float64).mean(axis=2), (0, 0), 1.0)
        a = cv2.GaussianBlur(a, (0, 0), 1.0)
        sample_a = a[p.queries_A[:, 1].astype(int), p.queries_A[:, 0].astype(int)]
        t = np.clip(np.round(p.targets_B - 0.5).astype(int), 0, 127)
        sample_b = b[t[:, 1], t[:, 0]]
        if np.abs(p.targets_B - p.queries_A).max() > 1:  # a view, not an illumination pair
            views += 1
            assert np.corrcoef(sample_a, sample_b)[0, 1] > 0.8
    assert views >= 2


@pytest.mark.parametrize("name", ["astronaut", "coffee", "chelsea", "rocket", "lena"])
def test_training_photographs_never_include_the_evaluation_ones(name):
    from xres.errors import XresError
    from xres.train import photos

    assert name not in photos.available()
    with pytest.raises(XresError, match="unknown training photograph"):
        photos.load(name)


def test_training_photographs_load_as_rgb_and_dead_leaves_are_fixed():
    from xres.train import photos

    for name in photos.EXTRA_SKIMAGE + photos.MATPLOTLIB + photos.DEAD_LEAVES[:1]:
        image = photos.load(name)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        assert image.std() > 10, name  # not blank
    assert np.array_equal(photos.load("dead_leaves_0"), photos.load("dead_leaves_0"))
    assert not np.array_equal(photos.load("dead_leaves_0"), photos.load("dead_leaves_1"))


def test_hill_shade_of_planes():
    from xres.train.photos import hill_shade

    xs = np.mgrid[0:8, 0:8][1].astype(np.float64)
    # light from azimuth 315 deg at 45 deg: (0.5, -0.5, sin 45); the slope is scaled to 4
    expected = {
        "flat": (np.zeros((8, 8)), np.sin(np.pi / 4)),
        "facing": (-xs, (4 * 0.5 + np.sin(np.pi / 4)) / np.sqrt(17)),
        "away": (xs, 0.0),  # (-2 + sin 45) / sqrt(17) < 0: in shadow
    }
    for name, (elevation, light) in expected.items():
        shade = hill_shade(elevation)
        assert shade.shape == (8, 8, 3)
        assert (shade == np.floor(255 * light + 0.5)).all(), name
