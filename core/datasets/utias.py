"""The upstream drives (Clement, Peretroukhin, Lambert and Kelly, CRV 2015; ``*_sync_KLT.mat``).

Stereo pixels ``y_k_j`` (4, T, M), frames first; image times ``t`` (1, T); the vehicle's velocities
``v_vk_vk_i``, ``w_vk_vk_i`` (3, N >= T) (x forward, y left, z up) for the whole drive, of which frame k's
are column k. ``v_vk_vk_i`` is the GPS/INS unit's ``vf vl vu``, which KITTI's devkit gives parallel and
perpendicular to the earth's surface (a level frame turned with the heading); it is read as a body
velocity, like every layout's (docs/datasets.md measures the difference); intrinsics ``fu fv cu cv b``;
the extrinsic ``C_c_v`` (vehicle to camera rotation) and ``rho_v_c_v`` (the camera's position in the
vehicle frame, Barfoot's ``rho_v^{cv}``: the paper's MSCKF sets ``camera.p_C_I = rho_v_c_v``, "camera
position in IMU frame"), so that
``cam_T_imu = [C_c_v, -C_c_v rho_v_c_v]``. Read as ``[C_c_v, rho_v_c_v]``, as the course files that
derive from it store their ``cam_T_imu``, it would put KITTI's left camera 0.73 m behind and 1.08 m
left of the GPS/INS unit instead of 1.08 m ahead, 0.31 m right and 0.73 m above it (KITTI's
calibration: the camera ~0.27 m ahead of the Velodyne, the unit 0.81 m behind and 0.80 m below it),
a lever arm off by 2.5 m that the vision feels in every turn. Where the file has them, the truth
``r_i_vk_i`` (the vehicle's position) and ``theta_vk_i`` (its orientation, ``world_R_vehicle =
exp(theta^)``), relative to the first frame, for scoring only.
"""

from __future__ import annotations

import numpy as np

from vislam.core import se3
from vislam.core.datasets.base import Dataset, DatasetError, build, camera_from_K, check_rigid, require_shape, time_vector

RELEASE = "upstream (CRV 2015)"
SIGNATURE = frozenset({"y_k_j", "t", "v_vk_vk_i", "w_vk_vk_i", "fu", "fv", "cu", "cv", "b", "C_c_v", "rho_v_c_v"})
TRUTH_KEYS = ("r_i_vk_i", "theta_vk_i")
# The paper's published figures (utiasSTARS/msckf-swf-comparison, ``KITTI Trials/SWF_*.mat``), by drive:
# translational ARMSE (m) over frames 0..kEnd (all but the last 10) of its IMU-only dead reckoning and of
# its monocular sliding-window filter (window 10). Reference values for reports, never used to estimate.
PUBLISHED_ARMSE = {
    "2011_09_26_drive_0001_sync_KLT": {"frames": 98, "imu_only": 0.689, "swf": 0.339},
    "2011_09_26_drive_0036_sync_KLT": {"frames": 240, "imu_only": 0.527, "swf": 0.384},
    "2011_09_26_drive_0095_sync_KLT": {"frames": 140, "imu_only": 1.050, "swf": 0.727},
}


def _first_columns(source, key: str, T: int) -> np.ndarray:
    """The first ``T`` columns of a (3, N >= T) array, as (T, 3)."""
    array = require_shape(key, source.get(key), (3, None))
    if array.shape[1] < T:
        raise DatasetError(f"'{key}' has {array.shape[1]} columns, fewer than the {T} tracked frames")
    return array[:, :T].T


def _scalar(source, key: str) -> float:
    return float(require_shape(key, np.asarray(source.get(key)).reshape(-1), (1,))[0])


def load(source) -> Dataset:
    (_, M, T), obs = source.features()
    rotation = require_shape("C_c_v", source.get("C_c_v"), (3, 3))
    position = require_shape("rho_v_c_v", np.asarray(source.get("rho_v_c_v")).reshape(-1), (3,))
    cam_T_imu = np.eye(4)
    cam_T_imu[:3, :3], cam_T_imu[:3, 3] = rotation, -rotation @ position
    fu, fv, cu, cv = (_scalar(source, key) for key in ("fu", "fv", "cu", "cv"))
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    camera = camera_from_K("fu/fv/cu/cv", K, _scalar(source, "b"), check_rigid("C_c_v/rho_v_c_v", cam_T_imu))
    gt = None
    if all(key in source.keys for key in TRUTH_KEYS):
        gt = np.tile(np.eye(4), (T, 1, 1))
        gt[:, :3, :3] = se3.so3_exp(_first_columns(source, "theta_vk_i", T))
        gt[:, :3, 3] = _first_columns(source, "r_i_vk_i", T)
    return build(source.path.stem, RELEASE, time_vector("t", source.get("t"), T), _first_columns(source, "v_vk_vk_i", T),
                 _first_columns(source, "w_vk_vk_i", T), camera, obs, M, gt)
