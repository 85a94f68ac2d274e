"""Oracles and helpers the tests share: an independent matrix exponential, the textbook dense joint EKF,
one EKF run and ATE, random covariances, the course layout written independently, the real data, the
course tracker's lag."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from vislam.core import se3
from vislam.core.datasets import Observations, npzio
from vislam.core.estimation import Frame, NoiseModel, frames
from vislam.filters import ekf_update as upd
from vislam.filters.ekf import EKF, EKFConfig
from vislam.filters.prediction import motion

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def expm(A, terms=40):
    """Matrix exponential by scaling and squaring of the Taylor series (independent of the closed forms)."""
    s = max(0, int(np.ceil(np.log2(max(np.linalg.norm(A), 1e-12)))) + 4)
    A = A / 2**s
    out, term = np.eye(len(A)), np.eye(len(A))
    for k in range(1, terms):
        term = term @ A / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def real_file(name: str) -> Path:
    """A file of ../shared/data, or a clean skip when the folder (or file) is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"real dataset {name} not available (expected in {SHARED_DATA})")
    return path


def run(dataset, noise=NoiseModel(), config=None, last_sightings=None, **fields):
    ekf = EKF(dataset.camera, dataset.initial_world_T_imu, noise, config or EKFConfig(**fields), last_sightings)
    for frame in frames(dataset):
        ekf.process(frame)
    return ekf.result()


