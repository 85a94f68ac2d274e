"""2025 release (datasetXX.npy, a pickled dict, ~30 Hz with uneven dt).

The extrinsics ``extL_T_imu``/``extR_T_imu`` map IMU points into "regular" camera frames (x forward,
y left, z up), so the optical extrinsic is ``cam_T_imu = optical_T_regular @ extL_T_imu``; the baseline is
``|| t(extL_T_imu @ extR_T_imu^-1) ||``. Rectified pairs share fx, fy, cy; a different right ``cx`` is
absorbed by shifting uR so that the single-``M`` stereo model holds.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vislam.core import se3
from vislam.core.datasets.base import (Dataset, DatasetError, build, camera_from_K, check_rigid, ground_truth, require_shape,
                                time_vector)

RELEASE = "2025"
SIGNATURE = frozenset({"v_t", "w_t", "timestamps", "features", "K_l", "K_r", "extL_T_imu", "extR_T_imu"})
OPTICAL_T_REGULAR = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


def load(source) -> Dataset:
    (_, M, T), obs = source.features()
    ext_l = check_rigid("extL_T_imu", source.get("extL_T_imu"))
    ext_r = check_rigid("extR_T_imu", source.get("extR_T_imu"))
    K_l = require_shape("K_l", source.get("K_l"), (3, 3))
    K_r = require_shape("K_r", source.get("K_r"), (3, 3))
    if not np.allclose(K_l[[0, 1, 1], [0, 1, 2]], K_r[[0, 1, 1], [0, 1, 2]], rtol=1e-3, atol=0.5):
        raise DatasetError("K_l and K_r differ in fx, fy or cy: the pair is not rectified")
    baseline = float(np.linalg.norm((ext_l @ se3.inverse(ext_r))[:3, 3]))
    camera = camera_from_K("K_l", K_l, baseline, OPTICAL_T_REGULAR @ ext_l)
    shift = K_l[0, 2] - K_r[0, 2]
    if shift:
        obs = replace(obs, pixels=obs.pixels + np.array([0.0, 0.0, shift, 0.0]))
    return build(source.path.stem, RELEASE, time_vector("timestamps", source.get("timestamps"), T),
                 source.get("v_t"), source.get("w_t"), camera, obs, M, *ground_truth(source, T, M))
