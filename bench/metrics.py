"""Trajectory, map and consistency metrics.

- ARMSE: the mean over frames of the per-frame RMS (over x, y, z) position error, unaligned
  (Clement et al., CRV 2015), the metric of the upstream drives' published figures.
- ATE: translation RMSE after aligning the estimate to the reference, by SE(3) (Umeyama 1991,
  no scale) or by position + yaw (4-DoF, the VIO convention: Zhang & Scaramuzza, IROS 2018).
- RPE: consecutive pairs of reference poses one travelled-distance ``delta`` apart (as evo's
  ``filter_pairs_by_path``); error ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``, translation RMSE.
- Rotation errors ``arccos((tr(R^T R') - 1) / 2)``, vectorised.
- EKF vs smoother ``d2 = e^T P^-1 e`` with ``e = log(T_sm^-1 T_ekf)`` in ``[dp; dtheta]`` (the
  EKF's right-perturbation error), and per landmark with ``e = m_ekf - m_sm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vislam.core import se3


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


def armse(est: np.ndarray, ref: np.ndarray) -> float:
    """Translational ARMSE (m), the metric of Clement et al. (CRV 2015): the mean over frames of
    ``sqrt(mean over x, y, z of e^2)``, ``e`` the position error without any alignment (estimate and
    reference start at the same pose)."""
    e = est[:, :3, 3] - ref[:, :3, 3]
    return float(np.mean(np.sqrt(np.mean(e**2, axis=1))))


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


@dataclass(frozen=True)
class Differences:
    """The EKF against the smoother's online estimate, per pose and per common landmark."""

    pose_d2: np.ndarray  # (T,) e^T P_ekf^-1 e, e = log(T_sm^-1 T_ekf)
    position: np.ndarray  # (T,) |p_ekf - p_sm|, m
    landmark_ids: np.ndarray  # (L,) ids both have
    landmark_distance: np.ndarray  # (L,) |m_ekf - m_sm|, m
    landmark_d2: np.ndarray  # (L,) with the EKF's 3x3 covariance


def ekf_vs_smoother(ekf, smoother) -> Differences:
    """`Differences` of two `vislam.core.estimation.Estimate` on the same frames; the d2 are NaN where the
    first has no pose (or landmark) covariances."""
    common, ie, js = common_landmarks(ekf.landmark_ids, smoother.landmark_ids)
    return Differences(
        pose_d2=(np.full(len(ekf.world_T_imu), np.nan) if ekf.pose_cov is None
                 else pose_d2(ekf.world_T_imu, ekf.pose_cov, smoother.world_T_imu)),
        position=np.linalg.norm(ekf.world_T_imu[:, :3, 3] - smoother.world_T_imu[:, :3, 3], axis=1),
        landmark_ids=common,
        landmark_distance=np.linalg.norm(ekf.landmarks[ie] - smoother.landmarks[js], axis=1),
        landmark_d2=(np.full(common.size, np.nan) if ekf.landmark_cov is None
                     else landmark_d2(ekf.landmarks[ie], ekf.landmark_cov[ie], smoother.landmarks[js])),
    )


def truth_metrics(dataset, est) -> dict:
    """ATE (4-DoF and SE(3)), the paper's ARMSE (unaligned; over ``armse_frames`` frames), RPE, and where the truth covers frame 0 (so that it shares the estimate's
    world, the IMU at frame 0) the median rotation error, the mean pose NEES and the landmark error, of
    an `Estimate` against a `Dataset`'s ground truth, on the frames the truth covers. Truth starting
    later is compared with both sides anchored at its first frame."""
    ref, at = dataset.gt_world_T_imu, dataset.gt_frames
    poses = est.world_T_imu[at]
    smoothed = None if est.smoothed_world_T_imu is None else est.smoothed_world_T_imu[at]
    shared_world = at[0] == 0
    if not shared_world:
        ref = se3.inverse(ref[0]) @ ref
        poses = se3.inverse(poses[0]) @ poses
        smoothed = None if smoothed is None else se3.inverse(smoothed[0]) @ smoothed
    out = {
        "ate_m": ate(poses, ref, "4dof"),
        "ate_se3_m": ate(poses, ref, "se3"),
        "armse_m": armse(poses, ref), "armse_frames": int(len(at)),
        "rpe_m": rpe(poses, ref, rpe_delta(ref)),
    }
    if smoothed is not None:
        out["ate_smoothed_m"] = ate(smoothed, ref, "4dof")
    if not shared_world:
        return out
    out["rotation_error_deg_median"] = float(np.degrees(np.median(rotation_errors(poses[:, :3, :3], ref[:, :3, :3]))))
    if est.pose_cov is not None and dataset.gt_kind == "ground truth":
        has = np.all(np.isfinite(est.pose_cov[at]), axis=(1, 2))  # a smoother samples some frames only
        if has.any():
            out["nees_mean"] = float(np.mean(pose_d2(poses[has], est.pose_cov[at][has], ref[has])))
    if dataset.gt_landmarks is not None and len(est.landmark_ids):
        err = np.linalg.norm(est.landmarks - dataset.gt_landmarks[est.landmark_ids], axis=1)
        out["landmark_error_median_m"] = float(np.median(err))
    return out
