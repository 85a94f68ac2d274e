"""The one `Dataset` type every loader returns, and the checks every loader shares."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from vislam.core.camera import StereoCamera
from vislam.core.errors import DatasetError


@dataclass(frozen=True)
class Observations:
    """Sparse stereo observations, grouped by frame (CSR-like).

    Frame ``k`` owns rows ``frame_ptr[k]:frame_ptr[k+1]`` of ``landmark_ids`` (N,) and
    ``pixels`` (N, 4) ``[uL, vL, uR, vR]``. Missing observations (all four -1) are never stored.
    """

    frame_ptr: np.ndarray
    landmark_ids: np.ndarray
    pixels: np.ndarray

    @property
    def count(self) -> int:
        return int(self.landmark_ids.size)

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.frame_ptr[k], self.frame_ptr[k + 1]
        return self.landmark_ids[a:b], self.pixels[a:b]

    @staticmethod
    def from_triplets(num_frames: int, frames: np.ndarray, landmark_ids: np.ndarray, pixels: np.ndarray) -> "Observations":
        """Group unordered (frame, landmark, pixels) rows; sorted by frame, then landmark id."""
        frames = np.asarray(frames, dtype=np.int64)
        landmark_ids = np.asarray(landmark_ids, dtype=np.int64)
        order = np.lexsort((landmark_ids, frames))
        ptr = np.zeros(num_frames + 1, dtype=np.int64)
        np.cumsum(np.bincount(frames, minlength=num_frames), out=ptr[1:])
        return Observations(ptr, landmark_ids[order], np.asarray(pixels, dtype=float)[order])

    def frames_of_rows(self) -> np.ndarray:
        return np.repeat(np.arange(self.frame_ptr.size - 1), np.diff(self.frame_ptr))

    def repeated_frames(self) -> np.ndarray:
        """(T,) bool: frame ``k`` shares landmarks with frame ``k - 1`` and every shared row is identical
        (a frame the feature tracker repeated, `vislam.core.datasets.repeats`)."""
        T = self.frame_ptr.size - 1
        out = np.zeros(T, dtype=bool)
        for k in range(1, T):
            ids_a, z_a = self.frame(k - 1)
            ids_b, z_b = self.frame(k)
            _, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
            out[k] = ia.size > 0 and bool(np.all(z_a[ia] == z_b[ib]))
        return out

    def last_sightings(self, num_landmarks: int) -> np.ndarray:
        """By landmark id (num_landmarks,): the last frame with a row of it, -1 if none."""
        last = np.full(max(int(num_landmarks), int(self.landmark_ids.max(initial=-1)) + 1), -1, dtype=np.int64)
        np.maximum.at(last, self.landmark_ids, self.frames_of_rows())
        return last


@dataclass(frozen=True)
class Repair:
    """What `vislam.core.datasets.repeats.repair` changed at load: frames found repeated, copied rows
    dropped, pieces of tracks after a repeat given landmark ids of their own."""

    repeated_frames: int = 0
    dropped_copies: int = 0
    new_landmarks: int = 0


@dataclass(frozen=True)
class Dataset:
    """One drive: timestamps, body velocities, the stereo camera and sparse observations.

    ``velocities[k] = [v; w]`` (body frame, m/s and rad/s) drives the step from frame ``k`` to
    ``k+1``. Ground truth is optional and only for scoring: ``gt_world_T_imu`` (n, 4, 4) are the poses
    of frames ``gt_frames`` (n,) (all frames, or those a pose file covers), ``gt_landmarks`` (M, 3,
    NaN where unknown); ``gt_kind`` says whether they are ``"ground truth"`` or a ``"reference"``
    solution and ``gt_source`` where they come from. ``start_world_T_imu`` is the first pose where the
    file itself gives one (the generator's and kitti00-vo's world frames); otherwise the world is the
    first IMU pose. Landmark ids are the file's feature indices, kept through any selection; the
    repair of repeated frames numbers the tracks it splits off from the file's ``num_landmarks`` on.
    """

    name: str
    release: str
    timestamps: np.ndarray
    velocities: np.ndarray
    camera: StereoCamera
    observations: Observations
    num_landmarks: int
    gt_world_T_imu: np.ndarray | None = None
    gt_landmarks: np.ndarray | None = None
    gt_kind: str | None = None
    gt_frames: np.ndarray | None = None
    gt_source: str | None = None
    start_world_T_imu: np.ndarray | None = None
    feature_stride: int = 1  # only landmark ids divisible by it are kept (`select`)
    repair: Repair | None = None  # what the repair of repeated frames changed at load (None: not repaired)

    @property
    def num_frames(self) -> int:
        return int(self.timestamps.size)

    @property
    def duration(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0])

    @property
    def initial_world_T_imu(self) -> np.ndarray:
        """The first pose: the file's own where it gives one, else the identity (world = first IMU pose)."""
        return np.eye(4) if self.start_world_T_imu is None else self.start_world_T_imu.copy()

    def last_sightings(self) -> np.ndarray:
        """By landmark id: the last frame with an observation of it (-1 if none)."""
        return self.observations.last_sightings(self.num_landmarks)

    @property
    def truth(self) -> str | None:
        """What the ground truth is and covers, e.g. "ground truth: KITTI poses (0027_gt_poses.txt), 1101 of 1106 frames"."""
        if self.gt_world_T_imu is None:
            return None
        return f"{self.gt_kind}: {self.gt_source or 'in the data file'}, {len(self.gt_frames)} of {self.num_frames} frames"

    def statistics(self) -> dict:
        per_frame = np.diff(self.observations.frame_ptr)
        px = self.observations.pixels
        disparity = px[:, 0] - px[:, 2]
        return {
            "name": self.name,
            "release": self.release,
            "frames": self.num_frames,
            "landmarks": int(np.unique(self.observations.landmark_ids).size),
            "observations": self.observations.count,
            "duration_s": round(self.duration, 3),
            "median_dt_s": float(np.median(np.diff(self.timestamps))) if self.num_frames > 1 else 0.0,
            "observations_per_frame_median": float(np.median(per_frame)) if per_frame.size else 0.0,
            "nonpositive_disparity": int(np.count_nonzero(disparity <= 0)),
            "repeated_frames": self.repeated_frames,
            "repeats_repaired": self.repair is not None,
            "landmarks_split_off": 0 if self.repair is None else self.repair.new_landmarks,
            "ground_truth": self.truth,
        }

    @functools.cached_property
    def repeated_frames(self) -> int:
        """Frames the feature tracker repeated (`vislam.core.datasets.repeats`), counted before any repair
        (once per dataset: every run summary asks)."""
        return self.repair.repeated_frames if self.repair is not None else int(self.observations.repeated_frames().sum())

    def select(self, feature_stride: int = 1, max_frames: int | None = None, frame_range: tuple[int, int] | None = None) -> "Dataset":
        """Keep every ``feature_stride``-th landmark id and a contiguous frame range."""
        if feature_stride < 1:
            raise DatasetError(f"feature stride must be >= 1, got {feature_stride}")
        start, stop = frame_range if frame_range is not None else (0, self.num_frames)
        if max_frames is not None:
            stop = min(stop, start + max_frames)
        if not 0 <= start < stop <= self.num_frames or stop - start < 2:
            raise DatasetError(f"frame range [{start}, {stop}) must hold at least 2 of the {self.num_frames} frames")
        obs = self.observations
        rows = np.arange(obs.frame_ptr[start], obs.frame_ptr[stop])
        rows = rows[obs.landmark_ids[rows] % feature_stride == 0]
        frames = obs.frames_of_rows()[rows] - start
        kept = Observations.from_triplets(stop - start, frames, obs.landmark_ids[rows], obs.pixels[rows])
        return replace(self, timestamps=self.timestamps[start:stop], velocities=self.velocities[start:stop],
                       observations=kept, feature_stride=math.lcm(self.feature_stride, feature_stride),
                       **self._truth_from(start, stop))

    def _truth_from(self, start: int, stop: int) -> dict:
        """The truth fields of frames ``[start, stop)``. A later first frame starts the world at its IMU
        pose, so truth covering that frame is re-expressed in it (``gt_start^-1 gt``, landmarks too)."""
        if self.gt_world_T_imu is None:
            return {}
        inside = (self.gt_frames >= start) & (self.gt_frames < stop)
        if not inside.any():
            return dict(gt_world_T_imu=None, gt_frames=None, gt_kind=None, gt_source=None, gt_landmarks=None,
                        start_world_T_imu=None)
        poses, frames, landmarks = self.gt_world_T_imu[inside], self.gt_frames[inside] - start, self.gt_landmarks
        if start == 0:
            return dict(gt_world_T_imu=poses, gt_frames=frames)
        if frames[0] == 0:
            new_T_old = np.linalg.inv(poses[0])
            poses = new_T_old @ poses
            if landmarks is not None:
                landmarks = landmarks @ new_T_old[:3, :3].T + new_T_old[:3, 3]
        return dict(gt_world_T_imu=poses, gt_frames=frames, gt_landmarks=landmarks, start_world_T_imu=None)


