"""DensePV's steps (xres.eval.densepv), dense SIFT (xres.eval.dsift) and the scan files, on
small inputs with exact answers."""

from __future__ import annotations

import numpy as np
import pytest

from xres.data import inloc
from xres.errors import XresError
from xres.eval import densepv as D
from xres.eval import dsift

needs_vlfeat = pytest.mark.skipif(
    dsift.vlfeat_version() is None, reason="libvlfeat1 (VLFeat 0.9.21) not installed"
)


# -- the query at 1/8 ----------------------------------------------------------------------
def test_imresize_size_constant_and_linear_interior():
    assert D.imresize(np.zeros((3024, 4032), np.uint8)).shape == (378, 504)
    assert D.imresize(np.zeros((121, 161, 3), np.uint8)).shape == (16, 21, 3)  # ceil
    assert (D.imresize(np.full((30, 40, 3), 77, np.uint8)) == 77).all()
    ys, xs = np.mgrid[0:64, 0:80].astype(float)
    out = D.imresize(np.stack([xs + 1, ys + 1], -1))  # 1-based ramps
    # the cubic kernel is exact on a ramp away from the (mirrored) borders: output pixel u
    # (1-based) sits at u / s + (1 - 1 / s) / 2 = 8 u - 3.5 of the input
    u = np.arange(1, 11)
    np.testing.assert_allclose(out[3, 2:8, 0], (8 * u - 3.5)[2:8], atol=1e-9)
    np.testing.assert_allclose(out[2:6, 4, 1], (8 * u[:8] - 3.5)[2:6], atol=1e-9)


@pytest.mark.parametrize(
    "rgb, grey",
    [
        ([255, 255, 255], 255),
        ([255, 0, 0], 76),
        ([0, 255, 0], 150),
        ([0, 0, 255], 29),
        ([10, 20, 30], 18),  # 2.989 + 11.741 + 3.421 = 18.15
    ],
)
def test_rgb2gray_like_matlab(rgb, grey):
    assert D.rgb2gray(np.array([[rgb]], np.uint8)).item() == grey
    assert D.rgb2gray(np.array([rgb], float)).item() == pytest.approx(
        float(np.dot(rgb, D.RGB2GRAY))
    )


def test_small_query_camera():
    grey, K = D.small_query(np.zeros((3024, 4032, 3), np.uint8))
    assert grey.shape == (378, 504)
    np.testing.assert_allclose(K, [[392, 0, 252], [0, 392, 189], [0, 0, 1]])


# -- rendering ---------------------------------------------------------------------------
def test_render_z_buffer_and_bounds():
    K = np.array([[1.0, 0, 2.0], [0, 1.0, 1.5], [0, 0, 1]])  # 4 x 3 image
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    pts = np.array(
        [
            [0.0, 0.0, 1.0],  # u, v = 2, 1.5 -> pixel (1, 2)
            [0.0, 0.0, 2.0],  # same pixel, farther: hidden
            [0.2, 0.2, 0.5],  # u, v = 2.4, 1.9 -> pixel (1, 2) nearer still: wins
            [-2.0, -1.5, 1.0],  # u, v = 0, 0 -> pixel (0, 0): 0 is inside
            [2.0, 0.0, 1.0],  # u = 4: outside (u < W)
            [0.0, 0.0, -1.0],  # behind the camera
            [1.99, 1.49, 1.0],  # u, v = 3.99, 2.99 -> pixel (2, 3)
            [np.nan, 0, 1],  # no point
        ]
    )
    vals = np.array([10.0, 20, 30, 40, 50, 60, 70, 80])
    image, valid = D.render_points(pts, vals, P, K, 4, 3)
    assert valid.tolist() == [
        [True, False, False, False],
        [False, False, True, False],
        [False, False, False, True],
    ]
    assert image[1, 2] == 30 and image[0, 0] == 40 and image[2, 3] == 70
    assert np.isnan(image[~valid]).all()
    # the pose moves the points first: x + 1 takes (0, 0, 1) to u = 3 -> pixel (1, 3)
    P2 = np.hstack([np.eye(3), [[1.0], [0], [0]]])  # x + 1: u + 1/z
    image2, valid2 = D.render_points(pts[:1], vals[:1], P2, K, 4, 3)
    assert np.flatnonzero(valid2.ravel()).tolist() == [1 * 4 + 3]


