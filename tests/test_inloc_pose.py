"""Lifting keypoints through XYZcut and robust PnP (xres.eval.pose) with exact answers."""

from __future__ import annotations

import numpy as np
import pytest

from xres.eval import pose


def affine_xyz(H=6, W=8):
    """An XYZ map affine in the pixel coordinates: bilinear sampling is exact on it."""
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    return np.stack([0.1 * xs + 1, 0.2 * ys - 2, 0.05 * xs + 0.03 * ys + 4], axis=-1)


def test_query_intrinsics_scale_with_image():
    K = pose.query_intrinsics(4032, 3024)
    assert K[0, 0] == pytest.approx(4032 * 28 / 36) == pytest.approx(3136)
    assert K[:2, 2] == pytest.approx([4031 / 2, 3023 / 2])
    K = pose.query_intrinsics(640, 480)
    assert K[0, 0] == K[1, 1] == pytest.approx(640 * 28 / 36)
    assert pose.query_intrinsics(3024, 4032)[0, 0] == pytest.approx(3136)  # portrait


def test_bilinear_exact_and_nan_dropping():
    xyz = affine_xyz()
    pts = np.array([[0, 0], [2.5, 3.25], [7, 5], [6.9, 4.1], [-0.4, 0.0], [8.0, 1], [1, -1]])
    got, valid = pose.bilinear_xyz(xyz, pts)
    assert valid.tolist() == [True, True, True, True, True, False, False]
    c = np.clip(pts[:5], [0, 0], [7, 5])
    expect = np.stack(
        [0.1 * c[:, 0] + 1, 0.2 * c[:, 1] - 2, 0.05 * c[:, 0] + 0.03 * c[:, 1] + 4], axis=1
    )
    np.testing.assert_allclose(got[:5], expect, atol=1e-12)
    xyz[2, 3] = np.nan
    got, valid = pose.bilinear_xyz(
        xyz, np.array([[3, 2], [3.5, 2.5], [2.5, 1.5], [4, 2], [2, 2], [2.0, 1.5]])
    )
    # any neighbour with weight and no depth drops the point; weight 0 does not count
    assert valid.tolist() == [False, False, False, True, True, True]
    assert np.isnan(got[0]).all()


def test_lift_applies_alignment_and_scales():
    xyz = affine_xyz()
    P_after = np.eye(4)
    P_after[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    P_after[:3, 3] = [10, 20, 30]
    xyz[0, 0] = np.nan
    kp = np.array([[0.0, 0.0], [2.0, 3.0], [4.0, 1.0]])
    world, idx = pose.lift_keypoints(kp, xyz, P_after)
    assert idx.tolist() == [1, 2]
    np.testing.assert_allclose(world, xyz[[3, 1], [2, 4]] @ P_after[:3, :3].T + [10, 20, 30])
    # a cutout image twice the XYZcut size: (x + 0.5) / 2 - 0.5
    world2, idx2 = pose.lift_keypoints(2 * kp + 0.5, xyz, P_after, image_size=(16, 12))
    assert idx2.tolist() == [1, 2]
    np.testing.assert_allclose(world2, world, atol=1e-12)


def scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    W, H = 640, 480
    K = pose.query_intrinsics(W, H)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("zyx", [40, 10, -5], degrees=True).as_matrix()
    P = np.hstack([R, [[0.3], [-0.2], [1.0]]])
    cam = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)], 1)
    world = (cam - P[:, 3]) @ R  # R^T (cam - t)
    uv = pose.project(P, K, world)
    return W, H, P, world, uv


def test_pnp_exact_with_outliers():
    W, H, P, world, uv = scene()
    uv = uv.copy()
    uv[:90] = np.random.default_rng(1).uniform([0, 0], [W, H], size=(90, 2))  # 30 % outliers
    est = pose.estimate_pose(uv, world, W, H)
    assert est.P is not None and est.reason is None
    assert est.num_inliers >= 210 and not est.inliers[:90].all()
    np.testing.assert_allclose(est.P, P, atol=1e-6)
    np.testing.assert_allclose(pose.camera_centre(est.P), pose.camera_centre(P), atol=1e-6)
    again = pose.estimate_pose(uv, world, W, H)  # seeded: the same pose
    np.testing.assert_array_equal(again.P, est.P)


def test_pnp_too_few():
    W, H, _, world, uv = scene(n=3)
    est = pose.estimate_pose(uv, world, W, H)
    assert est.P is None and "at least 4" in est.reason
    W, H, _, world, uv = scene(n=8)
    est = pose.estimate_pose(uv, world, W, H, pose.PnPOptions(min_inliers=12))
    assert est.P is None and "12 needed" in est.reason


