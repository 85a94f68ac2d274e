"""Factor construction shared by the iSAM2 smoother and the batch reference solve.

Keys: ``X(k)`` is the Pose3 ``world_T_imu`` of frame ``k``; ``L(id)`` is the Point3 of landmark ``id``
(the dataset's feature index, the same ids as the EKF).

Noise models are the EKF's, converted once:

- prior on ``X(0)``: ``noise.prior_covariance`` (ours, ``[dp; dtheta]``) reordered by
  :func:`vislam.core.se3.covariance_to_gtsam` into GTSAM's ``[dtheta; dp]``;
- ``BetweenFactorPose3(X(k-1), X(k), Exp(tau u))`` with ``W(tau) = tau diag(process_noise)`` reordered
  the same way. GTSAM's Pose3 retract is right-multiplicative (``T exp(xi)``), like the EKF's
  perturbation ``T = mu exp(dxi^)``, so the reordering is the whole conversion;
- stereo: the EKF treats ``[uL, vL, uR, vR]`` as iid with sigma ``s``. GTSAM measures ``(uL, uR, v)``;
  with ``v = (vL + vR) / 2`` the information-equivalent model is sigmas ``(s, s, s / sqrt(2))``
  (vL and vR have identical Jacobians at a rectified prediction). A *tracked* sighting (one after the
  landmark's first) may have ``uR``'s sigma scaled by ``ISAM2Config.right_sigma_ratio`` (1 by default):
  for trackers that follow each point separately in the right image, whose right tracks drift from
  the stereo match made at the first sighting (`vislam.smoothers.calibration.select_right_sigma_ratio`).
"""

from __future__ import annotations

import re

import gtsam
import numpy as np

from vislam.core import se3
from vislam.core.camera import StereoCamera
from vislam.core.estimation import NoiseModel
from vislam.smoothers.config import ROBUST_KERNELS

_POSE_CHR, _LANDMARK_CHR = "x", "l"
_MIN_TAU = 1e-6  # s; a zero time step would make W singular


def X(k: int) -> int:
    return gtsam.symbol(_POSE_CHR, int(k))


def L(landmark_id: int) -> int:
    return gtsam.symbol(_LANDMARK_CHR, int(landmark_id))


def key_kind(key: int) -> tuple[str, int]:
    """``("x", k)`` or ``("l", id)`` for a key of this graph."""
    s = gtsam.Symbol(key)
    return chr(s.chr()), int(s.index())


_KEY_IN_MESSAGE = re.compile(r"Symbol:\s*([a-zA-Z])(\d+)")


def key_from_error(message: str) -> int | None:
    """The key GTSAM names in an exception ("... near variable 7782220156096217093 (Symbol: l42)")."""
    m = _KEY_IN_MESSAGE.search(message)
    if m:
        return gtsam.symbol(m.group(1), int(m.group(2)))
    m = re.search(r"variable\s*(\d+)", message)
    return int(m.group(1)) if m else None


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=float))


def values_at(estimates: dict[int, np.ndarray], keys) -> gtsam.Values:
    """The ``keys`` of ``estimates`` (4x4 ``world_T_imu`` for an ``X``, the point for an ``L``) as GTSAM values."""
    values = gtsam.Values()
    for key in keys:
        if key_kind(key)[0] == _POSE_CHR:
            values.insert(key, pose3(estimates[key]))
        else:
            values.insert(key, np.asarray(estimates[key], dtype=float))
    return values


def estimates_of(values: gtsam.Values) -> dict[int, np.ndarray]:
    """Every key of ``values`` as in `values_at`."""
    return {key: values.atPose3(key).matrix() if key_kind(key)[0] == _POSE_CHR else values.atPoint3(key)
            for key in values.keys()}


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A GTSAM Gaussian for ``cov`` (already in GTSAM order); diagonal when it is diagonal."""
    cov = np.asarray(cov, dtype=float)
    if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
        return gtsam.noiseModel.Diagonal.Variances(np.diag(cov).copy())
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def calibration(camera: StereoCamera) -> gtsam.Cal3_S2Stereo:
    return gtsam.Cal3_S2Stereo(camera.fsu, camera.fsv, 0.0, camera.cu, camera.cv, camera.baseline)


STEREO_SIGMA_RATIOS = np.array([1.0, 1.0, 1.0 / np.sqrt(2.0)])  # (uL, uR, v) sigmas / pixel_sigma (module docstring)


def stereo_noise(pixel_sigma: float, robust_k: float | None, kernel: str = "huber",
                 right_sigma_ratio: float = 1.0) -> gtsam.noiseModel.Base:
    """Sigmas ``(s, r s, s/sqrt(2))`` on ``(uL, uR, v)`` (``r``: ``right_sigma_ratio``); the robust
    ``kernel`` (`ISAM2Config.robust_kernel`) with threshold ``robust_k`` on the whitened residual, unless
    ``robust_k`` is None."""
    base = gtsam.noiseModel.Diagonal.Sigmas(float(pixel_sigma) * STEREO_SIGMA_RATIOS * np.array([1.0, right_sigma_ratio, 1.0]))
    if robust_k is None:
        return base
    return gtsam.noiseModel.Robust.Create(ROBUST_KERNELS[kernel].Create(float(robust_k)), base)


def stereo_points(z: np.ndarray) -> list[gtsam.StereoPoint2]:
    """``[uL, vL, uR, vR] -> StereoPoint2(uL, uR, v)`` with ``v = (vL + vR) / 2``, for each row of ``z`` (n, 4)."""
    return [gtsam.StereoPoint2(uL, uR, 0.5 * (vL + vR)) for uL, vL, uR, vR in np.asarray(z, dtype=float).reshape(-1, 4).tolist()]


def prior_factor(world_T_imu: np.ndarray, noise: NoiseModel, k: int = 0, sigma=None) -> gtsam.NonlinearFactor:
    """The prior on pose ``k`` (frame 0, or where a restarted window begins) with ``noise.prior_covariance``,
    or with standard deviations ``sigma`` (6,) ``[dp; dtheta]`` (m, rad) instead."""
    cov = noise.prior_covariance if sigma is None else np.diag(np.square(sigma))
    return gtsam.PriorFactorPose3(X(k), pose3(world_T_imu), gaussian(se3.covariance_to_gtsam(cov)))


def between_factor(k: int, u: np.ndarray, tau: float, noise: NoiseModel) -> gtsam.NonlinearFactor:
    """``X(k-1) -> X(k)``: measurement ``Exp(tau u)`` (the EKF's `motion_increment`, as GTSAM's ``Pose3.Expmap``
    of the reordered twist), covariance the EKF's ``W(tau)`` in GTSAM order."""
    measured = gtsam.Pose3.Expmap(se3.to_gtsam_tangent(float(tau) * np.asarray(u, dtype=float)))
    W = noise.W(max(float(tau), _MIN_TAU))
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), measured, gaussian(se3.covariance_to_gtsam(W)))


