"""The invariant error on SE_{K+1}(3) (`vislam.filters.invariant`) against a matrix-exponential series."""

from __future__ import annotations

import numpy as np
from helpers import expm, make_frame
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import NoiseModel
from vislam.filters import ekf_update as upd
from vislam.filters import invariant
from vislam.filters.ekf import EKF, EKFConfig

camera = synthetic.kitti_camera()


# --- the invariant error on SE_{K+1}(3), against a matrix-exponential series -----------------------


def group_element(T, m):
    """``X = [[R, p, m_1 .. m_K], [0, I]]`` in SE_{K+1}(3)."""
    X = np.eye(4 + len(m))
    X[:3, :3], X[:3, 3], X[:3, 4:] = T[:3, :3], T[:3, 3], np.asarray(m).T
    return X


def split(X):
    T = np.eye(4)
    T[:3, :4] = X[:3, :4]
    return T, X[:3, 4:].T


def algebra(xi, K):
    """``xi^`` for ``xi = [rho_p; phi; rho_1 .. rho_K]``."""
    A = np.zeros((4 + K, 4 + K))
    A[:3, :3], A[:3, 3] = se3.skew(xi[3:6]), xi[:3]
    A[:3, 4:] = xi[6:].reshape(K, 3).T
    return A


def left_perturbed(T, m, xi):
    return split(expm(algebra(xi, len(m))) @ group_element(T, m))


def random_state(rng, K=3):
    T = se3.exp(np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 0.3, 3)]))
    s = np.column_stack([rng.uniform(-4, 4, K), rng.uniform(-2, 2, K), rng.uniform(6, 25, K)])  # ahead, optical frame
    m = se3.transform_points(T @ camera.imu_T_cam, s)
    return T, m


def test_invariant_measurement_jacobians_match_numeric_left_perturbations():
    rng = np.random.default_rng(3)
    T, m = random_state(rng)
    z, H_pose, H_landmark = invariant.jacobians(camera, T, m)
    assert np.allclose(z, camera.project(T, m), atol=1e-9)
    K, eps = len(m), 1e-6
    for j in range(K):
        numeric = np.zeros((4, 6 + 3 * K))
        for i in range(6 + 3 * K):
            d = np.zeros(6 + 3 * K)
            d[i] = eps
            numeric[:, i] = (camera.project(*left_perturbed(T, m, d))[j] - camera.project(*left_perturbed(T, m, -d))[j]) / (2 * eps)
        expected = np.zeros_like(numeric)
        expected[:, :6], expected[:, 6 + 3 * j : 9 + 3 * j] = H_pose[j], H_landmark[j]
        assert np.allclose(numeric, expected, atol=1e-4 * np.abs(expected).max())
    assert not H_pose[:, :, 3:].any()  # no rotation column: why N is constant


def test_invariant_noise_jacobian_and_correction_match_the_group():
    rng = np.random.default_rng(4)
    T, m = random_state(rng)
    K, X_hat, eps = len(m), group_element(T, m), 1e-6
    G = invariant.noise_jacobian(T, m)
    for i in range(6):  # body-frame pose noise T exp(w^), landmarks fixed: error E = X X_hat^-1 - I ~ (G w)^
        w = np.zeros(6)
        w[i] = eps
        E = [group_element(T @ se3.exp(s * w), m) @ np.linalg.inv(X_hat) - np.eye(4 + K) for s in (1, -1)]
        dE = (E[0] - E[1]) / (2 * eps)
        numeric = np.concatenate([dE[:3, 3], se3.unskew(dE[:3, :3]), dE[:3, 4:].T.ravel()])
        assert np.allclose(numeric, G[:, i], atol=1e-6)
    dx = np.concatenate([rng.normal(0, 0.1, 6), rng.normal(0, 0.2, 3 * K)])
    T_new, m_new = invariant.correct(T, m, dx)
    T_ref, m_ref = left_perturbed(T, m, dx)
    assert np.allclose(T_new, T_ref, atol=1e-12) and np.allclose(m_new, m_ref, atol=1e-12)


def test_invariant_landmark_covariances_are_the_cartesian_ones():
    """``Cov(m_j)`` from the joint covariance of ``(xi_pose, rho_j)`` by the numeric Jacobian of ``m(xi)``."""
    rng = np.random.default_rng(5)
    T, m = random_state(rng)
    K = len(m)
    B = rng.normal(size=(6 + 3 * K, 6 + 3 * K))
    P = B @ B.T
    rows = upd.landmark_rows(np.arange(K))
    out = invariant.landmark_covariances(P, rows, m)
    eps = 1e-6
    J = np.zeros((K, 3, 6 + 3 * K))
    for i in range(6 + 3 * K):
        d = np.zeros(6 + 3 * K)
        d[i] = eps
        J[:, :, i] = (left_perturbed(T, m, d)[1] - left_perturbed(T, m, -d)[1]) / (2 * eps)
    assert np.allclose(out, J @ P @ J.transpose(0, 2, 1), rtol=1e-6)


def test_invariant_outputs_equal_the_standard_filter_where_both_are_exact():
    """Prediction only, then a first sighting: both are exact linear maps of one Gaussian, so the right-
    perturbation pose covariance and the landmarks' Cartesian covariances must agree."""
    rng = np.random.default_rng(6)
    noise = NoiseModel()
    T0 = se3.exp(np.array([1.0, -2.0, 0.3, 0.05, -0.02, 0.8]))
    filters_ = {lin: EKF(camera, T0, noise, EKFConfig(linearisation=lin)) for lin in ("standard", "invariant")}
    for k in range(25):
        f = make_frame(k, [], np.zeros((0, 4)), u=np.concatenate([rng.normal(8, 1, 1), rng.normal(0, 0.3, 5)]))
        for ekf in filters_.values():
            ekf.process(f)
    mu = filters_["standard"].mu
    z = camera.project(mu, se3.transform_points(mu @ camera.imu_T_cam, np.array([[1.0, 0.5, 10.0], [-2.0, 0.2, 14.0]])))
    for ekf in filters_.values():
        ekf.process(make_frame(25, [0, 1], z))
    std, inv = (filters_[lin].result() for lin in ("standard", "invariant"))
    assert np.allclose(inv.world_T_imu, std.world_T_imu, atol=1e-12)
    assert np.allclose(inv.pose_cov, std.pose_cov, rtol=1e-9, atol=1e-15)
    assert np.allclose(inv.landmarks, std.landmarks, atol=1e-12)
    assert np.allclose(inv.landmark_cov, std.landmark_cov, rtol=1e-9, atol=1e-15)
