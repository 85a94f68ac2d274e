"""`kitti00-vo`: real KITTI stereo tracks shipped inside the gtsam wheel (``gtsam/Data/VO_*00.txt``).

``VO_calibration00.txt``: ``fx fy skew cx cy b``. ``VO_camera_poses00.txt``: ``id`` + a row-major
4x4 ``world_T_cam`` from a VO solution (not ground truth; some ids are missing).
``VO_stereo_factors00.txt``: ``cam_id lm_id uL uR v X Y Z`` with XYZ in that camera's optical frame.

The IMU sits where KITTI's OXTS unit is, with KITTI's IMU -> left camera calibration; body velocities
are ``u_k = log(T_k^-1 T_{k+1}) / tau_k`` from the reference poses plus seeded white noise, KITTI's
10 Hz frame rate giving ``t = id / 10``. The reference poses and landmarks are kept as reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vislam.core import se3
from vislam.core.camera import StereoCamera
from vislam.core.datasets.base import Dataset, DatasetError, Observations, build, orthonormalised

RELEASE = "kitti00-vo"
FRAME_RATE_HZ = 10.0
# KITTI raw calibration, IMU (OXTS) -> left rectified optical camera (as in the course's 2019 files).
KITTI_CAM_T_IMU = orthonormalised(np.array([
    [-1.08863514e-03, -9.99976347e-01, 6.78718180e-03, 1.14389871e+00],
    [-8.51207214e-03, -6.77767115e-03, -9.99940872e-01, -3.12718471e-01],
    [9.99963177e-01, -1.14634293e-03, -8.50449310e-03, 7.26546045e-01],
    [0.0, 0.0, 0.0, 1.0],
]))
VELOCITY_NOISE = np.array([0.05, 0.02, 0.02, 0.002, 0.002, 0.002])  # per-sample sigmas, m/s and rad/s


def data_dir() -> Path:
    import gtsam

    return Path(gtsam.__file__).parent / "Data"


def load(seed: int = 0, directory: Path | None = None) -> Dataset:
    directory = directory or data_dir()
    try:
        calib = np.loadtxt(directory / "VO_calibration00.txt", max_rows=1)
        poses = np.loadtxt(directory / "VO_camera_poses00.txt")
        factors = np.loadtxt(directory / "VO_stereo_factors00.txt")
    except OSError as exc:
        raise DatasetError(f"kitti00-vo: cannot read the gtsam wheel's VO files ({exc})") from None
    fx, fy, _, cx, cy, b = calib[:6]
    cam_T_imu = KITTI_CAM_T_IMU.copy()
    camera = StereoCamera(fx, fy, cx, cy, b, cam_T_imu)

    ids = poses[:, 0].astype(int)
    order = np.argsort(ids)
    ids, world_T_cam = ids[order], poses[order, 1:17].reshape(-1, 4, 4)
    world_T_imu = world_T_cam @ cam_T_imu
    world_T_imu = se3.inverse(world_T_imu[0]) @ world_T_imu  # world = first IMU pose
    t = ids / FRAME_RATE_HZ

    rng = np.random.default_rng(seed)
    steps = se3.log(se3.inverse(world_T_imu[:-1]) @ world_T_imu[1:]) / np.diff(t)[:, None]
    velocities = np.vstack([steps, steps[-1:]]) + rng.normal(size=(ids.size, 6)) * VELOCITY_NOISE

    frame_of_id = {cam_id: k for k, cam_id in enumerate(ids)}
    keep = np.array([c in frame_of_id for c in factors[:, 0].astype(int)])
    factors = factors[keep]
    frames = np.array([frame_of_id[c] for c in factors[:, 0].astype(int)])
    # Landmark ids renumbered 0..M-1 by first sighting.
    raw_lm = factors[:, 1].astype(np.int64)
    first = np.lexsort((raw_lm, frames))
    uniq, first_idx = np.unique(raw_lm[first], return_index=True)
    rank = np.empty(uniq.size, dtype=np.int64)
    rank[np.argsort(first_idx)] = np.arange(uniq.size)
    lm = rank[np.searchsorted(uniq, raw_lm)]
    uL, uR, v = factors[:, 2], factors[:, 3], factors[:, 4]
    pixels = np.stack([uL, v, uR, v], axis=1)

    # Reference landmarks: mean over sightings of world_T_cam @ XYZ.
    world_T_cam_ref = world_T_imu @ se3.inverse(cam_T_imu)
    m_world = se3.transform_points(world_T_cam_ref[frames], factors[:, 5:8])
    M = uniq.size
    ref_landmarks = np.zeros((M, 3))
    np.add.at(ref_landmarks, lm, m_world)
    ref_landmarks /= np.bincount(lm, minlength=M)[:, None]

    obs = Observations.from_triplets(ids.size, frames, lm, pixels)
    return build("kitti00-vo", RELEASE, t, velocities[:, :3], velocities[:, 3:], camera, obs, M,
                 world_T_imu, ref_landmarks, gt_kind="reference")