def require_shape(name: str, array: np.ndarray, shape: tuple) -> np.ndarray:
    """Check ``array`` against ``shape`` (``None`` = any size) and that it is finite."""
    array = np.asarray(array)
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DatasetError(f"'{name}' has shape {array.shape}, expected {want}")
    if not np.issubdtype(array.dtype, np.number):
        raise DatasetError(f"'{name}' is not numeric (dtype {array.dtype})")
    array = array.astype(float)
    if not np.all(np.isfinite(array)):
        raise DatasetError(f"'{name}' contains NaN or inf")
    return array


def time_vector(name: str, array: np.ndarray, T: int) -> np.ndarray:
    """Timestamps stored as (T,), (1, T) or (T, 1), as a finite (T,) vector."""
    array = np.asarray(array)
    if array.size != T or array.ndim > 2 or (array.ndim == 2 and 1 not in array.shape):
        raise DatasetError(f"'{name}' has shape {array.shape}, expected {T} timestamps to match the features")
    return require_shape(name, array.reshape(T), (T,))


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected onto SO(3) (``U V^T`` of its SVD): calibration files carry
    rotations to a few digits only, and a non-rigid extrinsic makes projection and triangulation disagree."""
    u, _, vt = np.linalg.svd(T[:3, :3])
    out = np.array(T, dtype=float)
    out[:3, :3] = u @ vt
    return out


def check_rigid(name: str, T: np.ndarray) -> np.ndarray:
    """A rigid 4x4 transform (rotation orthonormal to 1e-3, last row [0 0 0 1]), returned orthonormalised."""
    T = require_shape(name, T, (4, 4))
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(f"'{name}' is not a rigid transform (rotation not orthonormal or last row not [0 0 0 1])")
    return orthonormalised(T)


def check_timestamps(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float).ravel()
    if t.size < 2:
        raise DatasetError(f"need at least 2 timestamps, got {t.size}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise DatasetError(f"timestamps are not strictly increasing at frame {bad[0] + 1} "
                           f"({t[bad[0]]:.6f} -> {t[bad[0] + 1]:.6f})")
    return t


def camera_from_K(name: str, K: np.ndarray, baseline: float, cam_T_imu: np.ndarray) -> StereoCamera:
    K = require_shape(name, K, (3, 3))
    b = float(require_shape("b", np.asarray(baseline).reshape(()), ()))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"'{name}' has non-positive focal lengths")
    if b <= 0:
        raise DatasetError(f"stereo baseline must be positive, got {b}")
    return StereoCamera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), b, cam_T_imu)


def ground_truth(source, T: int, M: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``gt_world_T_imu`` (4, 4, T) -> (T, 4, 4) and ``gt_landmarks`` (3, M) -> (M, 3), where the file has them."""
    poses = landmarks = None
    if "gt_world_T_imu" in source.keys:
        poses = np.moveaxis(require_shape("gt_world_T_imu", source.get("gt_world_T_imu"), (4, 4, T)), -1, 0)
    if "gt_landmarks" in source.keys:
        landmarks = require_shape("gt_landmarks", source.get("gt_landmarks"), (3, M)).T
    return poses, landmarks


