"""2019 and 2020 releases (0020, 0027, 0042; 0022, 0027, 0034): ``cam_T_imu`` maps IMU -> optical camera, used as given."""

from __future__ import annotations

from vislam.core.datasets.base import Dataset, check_rigid
from vislam.core.datasets.course_common import load_course_npz

RELEASE = "2019/2020"
SIGNATURE = frozenset({"time_stamps", "features", "linear_velocity", "rotational_velocity", "K", "b", "cam_T_imu"})


def load(source) -> Dataset:
    return load_course_npz(source, RELEASE, "rotational_velocity", check_rigid("cam_T_imu", source.get("cam_T_imu")))
