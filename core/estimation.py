"""What every estimator shares: the frame stream it consumes, the noise models and gates, and its output.

Estimators (`Estimator`) are fed one `Frame` at a time so that the bench runner can time each frame;
they know nothing about files, plotting or timing.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from vislam.core import chi2, se3
from vislam.core.datasets.base import Dataset


@dataclass(frozen=True)
class Frame:
    """Frame ``k`` at time ``t``; ``u`` (6,) with ``tau = t_k - t_{k-1}`` drives the step from ``k-1``
    (``tau = 0`` and ``u = 0`` for the first frame). ``landmark_ids`` (n,), ``pixels`` (n, 4)."""

    k: int
    t: float
    tau: float
    u: np.ndarray
    landmark_ids: np.ndarray
    pixels: np.ndarray


def frames(dataset: Dataset) -> Iterator[Frame]:
    """The dataset as a stream: the velocity of frame ``k-1`` moves the state to frame ``k``."""
    t, u = dataset.timestamps, dataset.velocities
    for k in range(dataset.num_frames):
        ids, px = dataset.observations.frame(k)
        if k == 0:
            yield Frame(0, float(t[0]), 0.0, np.zeros(6), ids, px)
        else:
            yield Frame(k, float(t[k]), float(t[k] - t[k - 1]), u[k - 1], ids, px)


def motion_increment(u: np.ndarray, tau: float) -> np.ndarray:
    """The measured body motion of a step, ``exp(tau u^)`` (4x4): the EKF's prediction and the smoother's between factor."""
    return se3.exp(float(tau) * np.asarray(u, dtype=float))


@dataclass(frozen=True)
class NoiseModel:
    """Noise models and gates shared by every backend, so that their estimates are comparable.

    Process noise is per second: the pose increment of a step of ``tau`` seconds has covariance
    ``W = tau * diag(process_noise)`` in the right-perturbation tangent ``[dp; dtheta]``
    (units m^2/s and rad^2/s). Pixel noise is iid on ``[uL, vL, uR, vR]``. A constant ``velocity_bias``
    (``vislam calibrate`` fits one) is subtracted from the measured velocities before any integration.
    """

    # Tuned on the synthetic drives: 4x the generator's white-noise density squared, to absorb its
    # velocity bias (which a white-noise model cannot represent).
    process_noise: tuple[float, ...] = (3.6e-3, 4e-4, 4e-4, 1e-6, 1e-6, 1e-6)
    pixel_sigma: float = 1.0  # px
    prior_sigma: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)  # first pose, m and rad
    min_disparity: float = 0.5  # px; observations at or below are never used
    max_depth: float = 120.0  # m; farther triangulations are never used
    init_max_depth: float | None = None  # m; see `DelayedInitialisation` (None: initialise at the first sighting)
    init_sightings: int = 1  # a landmark enters at its n-th valid sighting, placed by all n; see `DelayedInitialisation`
    velocity_bias: tuple[float, ...] = (0.0,) * 6  # [v; w] subtracted from the measured body velocities

    def __post_init__(self):
        if len(self.process_noise) != 6 or min(self.process_noise) < 0:
            raise ValueError(f"process_noise must be 6 values >= 0, got {self.process_noise}")
        if len(self.prior_sigma) != 6 or min(self.prior_sigma) <= 0:
            raise ValueError(f"prior_sigma must be 6 values > 0, got {self.prior_sigma}")
        if not self.pixel_sigma > 0:
            raise ValueError(f"pixel_sigma must be > 0 px, got {self.pixel_sigma}")
        if self.min_disparity < 0 or not self.max_depth > 0:
            raise ValueError("min_disparity must be >= 0 px and max_depth > 0 m")
        if len(self.velocity_bias) != 6 or not np.all(np.isfinite(self.velocity_bias)):
            raise ValueError(f"velocity_bias must be 6 finite values, got {self.velocity_bias}")
        d = self.init_max_depth
        if d is not None and (isinstance(d, bool) or not isinstance(d, numbers.Real) or not d > 0):
            raise ValueError(f"init_max_depth must be a number > 0 m or None, got {d!r}")
        n = self.init_sightings
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"init_sightings must be an integer >= 1, got {n!r}")
        if n > 1 and d is not None:
            raise ValueError("init_sightings > 1 and init_max_depth are two rules for the same choice: set one")

    def corrected(self, u: np.ndarray) -> np.ndarray:
        """The measured body velocity ``u = [v; w]`` less the fitted ``velocity_bias`` (what every backend integrates)."""
        return np.asarray(u, dtype=float) - np.asarray(self.velocity_bias, dtype=float)

    def W(self, tau: float) -> np.ndarray:
        return tau * np.diag(self.process_noise)

    @property
    def prior_covariance(self) -> np.ndarray:
        return np.diag(np.square(self.prior_sigma))


def repeated_rows(ids: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Rows of a frame that repeat a landmark: of its rows that pass the gates (``ok``), only the first is used."""
    valid = np.flatnonzero(ok)
    repeat = np.zeros(len(ids), dtype=bool)
    repeat[valid] = True
    repeat[valid[np.unique(np.asarray(ids)[valid], return_index=True)[1]]] = False
    return repeat


