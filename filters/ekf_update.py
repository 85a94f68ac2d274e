"""Update maths of the SE(3) EKF: the stacked stereo Jacobian, the chi-square gate and the Kalman updates.

The joint state is ``x = [dxi; m_1; ...; m_L]`` (``D = 6 + 3L``), the pose perturbed on the right
(``T = mu exp(dxi^)``, ``dxi = [dp; dtheta]``). The stacked Jacobian of ``n`` observations is
``H = [H_pose, H_landmarks]`` (course write-up, "EKF update step"): every 4-row block has the 6 pose
columns and the 3 columns of its own landmark. ``H`` is never formed: :func:`jacobian_product` applies
it to the rows it touches. Pixel noise is ``R = pixel_var I``.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular


def landmark_rows(slots: np.ndarray) -> np.ndarray:
    """State rows (n, 3) of the landmarks in ``slots``: ``6 + 3 slot + [0, 1, 2]``."""
    return 6 + 3 * np.asarray(slots)[:, None] + np.arange(3)


def jacobian_product(X: np.ndarray, H_pose: np.ndarray, H_landmark: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``H X`` for ``X`` (D, c): ``H_pose X[:6] + blockdiag(H_landmark) X[rows]`` -> (k n, c).

    ``H_pose`` (n, k, 6), ``H_landmark`` (n, k, 3) (``k`` rows per observation), ``rows`` (n, 3) from
    :func:`landmark_rows`.
    """
    n, k = H_pose.shape[:2]
    pose_part = H_pose.reshape(k * n, 6) @ X[:6]
    landmark_part = H_landmark @ X[rows.ravel()].reshape(n, 3, -1)
    return pose_part + landmark_part.reshape(k * n, -1)


def transform_pose(P: np.ndarray, A: np.ndarray) -> None:
    """``P <- F P F^T`` in place with ``F = diag(A, I)``: only the pose rows and columns change."""
    P[:6] = A @ P[:6]
    P[:, :6] = P[:, :6] @ A.T


def observation_covariances(P: np.ndarray, H_pose: np.ndarray, H_landmark: np.ndarray, rows: np.ndarray,
                            pixel_var: float) -> np.ndarray:
    """Per-observation innovation covariances ``S_i = H_i P H_i^T + R`` (n, 4, 4) from the pose block,
    the landmark's 3x3 block and their cross block."""
    P_pp = P[:6, :6]
    P_pl = np.moveaxis(P[:6][:, rows], 1, 0)  # (n, 6, 3)
    P_ll = P[rows[:, :, None], rows[:, None, :]]  # (n, 3, 3)
    Hp_T, Hl_T = np.swapaxes(H_pose, 1, 2), np.swapaxes(H_landmark, 1, 2)
    cross = H_pose @ P_pl @ Hl_T
    S = H_pose @ P_pp @ Hp_T + cross + np.swapaxes(cross, 1, 2) + H_landmark @ P_ll @ Hl_T
    return S + pixel_var * np.eye(4)


