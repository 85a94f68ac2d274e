"""What the 2019/2020 and 2021-24 npz layouts share: (3, T) velocities, K, b, optional ground truth."""

from __future__ import annotations

import numpy as np

from vislam.core.camera import StereoCamera
from vislam.core.datasets.base import Dataset, build, camera_from_K, ground_truth, require_shape, time_vector


def load_course_npz(source, release: str, angular_key: str, cam_T_imu: np.ndarray) -> Dataset:
    """Assemble a `Dataset` from a course npz whose extrinsic the caller has already resolved."""
    (_, M, T), obs = source.features()
    camera: StereoCamera = camera_from_K("K", source.get("K"), source.get("b"), cam_T_imu)
    gt_poses, gt_landmarks = ground_truth(source, T, M)
    return build(
        source.path.stem, release,
        time_vector("time_stamps", source.get("time_stamps"), T),
        require_shape("linear_velocity", source.get("linear_velocity"), (3, T)).T,
        require_shape(angular_key, source.get(angular_key), (3, T)).T,
        camera, obs, M, gt_poses, gt_landmarks,
    )
