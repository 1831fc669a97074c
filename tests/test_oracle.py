"""The official implementation's matches (shared/fixtures/official/golden_*.npz) reproduced."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import agreement, assert_matches_agree

from xres.data.images import read_image
from xres.model.checkpoint import load_checkpoint
from xres.model.matcher import match_pair

GOLDENS = [
    "golden_coffee_400.npz",
    "golden_coffee_640.npz",
    "golden_coffee_800.npz",
    "golden_coffee_400_full.npz",
    "golden_astronaut_512.npz",
    "golden_nc_coffee_400.npz",
    "golden_nc_astronaut_512.npz",
    pytest.param("golden_coffee_1200.npz", marks=pytest.mark.slow),
]


def test_agreement_detects_a_different_answer():
    g = np.array([[0.0, 0, 4, 4], [8, 8, 12, 12]])
    assert agreement(g, np.array([1.0, 2.0]), g, np.array([1.0, 2.0])) == 1.0
    assert agreement(g, np.array([1.0, 2.0]), g + [0, 0, 4, 0], np.array([1.0, 2.0])) == 0.0
    assert agreement(g, np.array([1.0, 2.0]), g, np.array([1.0, 2.1])) == 0.5


@pytest.mark.parametrize("name", GOLDENS)
def test_golden_matches(official_dir, name):
    golden = np.load(official_dir / name)
    pair = "coffee" if "coffee" in name else "astronaut"
    ckpt = "xrcnet_nc_random.pth.tar" if "_nc_" in name else "xrcnet_random.pth.tar"
    model = load_checkpoint(official_dir / ckpt).model
    image_A = read_image(official_dir / f"{pair}_1.png")
    image_B = read_image(official_dir / f"{pair}_2.png")
    result = match_pair(
        model,
        image_A,
        image_B,
        int(golden["resolution"]),
        int(golden["top"]),
        str(golden["selection"]),
    )
    assert result.resized_A == tuple(golden["resized_A"])
    assert result.resized_B == tuple(golden["resized_B"])
    # the official code ran on another CPU: float32 convolutions round differently there, so
    # a mutual check at a near-tie may fall the other way (seen on an AMD EPYC: one match
    # more or fewer of 573..1643, scores equal to 6 digits)
    assert_matches_agree(
        result.matches_resized, result.scores, golden["matches_resized"], golden["scores"]
    )
    native = result.to_native()
    assert_matches_agree(
        np.hstack([native.keypoints_A, native.keypoints_B]),
        native.scores,
        np.hstack([golden["keypoints_A"], golden["keypoints_B"]]),
        golden["scores"],
    )
