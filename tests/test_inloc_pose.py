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
    expect = np.stack([0.1 * c[:, 0] + 1, 0.2 * c[:, 1] - 2,
                       0.05 * c[:, 0] + 0.03 * c[:, 1] + 4], axis=1)
    np.testing.assert_allclose(got[:5], expect, atol=1e-12)
    xyz[2, 3] = np.nan
    got, valid = pose.bilinear_xyz(xyz, np.array([[3, 2], [3.5, 2.5], [2.5, 1.5], [4, 2],
                                                  [2, 2], [2.0, 1.5]]))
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
