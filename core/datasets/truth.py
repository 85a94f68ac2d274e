"""Ground-truth pose files beside a dataset: KITTI odometry poses or a TUM trajectory.

- KITTI odometry format: line ``k`` holds the 12 numbers of the row-major 3x4 ``cam0_0_T_cam0_k``
  (the rectified left camera at frame ``k`` in the left camera at frame 0). With the dataset's
  extrinsic, ``world_T_imu_k = imu_T_cam @ cam0_0_T_cam0_k @ cam_T_imu``: the world is the IMU at
  frame 0. The poses may cover only the first frames.
- TUM: ``t tx ty tz qx qy qz qw`` per line (``#`` comments), ``world_T_imu``, each row matched to the
  frame with the nearest timestamp within ``MAX_DT_S``. When it covers frame 0 it is re-expressed in
  the IMU frame at frame 0 (``gt_0^-1 gt_k``), the world of the estimates.

Truth is for scoring only: `attach` stores it beside the data, and no estimator reads it.
`trajectory` reads another program's estimate, a TUM file matched to the frames in the same way.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from vislam.core import se3
from vislam.core.datasets.base import Dataset, DatasetError

SUFFIX = "_gt_poses.txt"  # <stem>_gt_poses.txt beside a data file is picked up automatically
FORMATS = {12: "KITTI poses", 8: "TUM poses"}
MAX_DT_S = 0.01  # TUM rows further than this from every frame's timestamp match nothing (evo's default)
RIGID_TOL = 1e-3


def beside(path: Path) -> Path | None:
    """The pose file named after a data file (``0027.npz`` -> ``0027_gt_poses.txt``), if it exists."""
    candidate = path.with_name(path.stem + SUFFIX)
    return candidate if candidate.is_file() else None


def _numbers(path: Path, what: str = "truth file") -> np.ndarray:
    """The rows of a whitespace-separated numeric file (``#`` comments and blank lines skipped)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{what} not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path.name}: not a readable text file ({exc.__class__.__name__})") from None
    rows, width = [], None
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            raise DatasetError(f"{path.name}:{n}: not a row of numbers") from None
        if width is None:
            width = len(values)
            if width not in FORMATS:
                raise DatasetError(f"{path.name}:{n}: {width} numbers per line; expected 12 (KITTI poses) "
                                   "or 8 (TUM: t tx ty tz qx qy qz qw)")
        elif len(values) != width:
            raise DatasetError(f"{path.name}:{n}: {len(values)} numbers where the first line has {width}")
        rows.append(values)
    if not rows:
        raise DatasetError(f"{path.name}: no poses")
    array = np.array(rows)
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(array), axis=1))[0]) + 1
        raise DatasetError(f"{path.name}: pose {bad} contains NaN or inf")
    return array


def _kitti(path: Path, rows: np.ndarray, dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    if len(rows) > dataset.num_frames:
        raise DatasetError(f"{path.name}: {len(rows)} poses but the data has {dataset.num_frames} frames")
    cam0_T_cam = np.tile(np.eye(4), (len(rows), 1, 1))
    cam0_T_cam[:, :3, :] = rows.reshape(-1, 3, 4)
    R = cam0_T_cam[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((err > RIGID_TOL) | (np.linalg.det(R) < 0))
    if bad.size:
        raise DatasetError(f"{path.name}: pose {bad[0] + 1} is not a rotation (R R^T off by {err[bad[0]]:.2g})")
    cam = dataset.camera
    return np.arange(len(rows)), cam.imu_T_cam @ cam0_T_cam @ cam.cam_T_imu


def _tum(path: Path, rows: np.ndarray, dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """The frames a TUM file covers and its poses there, re-expressed in the IMU at frame 0 when it covers it."""
    frames, poses = _tum_matched(path, rows, dataset)
    return frames, se3.inverse(poses[0]) @ poses if frames[0] == 0 else poses


def _tum_matched(path: Path, rows: np.ndarray, dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """The frames (n,) the rows of a TUM file match by timestamp (within ``MAX_DT_S``) and their poses (n, 4, 4)."""
    t = rows[:, 0]
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise DatasetError(f"{path.name}: timestamps are not strictly increasing at pose {k + 1}")
    q_xyzw = rows[:, 4:8]
    norm = np.linalg.norm(q_xyzw, axis=1)
    if np.any(np.abs(norm - 1.0) > RIGID_TOL):
        k = int(np.flatnonzero(np.abs(norm - 1.0) > RIGID_TOL)[0])
        raise DatasetError(f"{path.name}: pose {k + 1} has a quaternion of norm {norm[k]:.4g}, expected 1")
    stamps = dataset.timestamps
    nearest = np.clip(np.searchsorted(stamps, t), 1, len(stamps) - 1)
    nearest = np.where(np.abs(stamps[nearest - 1] - t) <= np.abs(stamps[nearest] - t), nearest - 1, nearest)
    matched = np.abs(stamps[nearest] - t) <= MAX_DT_S
    if not np.any(matched):
        raise DatasetError(f"{path.name}: no timestamp lies within {MAX_DT_S} s of a frame "
                           f"(file {t[0]:.3f}-{t[-1]:.3f} s, data {stamps[0]:.3f}-{stamps[-1]:.3f} s)")
    frames = nearest[matched]
    if np.any(np.diff(frames) == 0):
        raise DatasetError(f"{path.name}: two poses match one frame (closer than the frames' spacing)")
    q_wxyz = q_xyzw[matched][:, [3, 0, 1, 2]] / norm[matched, None]
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    poses[:, :3, :3] = se3.matrix_from_quat_wxyz(q_wxyz)
    poses[:, :3, 3] = rows[matched, 1:4]
    return frames, poses


def attach(dataset: Dataset, path: Path) -> Dataset:
    """``dataset`` with the ground truth of the pose file ``path`` (replacing any it carried); its world is
    then the first IMU pose, as the truth's."""
    path = Path(path)
    rows = _numbers(path)
    kind = FORMATS[rows.shape[1]]
    frames, poses = (_kitti if rows.shape[1] == 12 else _tum)(path, rows, dataset)
    return replace(dataset, gt_world_T_imu=poses, gt_frames=frames, gt_kind="ground truth",
                   gt_source=f"{kind} ({path.name})", start_world_T_imu=None)


def trajectory(path: Path, dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """The frames (n,) that the TUM trajectory ``path`` (``world_T_imu`` of another program) covers and
    its poses there (n, 4, 4), matched by timestamp as truth is. When it covers frame 0 it is anchored
    there at the estimates' first pose, ``initial_world_T_imu @ T_0^-1 @ T``."""
    path = Path(path)
    rows = _numbers(path, "trajectory file")
    if rows.shape[1] != 8:
        raise DatasetError(f"{path.name}: {rows.shape[1]} numbers per line; a TUM trajectory has 8 (t tx ty tz qx qy qz qw)")
    frames, poses = _tum_matched(path, rows, dataset)
    if frames[0] == 0:
        poses = dataset.initial_world_T_imu @ se3.inverse(poses[0]) @ poses
    return frames, poses
