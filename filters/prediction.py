"""IMU-velocity prediction on SE(3) (course write-up, "EKF prediction step").

``mu_{k+1} = mu_k exp(tau u^)`` and, for the right perturbation ``T = mu exp(dxi^)``,
``Sigma_{k+1} = A Sigma_k A^T + W`` with ``A = exp(-tau ad(u)) = Ad(exp(tau u^)^-1)``.
"""

from __future__ import annotations

import numpy as np

from vislam.core import se3
from vislam.core.estimation import Estimate, Frame, NoiseModel, motion_increment


def motion(mu: np.ndarray, u: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """The predicted mean and the 6x6 state-transition Jacobian ``A``."""
    step = motion_increment(u, tau)
    return mu @ step, se3.adjoint(se3.inverse(step))


class DeadReckoning:
    """Prediction only: integrates the velocities and propagates the 6x6 pose covariance."""

    def __init__(self, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel()):
        self.noise = noise
        self.mu = np.asarray(world_T_imu0, dtype=float).copy()
        self.cov = noise.prior_covariance
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray] = []

    def process(self, frame: Frame) -> None:
        if frame.k > 0:
            self.mu, A = motion(self.mu, self.noise.corrected(frame.u), frame.tau)
            self.cov = A @ self.cov @ A.T + self.noise.W(frame.tau)
        self._poses.append(self.mu.copy())
        self._covs.append(self.cov.copy())

    def result(self) -> Estimate:
        return Estimate(world_T_imu=np.array(self._poses), landmark_ids=np.zeros(0, dtype=np.int64),
                        landmarks=np.zeros((0, 3)), pose_cov=np.array(self._covs))
