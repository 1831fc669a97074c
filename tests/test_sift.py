"""SIFT + mutual NN: native-pixel keypoints, top-N, ordering; the method registry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from xres.errors import XresError
from xres.eval.metrics import correct_counts
from xres.methods.registry import build_method
from xres.methods.sift import SiftMethod
from xres.model.resize import resized_shape


@pytest.fixture(scope="module")
def pair():
    from skimage.data import astronaut

    A = cv2.resize(astronaut(), (256, 256), interpolation=cv2.INTER_AREA)
    H = np.array([[0.9, 0.1, 12], [-0.08, 0.95, 20], [0, 0, 1.0]])
    B = cv2.warpPerspective(A, H, (256, 256))
    return A, B, H


def test_resized_shape_floors_to_16():
    assert resized_shape(480, 640, 640) == (480, 640)
    assert resized_shape(300, 451, 320) == (208, 320)  # 212.9 -> 208
    assert resized_shape(100, 100, 330) == (320, 320)
    with pytest.raises(XresError, match="too small"):
        resized_shape(10, 1000, 100)


@pytest.mark.parametrize("resolution", [128, 256, 512])
def test_matches_are_in_native_pixels(pair, resolution):
    A, B, H = pair
    m = SiftMethod().match(A, B, resolution, top=50)
    assert 10 <= len(m) <= 50
    assert m.keypoints_A.shape == m.keypoints_B.shape == (len(m), 2)
    assert np.all(np.diff(m.scores) <= 0)  # best first
    assert m.keypoints_A.max() < 256 and m.keypoints_A.min() > -1
    correct = correct_counts(m.keypoints_A, m.keypoints_B, H)
    assert correct[2] / len(m) > 0.8  # MMA@3 in native pixels


def test_blank_image_gives_no_matches():
    blank = np.zeros((64, 64, 3), np.uint8)
    assert len(SiftMethod().match(blank, blank, 64, 10)) == 0


def test_registry():
    assert build_method("sift").describe()["method"] == "sift"
    with pytest.raises(XresError, match="unknown method 'nope'; expected one of xrcnet, sift"):
        build_method("nope")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        build_method("xrcnet", checkpoint="/nonexistent.pt")