def build(name: str, release: str, timestamps, linear, angular, camera: StereoCamera, observations: Observations,
          num_landmarks: int, gt_world_T_imu=None, gt_landmarks=None, gt_kind="ground truth") -> Dataset:
    """Validate the pieces every layout has and assemble a `Dataset`.

    ``linear`` and ``angular`` are (T, 3) body velocities; ground truth is optional.
    """
    t = check_timestamps(require_shape("timestamps", timestamps, (None,)))
    T = t.size
    v = require_shape("linear velocity", linear, (T, 3))
    w = require_shape("angular velocity", angular, (T, 3))
    if observations.frame_ptr.size != T + 1:
        raise DatasetError(f"features cover {observations.frame_ptr.size - 1} frames but there are {T} timestamps")
    if not np.all(np.isfinite(observations.pixels)):
        raise DatasetError("'features' contains NaN or inf")
    if gt_world_T_imu is not None:
        gt_world_T_imu = require_shape("gt_world_T_imu", gt_world_T_imu, (T, 4, 4))
    if gt_landmarks is not None:
        gt_landmarks = np.asarray(gt_landmarks, dtype=float)
        if gt_landmarks.shape != (num_landmarks, 3):
            raise DatasetError(f"'gt_landmarks' has shape {gt_landmarks.shape}, expected ({num_landmarks}, 3)")
    has_truth = gt_world_T_imu is not None
    return Dataset(name, release, t, np.hstack([v, w]), camera, observations, int(num_landmarks),
                   gt_world_T_imu, gt_landmarks, gt_kind if has_truth else None,
                   gt_frames=np.arange(T) if has_truth else None,
                   start_world_T_imu=gt_world_T_imu[0].copy() if has_truth else None)
