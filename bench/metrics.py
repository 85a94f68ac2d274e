"""Trajectory, map and consistency metrics.

- ATE: translation RMSE after aligning the estimate to the reference, by SE(3) (Umeyama 1991,
  no scale) or by position + yaw (4-DoF, the VIO convention: Zhang & Scaramuzza, IROS 2018).
- RPE: consecutive pairs of reference poses one travelled-distance ``delta`` apart (as evo's
  ``filter_pairs_by_path``); error ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``, translation RMSE.
- Rotation errors ``arccos((tr(R^T R') - 1) / 2)``, vectorised.
- EKF vs smoother ``d2 = e^T P^-1 e`` with ``e = log(T_sm^-1 T_ekf)`` in ``[dp; dtheta]`` (the
  EKF's right-perturbation error), and per landmark with ``e = m_ekf - m_sm``.
"""

from __future__ import annotations

import numpy as np

from core import se3


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R, t`` minimising ``sum |dst_i - (R src_i + t)|^2`` for points (N, 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s) / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    return R, mu_d - R @ mu_s


def align_yaw(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R = Rz(yaw), t`` minimising ``sum |dst_i - (R src_i + t)|^2``: the 4-DoF alignment."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    yaw = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, mu_d - R @ mu_s


def aligned(est: np.ndarray, ref: np.ndarray, alignment: str) -> np.ndarray:
    """The estimate poses (T, 4, 4) moved onto the reference by ``"se3"``, ``"4dof"`` or ``"none"``."""
    if alignment == "none":
        return est
    R, t = (umeyama if alignment == "se3" else align_yaw)(est[:, :3, 3], ref[:, :3, 3])
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = R, t
    return G @ est


def ate(est: np.ndarray, ref: np.ndarray, alignment: str = "se3") -> float:
    """Translation RMSE (m) after alignment."""
    e = aligned(est, ref, alignment)[:, :3, 3] - ref[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def rotation_errors(R_est: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Angles (rad) of ``R_est^T R_ref``, (..., 3, 3) -> (...)."""
    return se3.rotation_angle(np.swapaxes(R_est, -1, -2) @ R_ref)


def path_pairs(ref: np.ndarray, delta: float) -> list[tuple[int, int]]:
    """Consecutive index pairs whose travelled distance along ``ref`` first reaches ``delta`` (m)."""
    step = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    ids, path = [0], 0.0
    for i, d in enumerate(step, start=1):
        path += float(d)
        if path >= delta:
            ids.append(i)
            path = 0.0
    return list(zip(ids, ids[1:]))


def rpe(est: np.ndarray, ref: np.ndarray, delta: float) -> float | None:
    """Translation RMSE (m) of relative poses over ``delta`` metres of the reference path."""
    pairs = path_pairs(ref, delta)
    if not pairs:
        return None
    i, j = np.array(pairs).T
    E = se3.inverse(se3.inverse(ref[i]) @ ref[j]) @ (se3.inverse(est[i]) @ est[j])
    return float(np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=1))))


def travelled(poses: np.ndarray) -> np.ndarray:
    """Cumulative travelled distance (T,) along the positions."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])


def rpe_delta(ref: np.ndarray) -> float:
    """The RPE segment: a tenth of the path, at least 1 m (KITTI's 100-800 m exceed our drives)."""
    return max(1.0, float(travelled(ref)[-1]) / 10.0)


def pose_d2(est: np.ndarray, cov: np.ndarray, other: np.ndarray) -> np.ndarray:
    """``d2_k = e_k^T P_k^-1 e_k`` with ``e_k = log(other_k^-1 est_k)``; (T,)."""
    e = se3.log(se3.inverse(other) @ est)
    return np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])


def landmark_d2(m: np.ndarray, cov: np.ndarray, other: np.ndarray) -> np.ndarray:
    e = m - other
    return np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])


def common_landmarks(ids_a: np.ndarray, ids_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ids present in both and their row indices in each."""
    return np.intersect1d(ids_a, ids_b, return_indices=True)


def chi2_quantile(p: float, dof: float) -> float:
    """Chi-square quantile by Wilson-Hilferty (1931): ``k (1 - 2/(9k) + z sqrt(2/(9k)))^3``.

    Within 0.3% of the exact value for dof >= 3 at the 1-99% levels used here.
    """
    z = normal_quantile(p)
    c = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - c + z * np.sqrt(c)) ** 3)


def normal_quantile(p: float) -> float:
    """Standard normal quantile (Acklam's rational approximation, relative error < 1.2e-9)."""
    a = [-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02, 1.383577518672690e02,
         -3.066479806614716e01, 2.506628277459239e00]
    b = [-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02, 6.680131188771972e01,
         -1.328068155288572e01]
    c = [-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00, -2.549732539343734e00,
         4.374664141464968e00, 2.938163982698783e00]
    d = [7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00]
    if p < 0.02425:
        q = np.sqrt(-2 * np.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    if p > 1 - 0.02425:
        return -normal_quantile(1 - p)
    q = p - 0.5
    r = q * q
    return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)


def anees_bounds(dof: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the average NEES of ``runs`` runs: ``chi2(N dof) quantiles / N``."""
    a = (1.0 - level) / 2.0
    return chi2_quantile(a, dof * runs) / runs, chi2_quantile(1 - a, dof * runs) / runs
