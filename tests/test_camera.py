"""Stereo camera against GTSAM's StereoCamera and numeric Jacobians."""

import pytest
import gtsam
import numpy as np
from vislam.core import se3
from vislam.core.datasets.synthetic import kitti_camera

rng = np.random.default_rng(3)
camera = kitti_camera()


def scene(n=10):
    world_T_imu = se3.exp(np.r_[rng.normal(size=3), 0.2 * rng.normal(size=3)])
    q = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(4, 40, n)])
    world_T_cam = world_T_imu @ camera.imu_T_cam
    return world_T_imu, se3.transform_points(world_T_cam, q)


def test_projection_matches_gtsam_stereo_camera():
    world_T_imu, m = scene()
    K = gtsam.Cal3_S2Stereo(camera.fsu, camera.fsv, 0.0, camera.cu, camera.cv, camera.baseline)
    cam = gtsam.StereoCamera(gtsam.Pose3(world_T_imu @ camera.imu_T_cam), K)
    z = camera.project(world_T_imu, m)
    for zi, mi in zip(z, m):
        sp = cam.project(mi)
        assert np.allclose([zi[0], zi[2], zi[1]], [sp.uL(), sp.uR(), sp.v()], atol=1e-9)
        assert zi[1] == zi[3]
    # and the M-matrix form of the course: z = M pi(q)
    q = camera.world_to_camera(world_T_imu, m)
    assert np.allclose(z, (camera.M @ np.column_stack([q, np.ones(len(q))]).T / q[:, 2]).T)


def test_jacobians_numeric():
    world_T_imu, m = scene(6)
    z, H_pose, H_lm = camera.jacobians(world_T_imu, m)
    eps = 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        num = (camera.project(world_T_imu @ se3.exp(d), m) - camera.project(world_T_imu @ se3.exp(-d), m)) / (2 * eps)
        assert np.allclose(H_pose[:, :, i], num, rtol=1e-5, atol=1e-5)
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        num = (camera.project(world_T_imu, m + d) - camera.project(world_T_imu, m - d)) / (2 * eps)
        assert np.allclose(H_lm[:, :, i], num, rtol=1e-5, atol=1e-5)