def test_normalise_over_the_mask():
    img = np.array([[1.0, 2, 3], [100, 5, np.nan]])
    mask = np.array([[True, True, True], [False, True, False]])
    out = D.normalise(img, mask)
    vals = np.array([1.0, 2, 3, 5])
    expect = (vals - 2.75) / np.std(vals, ddof=1)
    np.testing.assert_allclose(out[mask], expect)
    assert out[~mask].tolist() == [0, 0]
    assert (D.normalise(img, np.zeros_like(mask)) == 0).all()
    assert D.normalise(np.ones((2, 2)), np.ones((2, 2), bool)).tolist() == [[0, 0], [0, 0]]


# -- the score ---------------------------------------------------------------------------
def textured(h=60, w=80, seed=0):
    import cv2

    img = cv2.GaussianBlur(np.random.default_rng(seed).normal(size=(h, w)), (0, 0), 1.5)
    return 100 + 40 * img


@pytest.mark.parametrize("backend", ["vlfeat", "opencv"])
def test_score_rules(backend):
    if backend == "vlfeat" and dsift.vlfeat_version() is None:
        pytest.skip("libvlfeat1 not installed")
    q = textured()
    full = np.ones(q.shape, bool)
    assert D.densepv_score(q, q, full, backend) == np.inf  # distance 0
    # an affine change of the intensities disappears in the normalisation
    assert D.densepv_score(q, 3 * q - 7, full, backend) == np.inf
    same = D.densepv_score(q, q + np.random.default_rng(1).normal(0, 2, q.shape), full, backend)
    other = D.densepv_score(q, textured(seed=5), full, backend)
    assert same > other > 0
    assert D.densepv_score(q, q, np.zeros(q.shape, bool), backend) == 0  # no valid pixel
    tiny = np.ones((20, 30), bool)  # no 25-px descriptor fits
    assert D.densepv_score(q[:20, :30], q[:20, :30], tiny, backend) == 0
    mask = full.copy()
    mask[:, 40:] = False  # descriptors count only where the synthetic image is valid
    broken = q.copy()
    broken[:, 40:] = textured(seed=9)[:, 40:]
    assert D.densepv_score(q, broken, mask, backend) > D.densepv_score(q, broken, full, backend)
    assert D.pose_score(q, np.eye(3), np.zeros((1, 3)), np.zeros(1), None, backend) == 0
    assert (
        D.pose_score(q, np.eye(3), np.zeros((1, 3)), np.zeros(1), np.full((3, 4), np.nan), backend)
        == 0
    )


def test_score_needs_one_shape():
    with pytest.raises(ValueError, match="must have one shape"):
        D.densepv_score(np.zeros((30, 30)), np.zeros((30, 31)), np.ones((30, 30), bool))


