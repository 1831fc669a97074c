"""Synthetic HPatches-layout sets: determinism, correct homographies, valid pixels, cache."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from xres.data import synthetic
from xres.data.base import read_homography
from xres.data.images import read_image
from xres.data.synthetic import (
    EVAL_IMAGES,
    TRAIN_IMAGES,
    SyntheticSet,
    make_synthetic,
    open_synthetic,
)
from xres.errors import XresError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_synthetic(tmp_path_factory.mktemp("syn") / "a", sequences=2, seed=3, size=160)


def test_layout_and_determinism(tiny, tmp_path):
    ds = SyntheticSet(tiny)
    assert ds.sequences == ["i_astronaut", "v_coffee"]
    assert len(ds.pairs()) == 10 and ds.name == "synthetic"
    again = make_synthetic(tmp_path / "b", sequences=2, seed=3, size=160)
    other = make_synthetic(tmp_path / "c", sequences=2, seed=4, size=160)
    for rel in ("v_coffee/4.ppm", "v_coffee/H_1_4", "i_astronaut/6.ppm"):
        assert (tiny / rel).read_bytes() == (again / rel).read_bytes()
        assert (tiny / rel).read_bytes() != (other / rel).read_bytes()
    assert SyntheticSet(again).fingerprint() == ds.fingerprint()
    assert SyntheticSet(other).fingerprint() != ds.fingerprint()
    assert max(read_image(tiny / "v_coffee" / "1.ppm").shape[:2]) == 160


def test_viewpoint_homographies_map_image_1_onto_image_k(tiny):
    im1 = read_image(tiny / "v_coffee" / "1.ppm").astype(np.float32)
    h, w = im1.shape[:2]
    for k in range(2, 7):
        H = read_homography(tiny / "v_coffee" / f"H_1_{k}")
        assert not np.allclose(H, np.eye(3), atol=0.05)
        imk = read_image(tiny / "v_coffee" / f"{k}.ppm").astype(np.float32)
        warped = cv2.warpPerspective(im1, H, (w, h))
        mask = cv2.warpPerspective(np.ones((h, w), np.float32), H, (w, h)) > 0.999
        mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        assert mask.mean() > 0.2
        assert np.abs(warped - imk)[mask].mean() < 6.0  # same content, up to resampling


def test_illumination_identity_and_change(tiny):
    ims = [read_image(tiny / "i_astronaut" / f"{k}.ppm").astype(np.float32) for k in range(1, 7)]
    for k in range(2, 7):
        np.testing.assert_array_equal(read_homography(tiny / "i_astronaut" / f"H_1_{k}"), np.eye(3))
        assert np.abs(ims[k - 1] - ims[0]).mean() > 3  # photometry changed
    assert min(im.mean() for im in ims[1:]) < 0.5 * ims[0].mean()  # a night-like image


def test_views_sample_inside_the_photograph():
    for seed in range(30):
        rng = np.random.default_rng(seed)
        quad = synthetic.view_quad(rng, 400, 300, (120, 90), strength=1.0)
        assert quad[:, 0].min() >= 0 and quad[:, 0].max() <= 399
        assert quad[:, 1].min() >= 0 and quad[:, 1].max() <= 299
        assert synthetic.convex_same_orientation(quad)


def test_photo_lists_are_disjoint_and_load():
    assert not set(EVAL_IMAGES) & set(TRAIN_IMAGES)
    for name in EVAL_IMAGES + ("camera", "motorcycle_right"):
        image = synthetic.load_photo(name)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    with pytest.raises(XresError, match="unknown photograph"):
        synthetic.load_photo("lily")


def test_cache_and_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("XRES_CACHE", str(tmp_path / "cache"))
    ds = open_synthetic(sequences=1, seed=0, size=96)
    assert ds.root.parent == tmp_path / "cache" and ds.sequences == ["i_astronaut"]
    stamp = (ds.root / "i_astronaut" / "2.ppm").stat().st_mtime_ns
    assert open_synthetic(sequences=1, seed=0, size=96).root == ds.root  # reused
    assert (ds.root / "i_astronaut" / "2.ppm").stat().st_mtime_ns == stamp
    with pytest.raises(XresError, match="not empty"):
        make_synthetic(ds.root, sequences=1)
    with pytest.raises(XresError, match="not a synthetic set"):
        (tmp_path / "plain").mkdir()
        (tmp_path / "plain" / "x").write_text("")
        SyntheticSet(tmp_path / "plain")