FIT_PROBABILITY = 0.999  # DelayedInitialisation: the held sightings' fit test, at the EKF's default outlier test


class DelayedInitialisation:
    """When a landmark enters the state, and from which pixels it is triangulated: the rule of
    ``NoiseModel.init_max_depth`` or of ``NoiseModel.init_sightings`` (both backends apply it to the
    same sightings: valid, one per landmark and frame).

    A stereo triangulation far away is far from Gaussian (depth ``fsu b / d`` with 1 px of disparity
    noise is ~16% off at 60 m), and a filter linearises at it.

    - ``init_max_depth``: initialising only sightings that pass a depth test would bias the first
      estimate, since the sighting picked is the one whose disparity noise made the point look nearer.
      So a landmark becomes *eligible* at a valid sighting triangulated within ``init_max_depth`` and is
      initialised from its next valid sighting, whose noise is independent of that choice; the
      sightings before are not used.
    - ``init_sightings = n > 1``: the landmark is held until its n-th valid sighting and then starts at
      the Gauss-Newton point of all n (:meth:`StereoCamera.triangulate_views`, each earlier sighting at
      the backend's estimate of its pose). Only the n-th sighting's information enters: the EKF
      linearises its triangulation covariance at that point (:meth:`initial_pixels`), and the smoother
      adds the n-th sighting's factor with that point as the initial estimate. The earlier sightings
      place the landmark and are otherwise discarded, so the stated covariance leaves their information
      out. A linearisation point whose error is not the current pixels' keeps the depth information
      ``~ d^4`` from being largest where the noise made the point look nearer (the README at dd049b8, Monte Carlo).

    The EKF also calls :meth:`forget` for a landmark it retires, so that a re-initialisation waits again.
    """

    def __init__(self, camera, noise: NoiseModel):
        self.camera, self.init_max_depth, self.init_sightings = camera, noise.init_max_depth, noise.init_sightings
        self.pixel_var = float(noise.pixel_sigma) ** 2
        self._fit_limit = chi2.quantile(FIT_PROBABILITY, 4 * self.init_sightings - 3) if self.init_sightings > 1 else None
        self._eligible = np.zeros(0, dtype=bool)  # by landmark id
        self._held: dict[int, list[tuple[int, np.ndarray]]] = {}  # id -> earlier sightings (frame, pixels)

    def ready(self, ids: np.ndarray, z: np.ndarray, k: int | None = None) -> np.ndarray:
        """For valid sightings ``z`` (n, 4) of distinct landmarks ``ids`` (n,) not in the state, in frame
        ``k`` (needed with ``init_sightings > 1``): may each initialise now? Call once per sighting."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.init_sightings > 1:
            if k is None:
                raise ValueError("init_sightings > 1 needs the frame of the sightings")
            out = np.zeros(len(ids), dtype=bool)
            for j, (landmark_id, pixels) in enumerate(zip(ids.tolist(), np.asarray(z, dtype=float))):
                held = self._held.setdefault(landmark_id, [])
                out[j] = len(held) + 1 >= self.init_sightings
                if not out[j]:
                    held.append((int(k), pixels.copy()))
            return out
        if self.init_max_depth is None:
            return np.ones(len(ids), dtype=bool)
        if len(ids) and ids.max() >= len(self._eligible):
            grown = np.zeros(max(int(ids.max()) + 1, 2 * len(self._eligible)), dtype=bool)
            grown[: len(self._eligible)] = self._eligible
            self._eligible = grown
        ready = self._eligible[ids].copy()
        self._eligible[ids[self.camera.depth(np.asarray(z, dtype=float)) <= self.init_max_depth]] = True
        return ready

    def initial_pixels(self, ids: np.ndarray, z: np.ndarray, world_T_imu: np.ndarray, pose_of) -> tuple[np.ndarray, int]:
        """Pixels (n, 4) from which to triangulate the landmarks ``ids`` that :meth:`ready` let in, seen
        as ``z`` from ``world_T_imu``, and how many fell back to ``z`` because their sightings do not fit one point.

        ``z`` itself, or with ``init_sightings > 1`` the projection into the current camera of the
        Gauss-Newton point of all their sightings (the earlier ones at ``pose_of(frame)``), whose stereo
        triangulation is that point. The point must fit them: ``sum |r|^2 / sigma^2 <=
        chi2_{4n-3}^-1(FIT_PROBABILITY)`` (4 pixels per sighting, 3 parameters), else, or when the point
        does not project with positive disparity, ``z``. Releases the held sightings."""
        z = np.asarray(z, dtype=float)
        if self.init_sightings == 1:
            return z, 0
        out, discarded = z.copy(), 0
        for j, landmark_id in enumerate(np.asarray(ids, dtype=np.int64).tolist()):
            held = self._held.pop(landmark_id, [])
            if not held:
                continue
            poses = np.array([pose_of(frame) for frame, _ in held] + [world_T_imu])
            pixels = np.array([p for _, p in held] + [z[j]])
            m0 = self.camera.triangulate(world_T_imu, z[j:j + 1], 1.0)[0][0]
            point = self.camera.triangulate_views(poses, pixels, m0)
            predicted = np.array([self.camera.project(T, point[None])[0] for T in poses])
            projected = predicted[-1]  # into the current camera
            if not np.sum((pixels - predicted) ** 2) / self.pixel_var <= self._fit_limit:
                discarded += 1  # the sightings do not fit one point (an outlier, or a tracker's repeated frame)
            elif np.all(np.isfinite(projected)) and self.camera.disparity(projected) > 0:
                out[j] = projected
        return out, discarded

    def forget(self, ids: np.ndarray) -> None:
        """Make ``ids`` wait again (for a near sighting, or for ``init_sightings`` new sightings)."""
        ids = np.asarray(ids, dtype=np.int64)
        self._eligible[ids[ids < len(self._eligible)]] = False
        for landmark_id in ids.tolist():
            self._held.pop(landmark_id, None)


@dataclass
class Estimate:
    """What an estimator returns: poses per input frame, landmarks by id, and its own counters.

    ``world_T_imu`` (T, 4, 4) is the estimate of each pose right after its own frame (the online
    estimate); ``smoothed_world_T_imu`` is the final smoothed one where a backend has it.
    ``pose_cov`` (T, 6, 6) is in ``[dp; dtheta]`` (right perturbation); ``landmark_cov`` (L, 3, 3).
    """

    world_T_imu: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    pose_cov: np.ndarray | None = None
    landmark_cov: np.ndarray | None = None
    smoothed_world_T_imu: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    per_frame: dict = field(default_factory=dict)  # arrays of length T, e.g. NIS per frame


@runtime_checkable
class Estimator(Protocol):
    """What vislam runs, its own backends and a user's: built as ``Class(camera, world_T_imu0, noise)``
    (the dataset's `StereoCamera`, its first pose (4, 4) and the `NoiseModel`), fed ``process(frame)``
    for every `Frame` in order, then asked once for ``result()``: an `Estimate` with a pose per frame
    (pose and landmark covariances where it has them). `vislam.EKF` and `vislam.ISAM2Smoother` follow
    it; ``--estimator MODULE:CLASS`` runs a user's class (`vislam.bench.plugin`)."""

    def process(self, frame: Frame) -> None: ...

    def result(self) -> Estimate: ...
