"""A seeded, KITTI-like urban drive with ground truth, written in the 2019/2020 layout.

The drive alternates straights and 90-degree turns at changing speed, with small pitch and roll;
landmarks stand on facades along both sides of the road. Poses integrate the true body velocities
exactly (``T_{k+1} = T_k exp(tau u_k^)``), so the motion model holds without approximation. The
measured velocities add a constant bias and white noise whose per-sample sigma is
``density / sqrt(tau)``, i.e. the pose increment has covariance ``tau * density^2`` per step:
the per-second process noise the backends use (``W_k = tau_k Q``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vislam.core import se3
from vislam.core.camera import StereoCamera
from vislam.core.datasets import npzio
from vislam.core.datasets.base import Dataset, Observations, build
from vislam.core.datasets.kitti_vo import KITTI_CAM_T_IMU

RELEASE = "synthetic"


@dataclass(frozen=True)
class SyntheticConfig:
    """Generator settings; lengths in m, times in s, angles in rad, pixels in px."""

    seed: int = 0
    frames: int = 400
    rate_hz: float = 10.0
    speed_range: tuple[float, float] = (5.0, 11.0)  # m/s
    turn_rate: float = 0.3  # rad/s during a turn
    straight_s: tuple[float, float] = (6.0, 14.0)  # duration of straights
    landmarks_per_m: float = 1.0  # per side of the road
    facade_offset: tuple[float, float] = (7.0, 14.0)  # lateral distance from the path
    facade_height: tuple[float, float] = (-1.5, 7.0)  # above the IMU
    max_depth: float = 60.0
    image_size: tuple[int, int] = (1241, 376)
    pixel_sigma: float = 1.0
    outlier_fraction: float = 0.0
    velocity_noise_density: tuple[float, ...] = (0.03, 0.01, 0.01, 0.0005, 0.0005, 0.0005)  # per sqrt(s)
    velocity_bias: tuple[float, ...] = (0.02, 0.0, 0.0, 0.0, 0.0, 0.0005)

    def __post_init__(self):
        if self.frames < 2 or self.rate_hz <= 0:
            raise ValueError(f"a drive needs at least 2 frames and a positive rate, got {self.frames} at {self.rate_hz} Hz")
        if not 0.0 <= self.outlier_fraction < 1.0 or self.pixel_sigma < 0:
            raise ValueError("outlier_fraction must be in [0, 1) and pixel_sigma >= 0")


PRESETS = {
    "default": SyntheticConfig(),
    "small": SyntheticConfig(frames=120),
    # The size of 10.npz: T=3026 frames, M~13k landmarks, ~70 observations per frame.
    "large": SyntheticConfig(frames=3026, landmarks_per_m=2.9, max_depth=28.0),
}


def kitti_camera() -> StereoCamera:
    return StereoCamera(718.856, 718.856, 607.1928, 185.2157, 0.5371657189, KITTI_CAM_T_IMU.copy())


def _true_velocities(cfg: SyntheticConfig, rng: np.random.Generator) -> np.ndarray:
    """Body velocities (T, 6): speed changes, straights and 90-degree turns, small roll/pitch rates."""
    T, dt = cfg.frames, 1.0 / cfg.rate_hz
    t = np.arange(T) * dt
    u = np.zeros((T, 6))
    # Speed: a smooth random walk between knots every ~8 s.
    knots = np.arange(0.0, t[-1] + 8.0, 8.0)
    u[:, 0] = np.interp(t, knots, rng.uniform(*cfg.speed_range, size=knots.size))
    # Yaw rate: straight, turn (pi/2 in pi/2/turn_rate s, smoothed), straight, ...
    yaw = np.zeros(T)
    k = int(rng.uniform(*cfg.straight_s) / dt)
    while k < T:
        n = int(round((np.pi / 2) / cfg.turn_rate / dt))
        sign = rng.choice([-1.0, 1.0])
        profile = np.sin(np.linspace(0, np.pi, n)) ** 2
        profile *= (np.pi / 2) / (profile.sum() * dt)
        yaw[k : k + n] = sign * profile[: max(0, min(n, T - k))]
        k += n + int(rng.uniform(*cfg.straight_s) / dt)
    u[:, 5] = yaw
    u[:, 3] = 0.02 * np.sin(2 * np.pi * t / 3.1 + rng.uniform(0, 6))  # roll rate
    u[:, 4] = 0.02 * np.sin(2 * np.pi * t / 4.7 + rng.uniform(0, 6))  # pitch rate
    u[:, 2] = 0.05 * np.sin(2 * np.pi * t / 5.3)  # slight vertical motion
    return u


def _landmarks(cfg: SyntheticConfig, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Facade points on both sides, at arc-length intervals along the true path (M, 3)."""
    p = poses[:, :3, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    n = int(s[-1] * cfg.landmarks_per_m) + 1
    points = []
    for side in (1.0, -1.0):
        at = np.sort(rng.uniform(0.0, s[-1] + cfg.max_depth, size=n))
        k = np.clip(np.searchsorted(s, np.minimum(at, s[-1])), 0, len(s) - 1)
        ahead = at - s[k]  # continue straight past the last pose
        local = np.stack([ahead + rng.uniform(-0.5, 0.5, n), side * rng.uniform(*cfg.facade_offset, n),
                          rng.uniform(*cfg.facade_height, n)], axis=1)
        points.append(se3.transform_points(poses[k], local))
    m = np.concatenate(points)
    return m[rng.permutation(len(m))]


def generate(cfg: SyntheticConfig = SyntheticConfig(), name: str = "synthetic") -> Dataset:
    """Simulate one drive; landmark ids are renumbered by first sighting."""
    rng = np.random.default_rng(cfg.seed)
    T, dt = cfg.frames, 1.0 / cfg.rate_hz
    t = np.arange(T) * dt
    u_true = _true_velocities(cfg, rng)
    poses = np.empty((T, 4, 4))
    poses[0] = np.eye(4)
    steps = se3.exp(dt * u_true[:-1])
    for k in range(T - 1):
        poses[k + 1] = poses[k] @ steps[k]
    landmarks = _landmarks(cfg, poses, rng)
    camera = kitti_camera()

    width, height = cfg.image_size
    frames, ids, pixels = [], [], []
    for k in range(T):
        q = camera.world_to_camera(poses[k], landmarks)
        ok = (q[:, 2] > 1.0) & (q[:, 2] < cfg.max_depth)
        idx = np.flatnonzero(ok)
        z = camera.project_camera(q[idx])
        inside = (z[:, 0] >= 0) & (z[:, 0] < width) & (z[:, 2] >= 0) & (z[:, 2] < width) & (z[:, 1] >= 0) & (z[:, 1] < height)
        idx, z = idx[inside], z[inside]
        frames.append(np.full(idx.size, k))
        ids.append(idx)
        pixels.append(z)
    frames, ids, pixels = np.concatenate(frames), np.concatenate(ids), np.concatenate(pixels)
    pixels = pixels + rng.normal(scale=cfg.pixel_sigma, size=pixels.shape)
    if cfg.outlier_fraction > 0:
        bad = rng.random(len(ids)) < cfg.outlier_fraction
        nb = int(bad.sum())
        uL = rng.uniform(0, width, nb)
        v = rng.uniform(0, height, nb)
        pixels[bad] = np.stack([uL, v, uL - rng.uniform(1.0, 60.0, nb), v + rng.normal(0, cfg.pixel_sigma, nb)], 1)

    # Renumber the landmarks that were seen, in order of first sighting.
    seen_order = ids[np.sort(np.unique(ids, return_index=True)[1])]
    new_id = np.full(len(landmarks), -1)
    new_id[seen_order] = np.arange(seen_order.size)
    obs = Observations.from_triplets(T, frames, new_id[ids], pixels)

    noise = rng.normal(size=(T, 6)) * np.asarray(cfg.velocity_noise_density) / np.sqrt(dt)
    measured = u_true + np.asarray(cfg.velocity_bias) + noise
    return build(name, RELEASE, t, measured[:, :3], measured[:, 3:], camera, obs, seen_order.size,
                 poses, landmarks[seen_order], gt_kind="ground truth")


def preset(name: str, seed: int = 0, **overrides) -> SyntheticConfig:
    return replace(PRESETS[name], seed=seed, **overrides)


def save(dataset: Dataset, path: Path) -> None:
    """Write a dataset in the 2019/2020 npz layout, plus ``gt_world_T_imu`` (4,4,T) and ``gt_landmarks`` (3,M)."""
    arrays = {
        "time_stamps": dataset.timestamps[None, :],
        "linear_velocity": dataset.velocities[:, :3].T,
        "rotational_velocity": dataset.velocities[:, 3:].T,
        "K": np.array([[dataset.camera.fsu, 0, dataset.camera.cu], [0, dataset.camera.fsv, dataset.camera.cv], [0, 0, 1]]),
        "b": np.array(dataset.camera.baseline),
        "cam_T_imu": dataset.camera.cam_T_imu,
    }
    if dataset.gt_world_T_imu is not None:
        arrays["gt_world_T_imu"] = np.moveaxis(dataset.gt_world_T_imu, 0, -1)
    if dataset.gt_landmarks is not None:
        arrays["gt_landmarks"] = dataset.gt_landmarks.T
    npzio.write_npz(path, arrays, dataset.observations, dataset.num_landmarks)