def test_triangulation_inverts_projection_with_covariance():
    world_T_imu, m = scene()
    z = camera.project(world_T_imu, m)
    P = np.diag([1e-4, 2e-4, 1e-4, 1e-5, 2e-5, 1e-5])
    m_hat, cov, Hx = camera.triangulate(world_T_imu, z, pixel_var=1.0, pose_cov=P)
    assert np.allclose(m_hat, m, atol=1e-9)
    # d m / d z numerically, and d m / d pose
    eps = 1e-5
    G = np.zeros((len(m), 3, 4))
    for i in range(4):
        d = np.zeros(4)
        d[i] = eps
        G[:, :, i] = (camera.triangulate(world_T_imu, z + d, 1.0)[0] - camera.triangulate(world_T_imu, z - d, 1.0)[0]) / (2 * eps)
    Hn = np.zeros((len(m), 3, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        Hn[:, :, i] = (camera.triangulate(world_T_imu @ se3.exp(d), z, 1.0)[0]
                       - camera.triangulate(world_T_imu @ se3.exp(-d), z, 1.0)[0]) / (2 * eps)
    assert np.allclose(Hx, Hn, rtol=1e-5, atol=1e-6)
    expected = G @ np.swapaxes(G, 1, 2) + Hn @ P @ np.swapaxes(Hn, 1, 2)
    assert np.allclose(cov, expected, rtol=1e-4, atol=1e-9)
    # Monte Carlo: the pixel-noise part of the covariance is the spread of triangulated points.
    zs = z[0] + rng.normal(scale=0.1, size=(20000, 4))
    pts = camera.triangulate(world_T_imu, zs, 0.01)[0]
    cov0 = camera.triangulate(world_T_imu, z[:1], pixel_var=0.01)[1][0]
    assert np.allclose(np.cov(pts.T), cov0, rtol=0.1, atol=1e-6)


def test_gate_rejects_zero_negative_disparity_and_far_points():
    z = np.array([[600.0, 180, 590, 180], [600, 180, 600, 180], [600, 180, 605, 180], [600, 180, 599.9, 180]])
    assert camera.valid(z, min_disparity=0.5, max_depth=120.0).tolist() == [True, False, False, False]
    assert camera.valid(z[:1], 0.5, max_depth=camera.fsu * camera.baseline / 10 - 1).tolist() == [False]


def test_triangulate_views_is_gtsams_triangulation_of_the_left_and_right_cameras():
    """Gauss-Newton over three noisy stereo sightings against GTSAM's optimised triangulation of the six
    monocular views (left and right cameras: the same reprojection cost). GTSAM's LM stops at its default
    tolerance, so ours must reach a cost no higher, near its point, with a zero numeric gradient."""
    world_T_imu0, m = scene(1)
    poses = np.array([world_T_imu0 @ se3.exp(0.05 * rng.normal(size=6)) for _ in range(3)])
    z = np.array([camera.project(T, m)[0] for T in poses]) + rng.normal(scale=0.5, size=(3, 4))
    start = camera.triangulate(poses[-1], z[-1:], 1.0)[0][0]
    point = camera.triangulate_views(poses, z, start)
    K = gtsam.Cal3_S2(camera.fsu, camera.fsv, 0.0, camera.cu, camera.cv)
    right = np.eye(4)
    right[0, 3] = camera.baseline
    views, pixels = gtsam.Pose3Vector(), gtsam.Point2Vector()
    for T, zj in zip(poses, z):
        world_T_cam = T @ camera.imu_T_cam
        views.append(gtsam.Pose3(world_T_cam))
        pixels.append(zj[:2])
        views.append(gtsam.Pose3(world_T_cam @ right))
        pixels.append(zj[2:])
    reference = gtsam.triangulatePoint3(views, K, pixels, 1e-9, True)
    def cost(q):
        return sum(np.sum((zj - camera.project(T, q[None])[0]) ** 2) for T, zj in zip(poses, z))

    assert np.linalg.norm(point - start) > 1e-2  # the views moved it
    assert cost(point) <= cost(reference) + 1e-12 and cost(point) < 0.9 * cost(start)
    np.testing.assert_allclose(point, reference, atol=1e-3 * np.linalg.norm(reference))
    eps = 1e-5
    gradient = [(cost(point + eps * e) - cost(point - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(gradient, 0.0, atol=1e-5)
    # noise-free sightings: the true point, from a start 10% off
    clean = np.array([camera.project(T, m)[0] for T in poses])
    np.testing.assert_allclose(camera.triangulate_views(poses, clean, 1.1 * m[0]), m[0], atol=1e-8)


def test_unscented_triangulation_is_the_closed_form_of_its_sigma_points():
    """Only uL and uR move the disparity: ``uL +- s`` and ``uR -+ s`` (``s = sqrt(4 var)``) give ``d +- s``
    twice each and vL, vR leave it, so the mean depth is ``fb (2/(d+s) + 2/(d-s) + 4/d) / 8`` and its
    variance the same weights on the squared deviations, computed here apart from the method."""
    var = 0.7**2
    z = camera.project_camera(np.array([[3.0, -1.0, 60.0], [-2.0, 0.5, 8.0]]))
    mean, cov = camera.unscented_triangulation(z, var)
    fb, s = camera.fsu * camera.baseline, 2.0 * np.sqrt(var)
    for j, zj in enumerate(z):
        d = zj[0] - zj[2]
        depths = np.array([fb / (d + s)] * 2 + [fb / (d - s)] * 2 + [fb / d] * 4)
        assert mean[j, 2] == pytest.approx(depths.mean(), rel=1e-12)
        assert cov[j, 2, 2] == pytest.approx(np.mean((depths - depths.mean()) ** 2), rel=1e-10)
    # the far point's mean lies beyond its direct triangulation: the depth is convex in the disparity
    assert mean[0, 2] > camera.triangulate_camera(z[0])[2] * 1.005
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_unscented_triangulation_tends_to_the_linearisation_for_small_noise():
    """Its moments differ from ``(p(z), var J J^T)`` by terms of relative order ``var / d^2``."""
    z = camera.project_camera(np.array([[3.0, -1.0, 40.0], [-2.0, 0.5, 8.0]]))
    J = camera.triangulation_jacobian(z)
    for var in (1e-2, 1e-4):
        mean, cov = camera.unscented_triangulation(z, var)
        linear = var * J @ np.swapaxes(J, 1, 2)
        d = camera.disparity(z)
        assert np.all(np.abs(mean - camera.triangulate_camera(z)).max(axis=1) <= 10 * var / d**2 * np.abs(camera.triangulate_camera(z)).max(axis=1))
        assert np.allclose(cov, linear, rtol=30 * var / d.min() ** 2, atol=0)


def test_unscented_triangulation_keeps_the_linearisation_where_a_sigma_point_has_no_disparity():
    z = camera.project_camera(np.array([[3.0, -1.0, 300.0], [-2.0, 0.5, 8.0]]))  # disparity 1.3 px
    var = 1.0  # sigma points at d - 2 px: behind the camera
    mean, cov = camera.unscented_triangulation(z, var)
    J = camera.triangulation_jacobian(z[:1])
    assert np.allclose(mean[0], camera.triangulate_camera(z[0]), rtol=1e-12)
    assert np.allclose(cov[0], var * J[0] @ J[0].T, rtol=1e-12)
    assert mean[1, 2] > camera.triangulate_camera(z[1])[2]  # the near one keeps its own moments


def test_triangulate_unscented_maps_the_moments_to_the_world():
    T = se3.exp(np.array([5.0, -2.0, 0.3, 0.02, -0.01, 0.7]))
    z = camera.project_camera(np.array([[3.0, -1.0, 50.0]]))
    m, cov, Hx = camera.triangulate(T, z, 0.5, unscented=True)
    p_cam, cov_cam = camera.unscented_triangulation(z, 0.5)
    world_T_cam = T @ camera.imu_T_cam
    assert np.allclose(m[0], world_T_cam[:3, :3] @ p_cam[0] + world_T_cam[:3, 3])
    assert np.allclose(cov[0], world_T_cam[:3, :3] @ cov_cam[0] @ world_T_cam[:3, :3].T)
    p_imu = se3.transform_points(camera.imu_T_cam, p_cam)
    assert np.allclose(Hx[0], T[:3, :3] @ se3.odot(p_imu)[0, :3, :])  # at the moments' mean
