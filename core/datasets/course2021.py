"""2021-24 releases (03, 10): ``imu_T_cam`` maps the optical camera into an IMU frame that is rotated
180 deg about x from the frame of the velocities, so the extrinsic used is ``diag(1,-1,-1,1) @ imu_T_cam``.

Measured on 03.npz with the extrinsic self-check: stereo-vs-gyro yaw-rate correlation -0.81 as given,
+0.81 after the flip.
"""

from __future__ import annotations

import numpy as np

from vislam.core import se3
from vislam.core.datasets.base import Dataset, check_rigid
from vislam.core.datasets.course_common import load_course_npz

RELEASE = "2021-24"
SIGNATURE = frozenset({"time_stamps", "features", "linear_velocity", "angular_velocity", "K", "b", "imu_T_cam"})
VELOCITY_T_FILE_IMU = np.diag([1.0, -1.0, -1.0, 1.0])


def cam_T_imu_from(imu_T_cam: np.ndarray, flip: bool = True) -> np.ndarray:
    """The IMU -> optical camera extrinsic in the velocity frame (``flip=False``: the file's frame, wrong)."""
    return se3.inverse(VELOCITY_T_FILE_IMU @ imu_T_cam if flip else imu_T_cam)


def load(source) -> Dataset:
    return load_course_npz(source, RELEASE, "angular_velocity", cam_T_imu_from(check_rigid("imu_T_cam", source.get("imu_T_cam"))))
