"""SE(3) maths against independent computations: series, finite differences and GTSAM."""

import gtsam
import numpy as np
import pytest
from helpers import expm
from vislam.core import se3

rng = np.random.default_rng(7)


def random_twists(n, scale=1.0):
    return rng.normal(size=(n, 6)) * scale


def test_hat_vee_roundtrip():
    xi = random_twists(5)
    assert np.allclose(se3.vee(se3.hat(xi)), xi)
    w = rng.normal(size=(4, 3))
    assert np.allclose(se3.skew(w) @ np.array([1.0, 2, 3]), np.cross(w, [1.0, 2, 3]))


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 0.3, 2.0])
def test_exp_matches_series_and_log_inverts(scale):
    xi = random_twists(20, scale)
    T = se3.exp(xi)
    for x, t in zip(xi, T):
        assert np.allclose(t, expm(se3.hat(x)), atol=1e-12)
    principal = np.linalg.norm(xi[:, 3:], axis=1) < np.pi  # log returns the angle in [0, pi]
    assert np.allclose(se3.log(T)[principal], xi[principal], atol=1e-10 * max(1.0, scale))
    assert np.allclose(se3.exp(se3.log(T)), T, atol=1e-10)


def test_log_near_pi():
    for angle in (np.pi - 1e-7, np.pi - 1e-3, np.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = se3.so3_exp(angle * axis)
        w = se3.so3_log(R)
        assert np.allclose(se3.so3_exp(w), R, atol=1e-9)
        assert np.isclose(np.linalg.norm(w), angle, atol=1e-9)


def test_batched_over_leading_axes():
    xi = random_twists(12).reshape(3, 4, 6)
    T = se3.exp(xi)
    assert T.shape == (3, 4, 4, 4)
    assert np.allclose(se3.log(T), xi)
    assert np.allclose(se3.inverse(T) @ T, np.eye(4))


def test_adjoint_identities():
    T = se3.exp(random_twists(1)[0])
    xi = random_twists(1)[0]
    assert np.allclose(T @ se3.exp(xi) @ se3.inverse(T), se3.exp(se3.adjoint(T) @ xi))
    # exp(-tau ad(u)) = Ad(exp(tau u)^-1), the EKF's state transition
    u, tau = random_twists(1)[0], 0.1
    assert np.allclose(expm(-tau * se3.ad(u)), se3.adjoint(se3.inverse(se3.exp(tau * u))), atol=1e-12)
    # ad is the derivative of Ad: ad(a) b = [a^, b^] vee
    a, b = random_twists(2)
    assert np.allclose(se3.ad(a) @ b, se3.vee(se3.hat(a) @ se3.hat(b) - se3.hat(b) @ se3.hat(a)))


def test_odot():
    xi = random_twists(1)[0]
    s = np.array([0.3, -1.2, 4.0, 1.0])
    assert np.allclose(se3.hat(xi) @ s, se3.odot(s) @ xi)
    assert np.allclose(se3.odot(s[:3]), se3.odot(s))


def test_left_jacobian_numeric():
    w = rng.normal(size=3)
    J = se3.so3_left_jacobian(w)
    eps = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        # exp((w + d)^) ~ exp((J d)^) exp(w^)
        num = se3.so3_log(se3.so3_exp(w + d) @ se3.so3_exp(w).T) / eps
        assert np.allclose(num, J[:, i], atol=1e-5)


def test_gtsam_expmap_and_tangent_order():
    xi = random_twists(5, 0.5)  # rotation angles below pi, where Logmap is unique
    for x in xi:
        pose = gtsam.Pose3.Expmap(se3.to_gtsam_tangent(x))
        assert np.allclose(pose.matrix(), se3.exp(x), atol=1e-12)
        assert np.allclose(se3.from_gtsam_tangent(gtsam.Pose3.Logmap(pose)), x, atol=1e-10)
    assert np.allclose(se3.from_gtsam_tangent(se3.to_gtsam_tangent(xi)), xi)
    # GTSAM's retract is a right perturbation, as ours: T exp(dxi^)
    T, d = se3.exp(xi[0]), xi[1] * 1e-3
    assert np.allclose(gtsam.Pose3(T).retract(se3.to_gtsam_tangent(d)).matrix(), T @ se3.exp(d), atol=1e-9)


def test_covariance_conversion_matches_vectors():
    A = rng.normal(size=(6, 6))
    P = A @ A.T
    S = np.zeros((6, 6))
    S[np.arange(6), np.r_[3:6, 0:3]] = 1.0  # x_gtsam = S x
    assert np.allclose(se3.covariance_to_gtsam(P), S @ P @ S.T)
    assert np.allclose(se3.covariance_from_gtsam(se3.covariance_to_gtsam(P)), P)
    assert np.allclose(gtsam.Pose3(se3.exp(A[0])).AdjointMap(), S @ se3.adjoint(se3.exp(A[0])) @ S.T)


def test_quaternions_match_gtsam():
    for x in random_twists(10, 2.0):
        R = se3.exp(x)[:3, :3]
        q = gtsam.Rot3(R).toQuaternion()
        ours = se3.quat_wxyz_from_matrix(R)
        ref = np.array([q.w(), q.x(), q.y(), q.z()])
        ref = ref if ref[0] >= 0 else -ref
        assert np.allclose(ours, ref, atol=1e-12)
        assert np.allclose(se3.matrix_from_quat_wxyz(ours), R, atol=1e-12)
    assert np.isclose(se3.rotation_angle(se3.so3_exp(np.array([0, 0, 0.7]))), 0.7)
