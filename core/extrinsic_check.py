"""Extrinsic self-check: does the camera's rotation between frames agree with the gyro?

For each pair of consecutive frames, landmarks seen in both are triangulated in camera k+1 and the
relative pose ``cam_k_T_cam_{k+1}`` is fitted to their pixels in frame k (robust Gauss-Newton PnP). Mapped
into the IMU frame with the extrinsic, ``imu_R = R_ic R_cam R_ic^T``, its rotation vector over
``tau_k`` is an angular rate to compare with ``w_k``. A wrong extrinsic rotation shows up as a low or
negative correlation of the two yaw rates (03.npz: -0.81 without the 180-degree x flip, +0.81 with it). With
fewer than 3 frame pairs sharing ``MIN_POINTS`` landmarks (0020.npz has ~3 features a frame) nothing is judged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vislam.core import se3
from vislam.core.datasets.base import Dataset

MIN_POINTS = 8
MAX_DEPTH = 60.0
MIN_DISPARITY = 2.0
WARN_BELOW = 0.5


@dataclass(frozen=True)
class ExtrinsicCheck:
    frames_used: int
    yaw_rate_correlation: float  # Pearson correlation of stereo and gyro yaw rates
    rate_rms_difference: float  # rad/s, RMS of |w_stereo - w_gyro| over the frames used

    @property
    def judged(self) -> bool:
        return bool(np.isfinite(self.yaw_rate_correlation))

    @property
    def looks_wrong(self) -> bool:
        return self.judged and not self.yaw_rate_correlation >= WARN_BELOW

    def summary(self) -> str:
        if not self.judged:
            return (f"not checked: {self.frames_used} consecutive frame pairs share {MIN_POINTS} landmarks or more "
                    f"(at least 3 needed, with yaw rates that vary)")
        verdict = "WARNING: the extrinsic looks wrong" if self.looks_wrong else "extrinsic agrees with the gyro"
        return (f"stereo-vs-gyro yaw-rate correlation {self.yaw_rate_correlation:+.2f} over {self.frames_used} frame "
                f"pairs, rate RMS difference {self.rate_rms_difference:.4f} rad/s: {verdict}")


def relative_rotation(camera, z_a: np.ndarray, q_b: np.ndarray, iterations: int = 8) -> np.ndarray:
    """``cam_a_R_cam_b`` from points ``q_b`` (N, 3) triangulated in camera b and their pixels ``z_a`` in a.

    Gauss-Newton on the stereo reprojection error with Huber weights (k = 2 px), left perturbation
    ``a_T_b <- exp(dxi^) a_T_b``, ``dp/ddxi = [I, -p^]``; starts from the identity.
    """
    a_T_b = np.eye(4)
    for _ in range(iterations):
        p = se3.transform_points(a_T_b, q_b)
        if np.any(p[:, 2] <= 0.1):
            break
        r = (z_a - camera.project_camera(p)).reshape(-1)
        J = (camera.projection_jacobian(p) @ se3.odot(p)[:, :3, :]).reshape(-1, 6)
        w = np.minimum(1.0, 2.0 / np.maximum(np.abs(r), 1e-12))
        dx = np.linalg.solve(J.T @ (w[:, None] * J) + 1e-9 * np.eye(6), J.T @ (w * r))
        a_T_b = se3.exp(dx) @ a_T_b
        if np.linalg.norm(dx) < 1e-8:
            break
    return a_T_b[:3, :3]


def check_extrinsic(dataset: Dataset, cam_T_imu: np.ndarray | None = None) -> ExtrinsicCheck:
    """Compare stereo-derived and gyro angular rates (``cam_T_imu`` overrides the dataset's, for testing)."""
    camera = dataset.camera
    R_ic = (camera.imu_T_cam if cam_T_imu is None else se3.inverse(cam_T_imu))[:3, :3]
    obs = dataset.observations
    stereo_rates, gyro_rates = [], []
    good = camera.valid(obs.pixels, MIN_DISPARITY, MAX_DEPTH)
    for k in range(dataset.num_frames - 1):
        ids_a, z_a = obs.frame(k)
        ids_b, z_b = obs.frame(k + 1)
        ga, gb = good[obs.frame_ptr[k]:obs.frame_ptr[k + 1]], good[obs.frame_ptr[k + 1]:obs.frame_ptr[k + 2]]
        common, ia, ib = np.intersect1d(ids_a[ga], ids_b[gb], return_indices=True)
        if common.size < MIN_POINTS:
            continue
        R = relative_rotation(camera, z_a[ga][ia], camera.triangulate_camera(z_b[gb][ib]))
        tau = dataset.timestamps[k + 1] - dataset.timestamps[k]
        stereo_rates.append(se3.so3_log(R_ic @ R @ R_ic.T) / tau)
        gyro_rates.append(dataset.velocities[k, 3:])
    if len(stereo_rates) < 3:
        return ExtrinsicCheck(len(stereo_rates), float("nan"), float("nan"))
    s, g = np.array(stereo_rates), np.array(gyro_rates)
    corr = float(np.corrcoef(s[:, 2], g[:, 2])[0, 1]) if np.std(s[:, 2]) > 0 and np.std(g[:, 2]) > 0 else float("nan")
    return ExtrinsicCheck(len(s), corr, float(np.sqrt(np.mean(np.sum((s - g) ** 2, axis=1)))))
