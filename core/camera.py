"""Rectified stereo camera: projection ``z = M pi(cam_T_imu world_T_imu^-1 m_world)``, its Jacobians, triangulation.

``z = [uL, vL, uR, vR]``; ``M = [[fsu,0,cu,0],[0,fsv,cv,0],[fsu,0,cu,-fsu b],[0,fsv,cv,0]]`` applied
to the homogeneous projection ``pi(p_cam) = p_cam / z_cam`` of a point in the left optical frame
(course write-up, "Visual-Inertial SLAM"). Points carry their frame: ``m_world``, ``p_imu``, ``p_cam``.
The pose ``T = world_T_imu`` is perturbed on the right, ``T = mu exp(dxi^)``, ``dxi = [dp; dtheta]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vislam.core import se3


@dataclass(frozen=True)
class StereoCamera:
    """Intrinsics of the rectified left camera, baseline [m] and the IMU -> left optical extrinsic."""

    fsu: float
    fsv: float
    cu: float
    cv: float
    baseline: float
    cam_T_imu: np.ndarray  # 4x4, maps IMU-frame points into the left optical frame

    @property
    def imu_T_cam(self) -> np.ndarray:
        return se3.inverse(self.cam_T_imu)

    @property
    def M(self) -> np.ndarray:
        f, g, cu, cv, b = self.fsu, self.fsv, self.cu, self.cv, self.baseline
        return np.array([[f, 0, cu, 0], [0, g, cv, 0], [f, 0, cu, -f * b], [0, g, cv, 0]], dtype=float)

    # --- projection -------------------------------------------------------------------------

    def project_camera(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixels ``M pi([p_cam; 1])`` of points (..., 3) in the left optical frame -> (..., 4)."""
        p_cam = np.asarray(p_cam, dtype=float)
        z = p_cam[..., 2]
        x, y = p_cam[..., 0] / z, p_cam[..., 1] / z
        uL = self.fsu * x + self.cu
        v = self.fsv * y + self.cv
        return np.stack([uL, v, uL - self.fsu * self.baseline / z, v], axis=-1)

    def world_to_camera(self, world_T_imu: np.ndarray, m_world: np.ndarray) -> np.ndarray:
        """``p_cam = cam_T_imu world_T_imu^-1 m_world``: points (..., 3) in the left optical frame."""
        cam_T_world = self.cam_T_imu @ se3.inverse(world_T_imu)
        return se3.transform_points(cam_T_world, m_world)

    def project(self, world_T_imu: np.ndarray, m_world: np.ndarray) -> np.ndarray:
        """``z = M pi(cam_T_imu world_T_imu^-1 m_world)`` for landmarks (..., 3) seen from one pose -> (..., 4)."""
        return self.project_camera(self.world_to_camera(world_T_imu, m_world))

    def projection_jacobian(self, p_cam: np.ndarray) -> np.ndarray:
        """``dz/dp_cam = M dpi/dp_cam`` restricted to the 3 point coordinates: (..., 3) -> (..., 4, 3)."""
        p_cam = np.asarray(p_cam, dtype=float)
        x, y, z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
        iz, iz2 = 1.0 / z, 1.0 / (z * z)
        J = np.zeros(p_cam.shape[:-1] + (4, 3))
        J[..., 0, 0] = self.fsu * iz
        J[..., 0, 2] = -self.fsu * x * iz2
        J[..., 1, 1] = self.fsv * iz
        J[..., 1, 2] = -self.fsv * y * iz2
        J[..., 2, 0] = self.fsu * iz
        J[..., 2, 2] = -self.fsu * (x - self.baseline) * iz2
        J[..., 3, :] = J[..., 1, :]
        return J

    def jacobians(self, world_T_imu: np.ndarray, m_world: np.ndarray):
        """Predicted pixels and Jacobians for landmarks (N, 3) seen from one pose.

        Returns ``z`` (N, 4), ``H_pose = dz/ddxi`` (N, 4, 6) for ``T = mu exp(dxi^)`` and
        ``H_landmark = dz/dm_world`` (N, 4, 3). With ``p_imu = world_T_imu^-1 m_world``:
        ``dp_cam/ddxi = -[cam_R_imu, 0] p_imu_odot = -cam_R_imu [I, -p_imu^]`` and
        ``dp_cam/dm_world = cam_R_imu world_R_imu^T``.
        """
        m_world = np.atleast_2d(m_world)
        imu_T_world = se3.inverse(world_T_imu)
        p_imu = se3.transform_points(imu_T_world, m_world)
        p_cam = se3.transform_points(self.cam_T_imu, p_imu)
        dz_dp_imu = self.projection_jacobian(p_cam) @ self.cam_T_imu[:3, :3]
        H_pose = np.concatenate([-dz_dp_imu, dz_dp_imu @ se3.skew(p_imu)], axis=-1)
        H_landmark = dz_dp_imu @ imu_T_world[:3, :3]
        return self.project_camera(p_cam), H_pose, H_landmark

    # --- triangulation ----------------------------------------------------------------------

    def disparity(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z)[..., 0] - np.asarray(z)[..., 2]

    def triangulate_camera(self, z: np.ndarray) -> np.ndarray:
        """Point (..., 3) in the left optical frame from ``[uL, vL, uR, vR]``; ``v`` is the mean of vL, vR.

        ``depth = fsu b / (uL - uR)``, ``x = (uL - cu) depth / fsu``, ``y = (v - cv) depth / fsv``.
        Callers gate on positive disparity first (see :meth:`valid`).
        """
        z = np.asarray(z, dtype=float)
        depth = self.fsu * self.baseline / self.disparity(z)
        v = 0.5 * (z[..., 1] + z[..., 3])
        return np.stack([(z[..., 0] - self.cu) * depth / self.fsu, (v - self.cv) * depth / self.fsv, depth], -1)

    def triangulation_jacobian(self, z: np.ndarray) -> np.ndarray:
        """``dp_cam / dz`` (..., 3, 4) of :meth:`triangulate_camera`."""
        z = np.asarray(z, dtype=float)
        d = self.disparity(z)
        fb = self.fsu * self.baseline
        depth = fb / d
        dd_duL, dd_duR = -fb / d**2, fb / d**2  # d depth / d uL, d uR
        x_over = (z[..., 0] - self.cu) / self.fsu
        y_over = (0.5 * (z[..., 1] + z[..., 3]) - self.cv) / self.fsv
        J = np.zeros(z.shape[:-1] + (3, 4))
        J[..., 0, 0] = x_over * dd_duL + depth / self.fsu
        J[..., 0, 2] = x_over * dd_duR
        J[..., 1, 0] = y_over * dd_duL
        J[..., 1, 2] = y_over * dd_duR
        J[..., 1, 1] = J[..., 1, 3] = 0.5 * depth / self.fsv
        J[..., 2, 0] = dd_duL
        J[..., 2, 2] = dd_duR
        return J

    def triangulate(self, world_T_imu: np.ndarray, z: np.ndarray, pixel_var: float, pose_cov: np.ndarray | None = None,
                    unscented: bool = False):
        """World points (N, 3) from pixels (N, 4) seen at ``world_T_imu``, and their covariances.

        ``m_world = world_T_imu imu_T_cam p_cam(z)``; ``Sigma_m = J Sigma_z J^T (+ Hx Sigma_T Hx^T)`` with
        ``J = world_R_cam dp_cam/dz`` and, when ``pose_cov`` (6x6, right perturbation) is given,
        ``Hx = dm_world/ddxi = world_R_imu [I, -p_imu^]`` for ``p_imu = imu_T_cam p_cam``. Returns
        ``m_world`` (N, 3), ``Sigma_m`` (N, 3, 3) and ``Hx`` (N, 3, 6) (the cross-covariance with the
        pose is ``Hx Sigma_T``). With ``unscented``, ``p_cam`` and its covariance are the moments of
        :meth:`unscented_triangulation` instead of the linearisation's.
        """
        z = np.atleast_2d(z)
        world_R_cam = world_T_imu[:3, :3] @ self.imu_T_cam[:3, :3]
        if unscented:
            p_cam, cov_cam = self.unscented_triangulation(z, pixel_var)
            cov = world_R_cam @ cov_cam @ world_R_cam.T
        else:
            p_cam = self.triangulate_camera(z)
            J = np.einsum("ij,njk->nik", world_R_cam, self.triangulation_jacobian(z))
            cov = pixel_var * J @ np.swapaxes(J, -1, -2)
        p_imu = se3.transform_points(self.imu_T_cam, p_cam)
        m_world = se3.transform_points(world_T_imu, p_imu)
        Hx = np.einsum("ij,njk->nik", world_T_imu[:3, :3], se3.odot(p_imu)[:, :3, :])
        if pose_cov is not None:
            cov = cov + Hx @ pose_cov @ np.swapaxes(Hx, -1, -2)
        return m_world, cov, Hx

    def unscented_triangulation(self, z: np.ndarray, pixel_var: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean (N, 3) and covariance (N, 3, 3) in the left optical frame of the point triangulated from
        pixels ``z`` (N, 4) with iid noise ``pixel_var``, by the unscented transform (Julier & Uhlmann,
        "Unscented filtering and nonlinear estimation", Proc. IEEE 2004): the 2n = 8 sigma points
        ``z +- sqrt(n pixel_var) e_i`` with weights ``1 / 2n`` (kappa = 0), mapped by
        :meth:`triangulate_camera`. The depth ``fsu b / d`` is convex in the disparity: where the
        disparity's noise is a sizeable share of it (far points), the linearisation's mean is short of the
        points the pixels admit and its covariance too small, while these moments keep the second-order
        terms. Where a sigma point has no positive disparity (``d <= sqrt(n pixel_var)``) its depth is not
        defined: those rows keep the linearisation's moments."""
        z = np.atleast_2d(np.asarray(z, dtype=float))
        n = z.shape[-1]
        spread = np.sqrt(n * pixel_var)
        sigma = np.concatenate([z[None] + spread * np.eye(n)[:, None], z[None] - spread * np.eye(n)[:, None]])  # (2n, N, 4)
        points = self.triangulate_camera(sigma)
        mean = points.mean(axis=0)
        d = points - mean
        cov = np.einsum("kni,knj->nij", d, d) / (2 * n)
        linear = ~(self.disparity(z) > spread)
        if np.any(linear):
            J = self.triangulation_jacobian(z[linear])
            mean[linear], cov[linear] = self.triangulate_camera(z[linear]), pixel_var * J @ np.swapaxes(J, -1, -2)
        return mean, cov

    def triangulate_views(self, world_T_imus: np.ndarray, z: np.ndarray, m0: np.ndarray, iterations: int = 10) -> np.ndarray:
        """Gauss-Newton point (3,) of one landmark from its sightings ``z`` (n, 4) at poses (n, 4, 4), from ``m0``.

        Minimises ``sum_j |z_j - project(T_j, m)|^2`` (iid pixel noise, the smoother's cost for one point
        with the poses held): ``m <- m + (sum_j H_j^T H_j)^-1 sum_j H_j^T r_j``, ``H_j = dz/dm_world``
        (:meth:`jacobians`). Returns ``m0`` if the normal equations are singular or an iterate leaves
        the front of a camera.
        """
        m = np.asarray(m0, dtype=float).copy()
        for _ in range(iterations):
            A, b = np.zeros((3, 3)), np.zeros(3)
            for world_T_imu, zj in zip(world_T_imus, np.atleast_2d(z)):
                if self.world_to_camera(world_T_imu, m)[2] <= 0:
                    return np.asarray(m0, dtype=float).copy()
                z_hat, _, H = self.jacobians(world_T_imu, m[None])
                A += H[0].T @ H[0]
                b += H[0].T @ (zj - z_hat[0])
            try:
                step = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                return np.asarray(m0, dtype=float).copy()
            m += step
            if np.linalg.norm(step) <= 1e-9 * (1.0 + np.linalg.norm(m)):
                break
        return m

    def depth(self, z: np.ndarray) -> np.ndarray:
        """Triangulated depth ``fsu b / (uL - uR)`` [m]; ``inf`` where the disparity is not positive."""
        d = self.disparity(z)
        return np.where(d > 0, self.fsu * self.baseline / np.where(d > 0, d, 1.0), np.inf)

    def valid(self, z: np.ndarray, min_disparity: float, max_depth: float) -> np.ndarray:
        """Observation gate: disparity above ``min_disparity`` px and depth at most ``max_depth`` m."""
        return (self.disparity(z) > min_disparity) & (self.depth(z) <= max_depth)