# -- the official rules ------------------------------------------------------------------
@pytest.mark.parametrize(
    "x, y, image_size, row, col",
    [
        (0.0, 0.0, None, 0, 0),  # floor(0) = 0 -> set to 1 -> the first pixel
        (1.0, 1.0, None, 0, 0),  # floor(1) = 1, 1-based -> pixel 0
        (2.0, 3.0, None, 2, 1),  # 1-based 2 and 3
        (1.49, 2.51, None, 1, 0),  # floor: no rounding, no interpolation
        (4.0, 3.0, None, 2, 3),
        (4.6, 3.6, None, 2, 3),
        (5.0, 4.0, None, 3, 4),  # x = W, y = H (x_norm = 1): the last pixel
        (-0.7, -0.7, None, 0, 0),  # floor(-0.7) = -1: clamped to the first pixel
        (9.0, 7.0, None, 3, 4),  # past the map: clamped to the last pixel
        (3.0, 3.0, (10, 8), 0, 0),  # image twice XYZcut: floor(5 * 3 / 10) = floor(4 * 3 / 8) = 1
        (8.0, 6.0, (10, 8), 2, 3),  # floor(5 * 8 / 10) = 4, floor(4 * 6 / 8) = 3
    ],
)
def test_official_lifting_index(x, y, image_size, row, col):
    xyz = np.zeros((4, 5, 3))
    xyz[..., 0], xyz[..., 1] = np.mgrid[0:4, 0:5]  # the point tells its (row, col)
    world, idx = pose.lift_keypoints_nearest(np.array([[x, y]]), xyz, np.eye(4), image_size)
    assert idx.tolist() == [0]
    assert world[0].tolist() == [row, col, 0.0]


def test_official_lifting_drops_nan_and_applies_p_after():
    xyz = affine_xyz()
    xyz[1, 2, 1] = np.nan  # one NaN coordinate is enough to drop the point
    P_after = np.eye(4)
    P_after[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    P_after[:3, 3] = [10, 20, 30]
    kp = np.array([[3.0, 2.0], [5.0, 4.0], [0.0, 0.0]])  # -> (1, 2) NaN, (3, 4), (0, 0)
    world, idx = pose.lift_keypoints_nearest(kp, xyz, P_after)
    assert idx.tolist() == [1, 2]
    np.testing.assert_allclose(world, xyz[[3, 0], [4, 0]] @ P_after[:3, :3].T + [10, 20, 30])


@pytest.mark.parametrize(
    "width, height, expect",
    [
        (4032, 3024, 3136 * np.tan(np.radians(0.2))),  # 10.9467 px at full size
        (3024, 4032, 3136 * np.tan(np.radians(0.2))),  # portrait: the longer side sets f
        (640, 480, 640 * 28 / 36 * np.tan(np.radians(0.2))),
    ],
)
def test_official_threshold_is_the_angle_on_the_image_plane(width, height, expect):
    assert pose.OFFICIAL_PNP.threshold(width, height) == pytest.approx(expect, rel=1e-12)
    assert pose.OFFICIAL_PNP.threshold(4032, 3024) == pytest.approx(10.9467, abs=1e-4)
    assert pose.XRES_PNP.threshold(4032, 3024) == 12.0  # xres's own, unchanged


def test_official_query_intrinsics():
    K = pose.official_query_intrinsics(4032, 3024)
    assert K.tolist() == [[3136, 0, 2016], [0, 3136, 1512], [0, 0, 1]]


def test_official_settings():
    o = pose.OFFICIAL_PNP
    assert (o.max_iterations, o.min_iterations, o.success_prob, o.trials_mult) == (
        10000,
        0,
        0.95,
        1.0,
    )
    assert (o.min_matches, o.min_inliers, o.loss) == (3, 1, "TRIVIAL")
    assert o.describe()["angle_deg"] == 0.2


@pytest.mark.parametrize("n, found", [(2, False), (3, True), (4, True)])
def test_official_pnp_nan_only_below_three(n, found):
    W, H, P, world, uv = scene(n=n, seed=2)
    est = pose.estimate_pose(uv, world, W, H, pose.OFFICIAL_PNP)
    assert (est.P is not None) == found
    if not found:
        assert "at least 3" in est.reason


def test_official_pnp_exact_with_outliers():
    W, H, P, world, uv = scene()
    uv = uv.copy()
    uv[:90] = np.random.default_rng(1).uniform([0, 0], [W, H], size=(90, 2))
    est = pose.estimate_pose(uv, world, W, H, pose.OFFICIAL_PNP)
    np.testing.assert_allclose(est.P, P, atol=1e-6)
    assert est.num_inliers >= 210 and est.inliers[90:].all()