def ate(estimate, dataset) -> float:
    """Translation RMSE; estimates and truth share the world frame (the first pose is the truth's)."""
    err = estimate.world_T_imu[:, :3, 3] - dataset.gt_world_T_imu[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def dense_h(H_pose, H_landmark, rows, D):
    H = np.zeros((4 * len(H_pose), D))
    for i in range(len(H_pose)):
        H[4 * i : 4 * i + 4, :6] = H_pose[i]
        H[4 * i : 4 * i + 4, rows[i]] = H_landmark[i]
    return H


def random_covariance(rng, D):
    A = rng.normal(size=(D, D))
    return A @ A.T / D + 0.05 * np.eye(D)


class DenseJointEKF:
    """Reference: the textbook joint EKF that keeps every landmark, dense ``H`` over the whole state,
    ``K = P H^T S^-1`` by a dense solve; the same gates (the innovation gate, then the posterior test),
    the same end of a track that fails them (its landmark stays, never updated again: what
    marginalising it leaves of the rest) and triangulation as the filter under test."""

    def __init__(self, camera, world_T_imu0, noise: NoiseModel, config: EKFConfig):
        self.camera, self.noise, self.config = camera, noise, config
        self.mu, self.P = world_T_imu0.copy(), noise.prior_covariance
        self.m = np.zeros((0, 3))
        self.slot: dict[int, int] = {}
        self.ended: set[int] = set()
        self.poses = []

    def process(self, frame: Frame):
        D = len(self.P)
        if frame.k > 0:
            self.mu, A = motion(self.mu, frame.u, frame.tau)
            F = np.eye(D)
            F[:6, :6] = A
            self.P = F @ self.P @ F.T
            self.P[:6, :6] += self.noise.W(frame.tau)
        var = self.noise.pixel_sigma**2
        ok = self.camera.valid(frame.pixels, self.noise.min_disparity, self.noise.max_depth)
        ok &= np.array([i not in self.ended for i in frame.landmark_ids], dtype=bool)
        known = np.array([i in self.slot for i in frame.landmark_ids], dtype=bool)
        ids, z = frame.landmark_ids[ok & known], frame.pixels[ok & known]
        slots = np.array([self.slot[i] for i in ids], dtype=np.int64)
        front = self.camera.world_to_camera(self.mu, self.m[slots])[:, 2] > self.config.min_predicted_depth
        slots, z, ids = slots[front], z[front], ids[front]
        if len(slots):
            z_hat, H_pose, H_landmark = self.camera.jacobians(self.mu, self.m[slots])
            H, r = dense_h(H_pose, H_landmark, upd.landmark_rows(slots), D), (z - z_hat)
            keep = np.array([r[i] @ np.linalg.solve(Hi @ self.P @ Hi.T + var * np.eye(4), r[i]) <= self.config.chi2_gate
                             for i, Hi in enumerate(H.reshape(len(slots), 4, D))])
        while len(slots) and keep.any():  # the update, redone without the rows that fail the posterior test
            Hk, rk = H[np.repeat(keep, 4)], r[keep].ravel()
            S = Hk @ self.P @ Hk.T + var * np.eye(len(Hk))
            K = np.linalg.solve(S, Hk @ self.P).T
            dx = K @ rk
            mu, m = self.mu @ se3.exp(dx[:6]), self.m + dx[6:].reshape(-1, 3)
            e = z - self.camera.project(mu, m[slots])
            fails = keep & ~(np.sum(e**2, axis=1) <= self.config.chi2_gate * var)
            if self.config.posterior_gate and fails.any():
                keep &= ~fails
                continue
            self.mu, self.m = mu, m
            self.P = self.P - K @ S @ K.T
            self.P = 0.5 * (self.P + self.P.T)
            break
        if len(slots) and self.config.end_failed_tracks:
            self.ended.update(int(i) for i in ids[~keep])
        new = ok & ~known
        for i, zi in zip(frame.landmark_ids[new], frame.pixels[new]):
            m, cov, Hx = self.camera.triangulate(self.mu, zi[None], var, unscented=self.config.landmark_init == "unscented")
            D = len(self.P)
            cross = Hx[0] @ self.P[:6]
            P = np.zeros((D + 3, D + 3))
            P[:D, :D], P[D:, :D], P[:D, D:] = self.P, cross, cross.T
            P[D:, D:] = Hx[0] @ self.P[:6, :6] @ Hx[0].T + cov[0]
            self.P, self.m, self.slot[int(i)] = P, np.vstack([self.m, m]), len(self.m)
        self.poses.append(self.mu.copy())


def dense(dataset):
    return npzio.dense_features(dataset.observations, dataset.num_landmarks, slice(0, dataset.num_landmarks))


def course_arrays(ds, **changes):
    """The 2019/2020 layout of a dataset, written independently of our writer (dense, np.savez)."""
    arrays = {
        "time_stamps": ds.timestamps[None, :], "features": dense(ds),
        "linear_velocity": ds.velocities[:, :3].T, "rotational_velocity": ds.velocities[:, 3:].T,
        "K": np.array([[ds.camera.fsu, 0, ds.camera.cu], [0, ds.camera.fsv, ds.camera.cv], [0, 0, 1]]),
        "b": np.array(ds.camera.baseline), "cam_T_imu": ds.camera.cam_T_imu,
    }
    arrays.update(changes)
    return {k: v for k, v in arrays.items() if v is not None}


def make_frame(k, ids, pixels, u=np.zeros(6), tau=0.1):
    return Frame(k, 0.1 * k, tau if k else 0.0, np.asarray(u, float), np.asarray(ids), np.asarray(pixels, float))


def with_repeats(clean: Observations, repeated: set[int]) -> Observations:
    """What the course's tracker records at a repeated frame k: every row of a landmark also seen at
    k - 1 copies that row (`vislam.core.datasets.repeats`); the other rows are kept."""
    frames, ids, z = clean.frames_of_rows(), clean.landmark_ids, clean.pixels.copy()
    for k in sorted(repeated):
        ids_a, _ = clean.frame(k - 1)
        rows = np.flatnonzero((frames == k) & np.isin(ids, ids_a))
        for r in rows:
            z[r] = z[(frames == k - 1) & (ids == ids[r])][0]
    return Observations(clean.frame_ptr, ids, z)


def with_lag(clean: Observations, repeated: set[int]) -> Observations:
    """A tracker whose tracks lag: a track's row at frame k is its clean row at k - n, n the repeated
    frames after its first sighting up to k, so at a repeat every tracked row copies the last. (A row
    whose k - n the track did not see is left out.) Errors of a few pixels, common and inside the
    reprojection gate; not what the course's tracker does after a repeat (`with_repeats`)."""
    frames, ids, z = clean.frames_of_rows(), clean.landmark_ids, clean.pixels
    rows = []
    for lid in np.unique(ids):
        sel = np.flatnonzero(ids == lid)
        own = {int(k): z[i] for i, k in zip(sel, frames[sel])}
        first = min(own)
        for k in sorted(own):
            lag = sum(1 for j in repeated if first < j <= k)
            if k - lag in own:
                rows.append((k, lid, own[k - lag]))
    k, lid, px = zip(*rows)
    return Observations.from_triplets(clean.frame_ptr.size - 1, np.array(k), np.array(lid), np.array(px))


def with_jumps(dataset, fraction: float, rng) -> Observations:
    """A tracker that jumps to another point: for ``fraction`` of the landmarks seen in 6 frames or
    more, the rows after a frame j in the middle of the track follow the point on the same ray from the
    camera at j, 10-30% nearer or farther, with the row's own pixel noise. The track does not move in
    the image at j and drifts from its landmark's prediction with the parallax after it, so some of its
    sightings pass the gates (a model of the course tracker's tracks after a repeated frame, docs/datasets.md)."""
    obs, cam = dataset.observations, dataset.camera
    frames, ids, z = obs.frames_of_rows(), obs.landmark_ids, obs.pixels.copy()
    tracks = np.flatnonzero(np.bincount(ids) >= 6)
    for lid in rng.choice(tracks, size=int(round(fraction * len(tracks))), replace=False):
        rows = np.flatnonzero(ids == lid)
        j = frames[rows[len(rows) // 2]]
        centre = (dataset.gt_world_T_imu[j] @ cam.imu_T_cam)[:3, 3]
        m = dataset.gt_landmarks[lid]
        other = centre + (m - centre) * (1 + rng.choice([-1, 1]) * rng.uniform(0.1, 0.3))
        for r in rows[frames[rows] > j]:
            T = dataset.gt_world_T_imu[frames[r]]
            z[r] += cam.project(T, other) - cam.project(T, m)
    return Observations(obs.frame_ptr, ids, z)
