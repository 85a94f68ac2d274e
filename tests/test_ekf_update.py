"""EKF update maths (`vislam.filters.ekf_update`) against dense numeric references and the textbook formulas."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import dense_h, random_covariance
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.filters import ekf_update as upd
from vislam.filters.ekf import EKFConfig

camera = synthetic.kitti_camera()


@pytest.fixture(scope="module")
def view(noise_free_drive):
    """A pose of the drive, the landmarks it sees, and a state of 9 landmarks in shuffled slots."""
    k = 30
    ids, z = noise_free_drive.observations.frame(k)
    ids, z = ids[:6], z[:6]
    slots = np.random.default_rng(0).permutation(9)[:6]  # 3 state landmarks are not observed
    m_state = np.random.default_rng(1).normal(size=(9, 3)) * 5
    m_state[slots] = noise_free_drive.gt_landmarks[ids]
    return noise_free_drive.gt_world_T_imu[k], m_state, slots, z


# --- update maths -------------------------------------------------------------------------------


def test_stacked_jacobian_matches_finite_differences(view):
    """``H = [H_pose, H_landmarks]`` as the update applies it (``H I``) against central differences
    of the stacked prediction ``z(x)`` over the right pose perturbation and every state landmark."""
    mu, m_state, slots, _ = view
    D = 6 + 3 * len(m_state)
    _, H_pose, H_landmark = camera.jacobians(mu, m_state[slots])
    H = upd.jacobian_product(np.eye(D), H_pose, H_landmark, upd.landmark_rows(slots))

    def z_of(dx):
        m = m_state + dx[6:].reshape(-1, 3)
        return camera.project(mu @ se3.exp(dx[:6]), m[slots]).ravel()

    eps = 1e-6
    numeric = np.column_stack([(z_of(eps * e) - z_of(-eps * e)) / (2 * eps) for e in np.eye(D)])
    assert np.abs(numeric).max() > 10  # the pixels do depend on the state
    assert np.allclose(H, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    assert np.all(H[:, 6:].reshape(-1, 9, 3)[:, np.setdiff1d(np.arange(9), slots)] == 0)


@pytest.mark.parametrize("joseph", [False, True])
def test_joint_update_equals_textbook_ekf(view, joseph):
    """``K = P H^T S^-1``, ``dx = K r``, ``P+ = P - K S K^T``, NIS ``r^T S^-1 r`` with the dense 4-row ``H``."""
    mu, m_state, slots, z = view
    rng = np.random.default_rng(2)
    D = 6 + 3 * len(m_state)
    P = random_covariance(rng, D) * 1e-2
    z_hat, H_pose, H_landmark = camera.jacobians(mu, m_state[slots])
    r = rng.normal(size=z_hat.shape) * 2.0
    rows = upd.landmark_rows(slots)
    pixel_var = 1.7
    dx, P_new, nis = upd.joint_update(P, H_pose, H_landmark, rows, r, pixel_var, joseph)

    H = dense_h(H_pose, H_landmark, rows, D)
    S = H @ P @ H.T + pixel_var * np.eye(len(H))
    K = np.linalg.solve(S, H @ P).T
    assert np.allclose(dx, K @ r.ravel(), rtol=1e-9, atol=1e-12)
    assert np.allclose(P_new, P - K @ S @ K.T, rtol=1e-9, atol=1e-12)
    assert nis == pytest.approx(r.ravel() @ np.linalg.solve(S, r.ravel()), rel=1e-9)
    assert np.array_equal(P_new, P_new.T)
    assert np.linalg.eigvalsh(P_new).min() > 0
    # per-observation innovation covariances are the 4x4 diagonal blocks of S
    S_i = upd.observation_covariances(P, H_pose, H_landmark, rows, pixel_var)
    assert np.allclose(S_i, [S[4 * i : 4 * i + 4, 4 * i : 4 * i + 4] for i in range(len(slots))], rtol=1e-10)


@pytest.mark.parametrize("joseph", [False, True])
def test_independent_updates_equal_textbook(view, joseph):
    mu, m_state, slots, _ = view
    rng = np.random.default_rng(3)
    P = np.array([random_covariance(rng, 3) for _ in slots]) * 0.1
    _, _, H_landmark = camera.jacobians(mu, m_state[slots])
    r = rng.normal(size=(len(slots), 4))
    dm, P_new, d2 = upd.independent_updates(P, H_landmark, r, 2.0, joseph)
    for i, (Pi, Hi, ri) in enumerate(zip(P, H_landmark, r)):
        S = Hi @ Pi @ Hi.T + 2.0 * np.eye(4)
        K = np.linalg.solve(S, Hi @ Pi).T
        assert np.allclose(dm[i], K @ ri, rtol=1e-9, atol=1e-12)
        assert np.allclose(P_new[i], Pi - K @ S @ K.T, rtol=1e-9, atol=1e-14)
        assert d2[i] == pytest.approx(ri @ np.linalg.solve(S, ri), rel=1e-9)


def test_augment_is_the_linearised_joint_covariance():
    """``[x; g(x, z)]`` with ``dg/dx = [Hx, 0]``, ``dg/dz = G``: ``J_x P J_x^T + blockdiag(G R G^T)``."""
    rng = np.random.default_rng(4)
    D, n = 12, 3
    P = random_covariance(rng, D)
    Hx = rng.normal(size=(n, 3, 6))
    pixel_cov = np.array([random_covariance(rng, 3) for _ in range(n)])
    J = np.vstack([np.eye(D), np.hstack([Hx.reshape(3 * n, 6), np.zeros((3 * n, D - 6))])])
    expected = J @ P @ J.T
    for j in range(n):
        expected[D + 3 * j : D + 3 * j + 3, D + 3 * j : D + 3 * j + 3] += pixel_cov[j]
    assert np.allclose(upd.augment(P, Hx, pixel_cov), expected, rtol=1e-12, atol=1e-12)


def test_chi2_gate():
    assert EKFConfig(chi2_probability=0.95).chi2_gate == pytest.approx(9.487729036781154, rel=1e-12)
    assert EKFConfig(chi2_probability=None).chi2_gate == np.inf
    with pytest.raises(ValueError):
        EKFConfig(chi2_probability=1.0)
