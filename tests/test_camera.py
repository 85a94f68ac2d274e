"""Stereo camera against GTSAM's StereoCamera and numeric Jacobians."""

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