def mahalanobis(S: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``d2_i = r_i^T S_i^-1 r_i`` for (n, 4, 4) and (n, 4) (batched Cholesky; raises LinAlgError if not PD)."""
    w = np.linalg.solve(np.linalg.cholesky(S), r[..., None])[..., 0]
    return np.einsum("ni,ni->n", w, w)


def joint_update(P: np.ndarray, H_pose: np.ndarray, H_landmark: np.ndarray, rows: np.ndarray, r: np.ndarray,
                 pixel_var: float, joseph: bool = False):
    """One EKF update with all ``n`` observations stacked (course write-up, "EKF update step").

    ``S = H P H^T + R = L L^T``; ``G = L^-1 H P`` and ``w = L^-1 r`` give ``dx = K r = G^T w`` and
    ``P+ = P - K S K^T = P - G^T G`` (``K = P H^T S^-1``, never inverted). ``joseph``:
    ``P+ = (I - K H) P (I - K H)^T + K R K^T``, a sum of PSD terms. Returns ``dx`` (D,), ``P+``
    symmetrised and the NIS ``r^T S^-1 r``. Raises LinAlgError when ``S`` is not PD.

    Rows ``vL`` and ``vR`` have the same model row and iid noise, so their mean (variance ``R/2``)
    carries all their information and their difference none: the update runs on the whitened rows
    ``[uL, uR, (vL + vR)/2]`` -- exactly the 4-row update at (3/4)^2 of the cost -- and the
    difference enters the NIS only, as ``(r_vL - r_vR)^2 / (2 R)``.
    """
    scale = 1.0 / np.sqrt(pixel_var * np.array([1.0, 1.0, 0.5]))
    order = [0, 2, 1]
    Hp, Hl = H_pose[:, order] * scale[:, None], H_landmark[:, order] * scale[:, None]
    rw = np.stack([r[:, 0], r[:, 2], 0.5 * (r[:, 1] + r[:, 3])], axis=1) * scale
    C = jacobian_product(P, Hp, Hl, rows)  # H P, (3n, D)
    S = jacobian_product(C.T, Hp, Hl, rows) + np.eye(len(C))
    L = np.linalg.cholesky(0.5 * (S + S.T))
    Gw = solve_triangular(L, np.column_stack([C, rw.ravel()]), lower=True, check_finite=False)
    G, w = Gw[:, :-1], Gw[:, -1]
    dx = G.T @ w
    if joseph:
        K = solve_triangular(L, G, lower=True, trans="T", check_finite=False).T  # P H^T S^-1 = G^T L^-1 = (L^-T G)^T
        Q = P - K @ C  # (I - K H) P
        P_new = Q - jacobian_product(Q.T, Hp, Hl, rows).T @ K.T + K @ K.T
    else:
        P_new = P - G.T @ G
    nis = float(w @ w) + float(np.sum((r[:, 1] - r[:, 3]) ** 2)) / (2.0 * pixel_var)
    return dx, 0.5 * (P_new + P_new.T), nis


def independent_updates(P: np.ndarray, H_landmark: np.ndarray, r: np.ndarray, pixel_var: float, joseph: bool = False):
    """Batched 3-D landmark updates with the pose held fixed (mapping mode), one per observation.

    ``S_i = H_i P_i H_i^T + R = L_i L_i^T``, ``G_i = L_i^-1 H_i P_i``, ``w_i = L_i^-1 r_i``:
    ``dm_i = G_i^T w_i``, ``P_i+ = P_i - G_i^T G_i`` (Joseph as in :func:`joint_update`). Returns
    ``dm`` (n, 3), ``P+`` (n, 3, 3) and the Mahalanobis distances ``d2_i = w_i^T w_i`` (n,).
    """
    HP = H_landmark @ P  # (n, 4, 3)
    S = HP @ np.swapaxes(H_landmark, 1, 2) + pixel_var * np.eye(4)
    L = np.linalg.cholesky(0.5 * (S + np.swapaxes(S, 1, 2)))
    Gw = np.linalg.solve(L, np.concatenate([HP, r[..., None]], axis=2))
    G, w = Gw[..., :3], Gw[..., 3]
    Gt = np.swapaxes(G, 1, 2)
    dm = (Gt @ w[..., None])[..., 0]
    if joseph:
        K = np.swapaxes(np.linalg.solve(np.swapaxes(L, 1, 2), G), 1, 2)  # (n, 3, 4)
        I_KH = np.eye(3) - K @ H_landmark
        P_new = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + pixel_var * (K @ np.swapaxes(K, 1, 2))
    else:
        P_new = P - Gt @ G
    return dm, 0.5 * (P_new + np.swapaxes(P_new, 1, 2)), np.einsum("ni,ni->n", w, w)


def augment(P: np.ndarray, Hx: np.ndarray, pixel_cov: np.ndarray) -> np.ndarray:
    """Add ``n`` landmarks ``m_j = g(T, z_j)`` to the joint covariance (course write-up, "landmark initialisation").

    With ``Hx_j = dm_j/ddxi`` (n, 3, 6) and the pixel part ``G_j R G_j^T`` (n, 3, 3):
    ``Sigma_{m,x} = Hx Sigma_{pose,x}`` (the cross-covariance with the pose and every landmark) and
    ``Sigma_{m,m} = Hx Sigma_pose Hx^T + blockdiag(G R G^T)``. ``Hx = 0`` gives uncorrelated landmarks.
    """
    D, n = len(P), len(Hx)
    Hs = Hx.reshape(3 * n, 6)
    cross = Hs @ P[:6]  # (3n, D)
    new = (cross[:, :6] @ Hs.T).reshape(n, 3, n, 3)
    new[np.arange(n), :, np.arange(n), :] += pixel_cov
    out = np.empty((D + 3 * n, D + 3 * n))
    out[:D, :D] = P
    out[D:, :D] = cross
    out[:D, D:] = cross.T
    out[D:, D:] = new.reshape(3 * n, 3 * n)
    return out
