"""vislam: stereo visual-inertial SLAM with an SE(3) EKF and a GTSAM iSAM2 smoother over the same landmarks.

The short public API::

    import vislam
    ds = vislam.load("synthetic")
    ekf = vislam.EKF(ds.camera, ds.initial_world_T_imu, vislam.NoiseModel())
    for frame in vislam.frames(ds):
        ekf.process(frame)
    print(vislam.metrics.ate(ekf.result().world_T_imu, ds.gt_world_T_imu, "4dof"))

Subpackages: `vislam.core` (SE(3), the stereo camera, datasets), `vislam.filters` (the EKF),
`vislam.smoothers` (iSAM2, batch, calibration) and `vislam.bench` (runs, metrics, reports, the CLI).
"""

import os

# The filters do many small dense products: on 2 cores, BLAS threads cost far more than they give
# (03.npz full SLAM: 2 s single-threaded, 69 s with 2 threads). Set before numpy is imported;
# an explicit OPENBLAS_NUM_THREADS in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from vislam.bench import metrics  # noqa: E402
from vislam.core.datasets import Dataset, DatasetError, load  # noqa: E402
from vislam.core.estimation import Estimate, Estimator, NoiseModel, frames  # noqa: E402
from vislam.filters.ekf import EKF, EKFConfig  # noqa: E402
from vislam.smoothers.config import ISAM2Config  # noqa: E402
from vislam.smoothers.isam2 import ISAM2Smoother  # noqa: E402

__all__ = ["load", "Dataset", "DatasetError", "frames", "NoiseModel", "Estimate", "Estimator", "EKF", "EKFConfig",
           "ISAM2Smoother", "ISAM2Config", "metrics"]