def landmark_priors(k: int, landmark_ids, z: np.ndarray, camera: StereoCamera, pixel_sigma: float,
                    scale: float) -> list[gtsam.NonlinearFactor]:
    """For each new landmark, a weak copy of its first sighting ``z`` (n, 4) in frame ``k``: a
    ``BearingRangeFactor3D(X(k), L(id))`` at the stereo point ``p`` in the IMU frame, with ``scale^2`` times
    its pixel-noise covariance ``C`` mapped to (bearing, range): ``J C J^T``, ``J = [B^T (I - u u^T) / r; u^T]``
    (``u = p / r``, ``B`` the bearing's tangent basis). A relative factor: it adds no information about
    the global transform, and defines the point wherever the stereo factor cannot (behind the camera)."""
    p, C, _ = camera.triangulate(np.eye(4), np.asarray(z, dtype=float).reshape(-1, 4), pixel_sigma**2)
    r = np.linalg.norm(p, axis=1)
    u = p / r[:, None]
    bearings = [gtsam.Unit3(p_j) for p_j in p]
    B = np.array([b.basis() for b in bearings]).reshape(-1, 3, 2)
    J = np.concatenate([np.swapaxes(B, 1, 2) @ (np.eye(3) - u[:, :, None] * u[:, None, :]) / r[:, None, None], u[:, None]], axis=1)
    cov = scale**2 * J @ C @ np.swapaxes(J, 1, 2)
    return [gtsam.BearingRangeFactor3D(X(k), L(int(lid)), bearing, float(r_j), gaussian(cov_j))
            for lid, bearing, r_j, cov_j in zip(landmark_ids, bearings, r, cov)]


class StereoFactory:
    """Builds ``GenericStereoFactor3D`` for one camera: a landmark's first sighting with the stereo noise
    model, its tracked sightings with ``uR``'s sigma times ``right_sigma_ratio`` (module docstring)."""

    def __init__(self, camera: StereoCamera, pixel_sigma: float, robust_k: float | None, kernel: str = "huber",
                 right_sigma_ratio: float = 1.0):
        self.K = calibration(camera)
        self.body_P_sensor = pose3(camera.imu_T_cam)
        self.model = stereo_noise(pixel_sigma, robust_k, kernel)
        self.tracked_model = self.model if right_sigma_ratio == 1.0 else stereo_noise(pixel_sigma, robust_k, kernel, right_sigma_ratio)

    def __call__(self, k: int, landmark_id: int, z: np.ndarray, tracked: bool = False) -> gtsam.GenericStereoFactor3D:
        return self.of_sightings([k], [landmark_id], z, [tracked])[0]

    def of_sightings(self, frames, landmark_ids, z: np.ndarray, tracked=None) -> list[gtsam.GenericStereoFactor3D]:
        """The factors of the sightings ``z`` (n, 4) of ``landmark_ids`` (n) from the poses of ``frames`` (n);
        ``tracked`` (n,) bool, or one bool for all, marks sightings after a landmark's first (default: none)."""
        flags = np.broadcast_to(np.asarray(False if tracked is None else tracked, dtype=bool), (len(landmark_ids),))
        return [gtsam.GenericStereoFactor3D(point, self.tracked_model if t else self.model, X(k), L(lid), self.K,
                                            self.body_P_sensor)
                for k, lid, point, t in zip(frames, landmark_ids, stereo_points(z), flags)]


def solve_batch(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, method: str = "lm",
                max_iterations: int = 100, relative_error_tol: float = 1e-10,
                absolute_error_tol: float = 1e-10) -> gtsam.Values:
    """Levenberg-Marquardt with diagonal damping (plain LM stalls with Huber factors) or Dogleg."""
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setDiagonalDamping(True)
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(relative_error_tol)
        params.setAbsoluteErrorTol(absolute_error_tol)
        return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    if method == "dogleg":
        params = gtsam.DoglegParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(relative_error_tol)
        params.setAbsoluteErrorTol(absolute_error_tol)
        return gtsam.DoglegOptimizer(graph, initial, params).optimize()
    raise ValueError(f"unknown batch method {method!r} (expected 'lm' or 'dogleg')")
