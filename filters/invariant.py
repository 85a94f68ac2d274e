"""The right-invariant error of the SLAM state on SE_{K+1}(3), for ``EKFConfig(linearisation="invariant")``.

The state ``X = (R, p, m_1..m_K)`` is one element of SE_{K+1}(3) and its error is left-multiplied,
``X = exp(xi^) X_hat`` with ``xi = [rho_p; phi; rho_1; ...; rho_K]`` (the pose part in the course's
``[dp; dtheta]`` order): to first order ``R = (I + phi^) R_hat``, ``p = p_hat + phi^ p_hat + rho_p``,
``m_j = m_hat_j + phi^ m_hat_j + rho_j`` (Barrau & Bonnabel, "The invariant extended Kalman filter as
a stable observer", IEEE TAC 2017; for SLAM: Zhang et al., "Convergence and consistency analysis for
a 3-D invariant-EKF SLAM", IEEE RA-L 2017). With this error:

- motion ``T <- T exp(tau u^)`` (body velocities, landmarks static) has the identity as its error
  transition; body-frame noise ``w = [w_p; w_theta]`` enters as ``Ad_{X_hat} w``: the pose rows get
  ``Ad(T_hat) w`` and landmark ``j`` gets ``m_hat_j^ R_hat w_theta``;
- a landmark in the body frame, ``y_j = R^T (m_j - p)``, changes by ``R_hat^T (rho_j - rho_p)``: no
  ``phi`` column, so ``H`` annihilates ``N = [I_6; [I_3, 0] per landmark]`` at *any* estimate;
- a new landmark ``m = T s(z)`` has ``rho_new = rho_p + R_hat ds``: ``Hx = [I_3, 0]`` and the usual
  world-frame triangulation covariance (a constant Cartesian prior has ``Hx = [0, m^]`` instead).

``N`` is the global transform ``X -> exp(g^) X``, which no measurement sees. It is constant and the
error transition is the identity, so the filter never gains information along it while every
Jacobian is evaluated at the current estimate: the consistency that first-estimates Jacobians buy by
freezing linearisation points (poor ones for far landmarks). Outputs are converted back to the
course's right perturbation: ``Sigma_right = Ad(T^-1) Sigma_rows Ad(T^-1)^T`` for the pose and
``dm = rho_j - m_hat_j^ phi`` for a landmark's Cartesian covariance.
"""

from __future__ import annotations

import numpy as np

from vislam.core import se3
from vislam.core.camera import StereoCamera


def pose_from_right(world_T_imu: np.ndarray, cov_right: np.ndarray) -> np.ndarray:
    """The 6x6 covariance of ``T = mu exp(dxi^)`` as the left error ``T = exp(xi^) mu``: ``Ad(mu) Sigma Ad(mu)^T``."""
    Ad = se3.adjoint(world_T_imu)
    return Ad @ cov_right @ Ad.T


def pose_to_right(world_T_imu: np.ndarray, cov_left: np.ndarray) -> np.ndarray:
    """The inverse of :func:`pose_from_right`."""
    Ad = se3.adjoint(se3.inverse(world_T_imu))
    return Ad @ cov_left @ Ad.T


def noise_jacobian(world_T_imu: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """``Ad_{X_hat}`` on body-frame pose noise: (6 + 3K, 6), pose rows ``Ad(T)``, landmark rows ``[0, m^ R]``."""
    G = np.zeros((6 + 3 * len(landmarks), 6))
    G[:6] = se3.adjoint(world_T_imu)
    G[6:, 3:] = (se3.skew(landmarks) @ world_T_imu[:3, :3]).reshape(-1, 3)
    return G


def jacobians(camera: StereoCamera, world_T_imu: np.ndarray, landmarks: np.ndarray):
    """Predicted pixels (N, 4) and ``dz/dxi``: ``H_pose`` (N, 4, 6) ``= [-H_m, 0]`` and ``H_m`` (N, 4, 3)
    ``= dz/dq R_ci R^T`` for the left error (module docstring)."""
    q = camera.world_to_camera(world_T_imu, np.atleast_2d(landmarks))
    H_landmark = camera.projection_jacobian(q) @ (camera.cam_T_imu[:3, :3] @ world_T_imu[:3, :3].T)
    H_pose = np.concatenate([-H_landmark, np.zeros_like(H_landmark)], axis=2)
    return camera.project_camera(q), H_pose, H_landmark


def initialisation_jacobian(landmarks: np.ndarray, triangulated: bool = True) -> np.ndarray:
    """``d rho_new / d xi_pose`` (n, 3, 6) for new landmarks (n, 3): ``[I_3, 0]`` for a triangulation
    (``rho_new = rho_p + R_hat ds``); ``[0, m^]`` for a landmark whose Cartesian error ``dm`` is
    independent of the pose (``landmark_init="constant"``: ``rho = dm + m^ phi``)."""
    Hx = np.zeros((len(landmarks), 3, 6))
    if triangulated:
        Hx[:, :, :3] = np.eye(3)
    else:
        Hx[:, :, 3:] = se3.skew(landmarks)
    return Hx


def correct(world_T_imu: np.ndarray, landmarks: np.ndarray, dx: np.ndarray):
    """``X_hat <- exp(dx^) X_hat`` on SE_{K+1}(3): ``T <- exp(dx_pose^) T``, ``m_j <- Exp(dphi) m_j + J_l(dphi) drho_j``."""
    dphi = np.broadcast_to(dx[3:6], (len(landmarks), 3))
    step = se3.exp(np.concatenate([dx[6:].reshape(-1, 3), dphi], axis=1))
    return se3.exp(dx[:6]) @ world_T_imu, se3.transform_points(step, landmarks)


def landmark_covariances(P: np.ndarray, rows: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Cartesian 3x3 covariances of the landmarks at ``rows`` (n, 3): ``J [P_phiphi, P_phij; P_jphi, P_jj] J^T``,
    ``J = [-m^, I]``."""
    n = len(rows)
    J = np.concatenate([-se3.skew(landmarks), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
    idx = np.concatenate([np.broadcast_to(np.arange(3, 6), (n, 3)), rows], axis=1)
    return J @ P[idx[:, :, None], idx[:, None, :]] @ np.swapaxes(J, 1, 2)