# -- dense SIFT ----------------------------------------------------------------------------
def test_grid_and_rootsift():
    c = dsift.grid_centres(40, 30)
    assert c[:, 0].tolist() == [12, 16, 20, 24] * 2 and c[:, 1].tolist() == [12] * 4 + [16] * 4
    assert dsift.grid_centres(24, 100).shape == (0, 2)  # narrower than a descriptor
    d = np.array([[1.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    r = dsift.rootsift(d)
    np.testing.assert_allclose(r, [[0.5, np.sqrt(0.75), 0], [0, 0, 0]])


@pytest.mark.parametrize(
    "backend, error",
    [
        ("sift", "must be one of auto, vlfeat, opencv"),
        ("VLFeat", "must be one of"),
    ],
)
def test_backend_names(backend, error):
    with pytest.raises(ValueError, match=error):
        dsift.resolve_backend(backend)


def test_backend_without_vlfeat(monkeypatch):
    monkeypatch.setattr(dsift, "_libvl", lambda: None)
    assert dsift.resolve_backend("auto") == "opencv" and dsift.vlfeat_version() is None
    with pytest.raises(ValueError, match="apt-get install libvlfeat1"):
        dsift.resolve_backend("vlfeat")


@needs_vlfeat
def test_vlfeat_frames_and_descriptors():
    assert dsift.vlfeat_version() == "0.9.21"
    img = (textured() - 100) / 40
    frames, desc = dsift.dense_sift(img, backend="vlfeat")
    np.testing.assert_array_equal(frames, dsift.grid_centres(80, 60))
    assert desc.shape == (frames.shape[0], 128)
    assert desc.max() <= 255 and np.array_equal(desc, np.floor(desc))  # uint8 levels
    assert (desc.sum(axis=1) > 0).all()
    flat = np.zeros((60, 80))  # no gradient: below the contrast threshold, all zero
    assert (dsift.dense_sift(flat, backend="vlfeat")[1] == 0).all()


@needs_vlfeat
def test_opencv_close_to_vlfeat():
    """OpenCV's grid descriptors (reordered to VLFeat's bins) against VLFeat's at the same
    centres: much closer to each other than descriptors at other positions are."""
    import cv2
    import skimage.data

    near, far = [], []
    for name in ("astronaut", "coffee", "brick"):
        im = np.asarray(getattr(skimage.data, name)(), float)
        im = im.mean(axis=2) if im.ndim == 3 else im
        im = cv2.resize(im, (im.shape[1] // 4, im.shape[0] // 4), interpolation=cv2.INTER_AREA)
        im = (im - im.mean()) / im.std()
        fv, dv = dsift.dense_sift(im, backend="vlfeat")
        fo, do = dsift.dense_sift(im, backend="opencv")
        np.testing.assert_array_equal(fv, fo)
        a, b = dsift.rootsift(dv), dsift.rootsift(do)
        near.append(np.linalg.norm(a - b, axis=1))
        far.append(np.linalg.norm(a - np.roll(a, 7, axis=0), axis=1))
    near, far = np.median(np.concatenate(near)), np.median(np.concatenate(far))
    assert near < 0.2 and far > 0.5


def test_dense_sift_needs_grey():
    with pytest.raises(ValueError, match="grey"):
        dsift.dense_sift(np.zeros((30, 30, 3)))


# -- scan files --------------------------------------------------------------------------
def test_scan_round_trip_and_path(tmp_path):
    xyz = np.arange(24, dtype=float).reshape(2, 4, 3)
    xyz[0, 1] = np.nan
    rgb = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    path = inloc.write_scan(tmp_path / "s.ptx.mat", xyz, rgb)
    scan = inloc.read_scan(path)
    assert scan.xyz.shape == (7, 3) and scan.rgb.dtype == np.uint8
    keep = np.isfinite(xyz).all(axis=2)
    assert sorted(map(tuple, scan.xyz)) == sorted(map(tuple, xyz[keep]))
    assert sorted(map(tuple, scan.rgb)) == sorted(map(tuple, rgb[keep]))
    assert inloc.scan_path("/r", "DUC2/105/DUC_cutout_105_0_0.jpg") == __import__("pathlib").Path(
        "/r/database/scans/DUC2/DUC_scan_105.ptx.mat"
    )


@pytest.mark.parametrize(
    "content, error",
    [
        (None, "scan file not found: .*missing.ptx.mat"),
        ("junk", "not a readable .mat"),
        ({"B": np.zeros(3)}, r"has no A \(variables: \['B'\]\)"),
        ({"A": np.zeros((3, 3))}, "expected a cell of 7 equally sized arrays"),
        ({"A": "cell5"}, "expected a cell of 7"),
        ({"A": "uneven"}, "element sizes"),
    ],
)
def test_bad_scan_files(tmp_path, content, error):
    import scipy.io

    path = tmp_path / "missing.ptx.mat"
    if content == "junk":
        path.write_text("junk")
    elif isinstance(content, dict):
        if isinstance(content.get("A"), str):
            n = 5 if content["A"] == "cell5" else 7
            cell = np.empty((1, n), dtype=object)
            for i in range(n):
                cell[0, i] = np.zeros(4 if content["A"] == "cell5" or i else 3)
            content = {"A": cell}
        scipy.io.savemat(str(path), content)
    with pytest.raises((FileNotFoundError, XresError), match=error):
        inloc.read_scan(path)
