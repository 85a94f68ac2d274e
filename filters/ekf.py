"""The SE(3) EKF of the course write-ups: dead reckoning, landmark mapping and full visual-inertial SLAM.

Prediction (:func:`vislam.filters.prediction.motion`): ``mu <- mu exp(tau u^)``, ``Sigma_pose <- A Sigma_pose A^T + W``
and ``Sigma_{pose,m} <- A Sigma_{pose,m}`` with ``A = exp(-tau ad(u))``; ``W = tau diag(process_noise)``
(per second, :class:`vislam.core.estimation.NoiseModel`). Update with all accepted observations of a frame at
once, ``z = M pi(cam_T_imu T^-1 m)`` (:mod:`vislam.filters.ekf_update`), behind an innovation gate and a
posterior residual test (`EKFConfig`); the pose is corrected on the right,
``mu <- mu exp((K r)_pose^)``, the landmarks additively (with the invariant error, below, the whole state
is corrected on the left instead).

Cost is bounded by the landmarks in view: a landmark is marginalised by dropping its rows and
columns, which is exact for a Gaussian, right after its last sighting when the dataset says which
that is (``last_sightings``; the bench runner passes it), else after ``retire_after`` frames without
an accepted sighting. As long as a retired landmark is never observed again, the trajectory and the
active landmarks are therefore identical to those of the joint EKF that keeps every landmark; a
retired landmark keeps its estimate at retirement (the joint EKF would still move it through its
correlation with the pose). Under ``retire_after`` a retired id that is seen again is re-initialised
as a new landmark and counted. So is one that the dataset says will be seen again but that had to
leave a state holding more than ``max_landmarks``, the longest unseen first: this bounds the state on
drives that come back to old landmarks (the 10.npz-sized drive held up to 5,280 state rows, and took
464 s for its first 1,500 frames, when each landmark stayed until its last sighting), while the
landmarks a drive sees again after a long gap stay (0020.npz, whose standard EKF went from 6.57 m to
9.76 m when a landmark left after 100 unseen frames).

First-estimates Jacobians (``EKFConfig(linearisation="fej")``, SLAM only; Huang, Mourikis & Roumeliotis,
"Observability-based rules for designing consistent EKF SLAM estimators", IJRR 2010). A global transform ``T -> G T``,
``m -> G m`` (``G = exp(g^)``) leaves every measurement unchanged, so its direction in the state,
``N = [Ad(mu^-1); [I, -m_j^] per landmark] g``, is unobservable: ``h(G T, G m) = h(T, m)`` gives
``H_pose Ad(mu^-1) + H_m [I, -m^] = 0`` when H and N are evaluated at the same ``(mu, m)``. The standard
filter evaluates H at means that move from frame to frame, so N leaves the nullspace of H and the filter
gains information along it (overconfidence). With FEJ:

- ``H_pose``, ``H_m`` at the predicted pose (as always) and the landmark's *first estimate* (its mean at
  initialisation); the residual stays ``z - h(mu, m)`` at the current mean.
- after an update ``mu+ = mu exp(delta^)``, the pose rows of P are carried from the tangent at ``mu`` into
  the tangent at ``mu+`` with ``Ad(exp(-delta^))``, the one linear map with ``Ad(exp(-delta^)) Ad(mu^-1) =
  Ad(mu+^-1)`` (it equals the exact reset Jacobian ``J_r(delta)`` to first order; the standard filter uses
  ``I``). As ``A = Ad(exp(tau u^)^-1)`` does not depend on the state, prediction then carries N exactly,
  and the two together are Huang's ``Phi(x_{k+1|k}, x_{k|k-1}) = Ad(mu_{k+1|k}^-1 mu_{k|k-1})``.
- landmarks are initialised after that reset, from ``mu+``: ``Hx Ad(mu+^-1) = [I, -m^]`` with ``m = mu+ s``,
  the new rows of N at the first estimate ``m``.

With ``landmark_init="constant"`` (``Hx = 0``) the landmark prior itself is information on G.

Invariant error (``linearisation="invariant"``, SLAM only; :mod:`vislam.filters.invariant`): the error of the
whole state is taken on SE_{K+1}(3), ``X = exp(xi^) X_hat``. Its unobservable directions are constant
and its error transition is the identity, so the nullspace holds with every Jacobian at the current
estimate. ``P`` is then in the left-error coordinates (``[rho_p; phi]``, ``rho_j``); ``result()`` converts
back to the course's right perturbation and to Cartesian landmark covariances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vislam.core import chi2, se3
from vislam.core.camera import StereoCamera
from vislam.core.estimation import DelayedInitialisation, Estimate, Frame, NoiseModel, repeated_rows
from vislam.filters import ekf_update as upd
from vislam.filters import invariant
from vislam.filters.prediction import motion

MODES = ("deadreckon", "mapping", "slam")
LANDMARK_INITS = ("unscented", "triangulation", "constant")
LINEARISATIONS = ("standard", "fej", "invariant")
STAT_KEYS = ("observations", "observations_used", "gated_disparity_depth", "duplicate_observations", "gated_chi2",
             "gated_posterior", "behind_camera", "tracks_ended", "ignored_ended_tracks",
             "sightings_before_initialisation", "inconsistent_sightings",
             "landmarks_initialised", "landmarks_reinitialised", "landmarks_retired",
             "numerical_failures")
_UNSEEN, _ACTIVE, _RETIRED, _ENDED = 0, 1, 2, 3  # _ENDED: retired, and its id's later sightings are ignored


@dataclass(frozen=True)
class EKFConfig:
    """Filter settings; the noise models and the disparity/depth gates are in :class:`NoiseModel`.

    - ``mode``: ``"deadreckon"`` (prediction only), ``"mapping"`` (pose from the prediction, each
      landmark its own 3x3 covariance, updated independently) or ``"slam"`` (joint pose + landmarks).
    - ``landmark_init``: ``"triangulation"`` (stereo triangulation at the first valid sighting, or the one
      :class:`vislam.core.estimation.DelayedInitialisation` picks, at the point it gives, with covariance
      ``G R G^T + Hx Sigma_pose Hx^T`` and cross-covariance ``Hx Sigma_pose,.``; in mapping mode the pose is
      given, so only ``G R G^T``), ``"unscented"`` (the same with the point and ``G R G^T`` replaced by the
      unscented transform's moments of the triangulation, :meth:`StereoCamera.unscented_triangulation`,
      and ``Hx`` at that point: far landmarks start farther and less certain, as their pixels admit) or
      ``"constant"`` (``landmark_init_var I``, uncorrelated; course: 5e-3).
    - ``landmark_init_var``: m^2 per axis, used by ``"constant"`` only.
    - ``chi2_probability``: per-observation Mahalanobis gate ``d2 <= chi2_4^-1(p)`` with the
      observation's own 4x4 innovation covariance; ``None`` disables it (and the posterior test).
    - ``posterior_gate`` (SLAM mode): after the update, an observation whose residual at the updated
      mean, ``e = z - h(x+)``, fails ``e^T R^-1 e <= chi2_4^-1(p)`` is dropped and the update redone
      from the prior without it, until none fails (``gated_posterior``). The innovation gate judges an
      observation against ``S = H P H^T + R``, wide while the pose is uncertain, so an outlier can pass
      it and pull the pose; at the posterior the other observations have fixed the pose. For an inlier
      ``e ~ R S^-1 r`` has covariance ``R - H P+ H^T <= R``, so the test drops one with probability at
      most ``1 - p``: the post-fit residual test of GNSS Kalman filtering, at the innovation gate's ``p``.
    - ``end_failed_tracks``: a sighting that fails the innovation gate or the posterior test ends its
      track. The landmark is marginalised at once (what the filter learnt of it stays in the map) and
      the id's later sightings are ignored (``tracks_ended``, ``ignored_ended_tracks``). A tracker
      that loses its point can go on under the same id at another one (the course tracker does after
      each repeated frame, `vislam.core.datasets.repeats`); every later sighting then disagrees with
      the landmark by about the same offset, so one failure predicts the next, and gated one at a time
      the sightings that squeeze in pull the pose. An inlier fails with probability at most ``1 - p``
      per sighting (the gates' own rate), so a true track loses its tail that rarely. VIO filters do
      the same with a landmark whose chi-square test fails (OpenVINS marginalises a SLAM feature once
      its update fails more than once).
    - ``retire_after``: frames without an accepted sighting after which a landmark is marginalised (its
      rows and columns dropped, last mean and covariance kept in the map) when the filter is not told
      each landmark's last sighting; ``None`` keeps every landmark.
    - ``max_landmarks``: the most landmarks the state holds; beyond it those whose latest accepted
      sighting is oldest are marginalised, even when a sighting is still to come (module docstring).
      A compute budget (an update costs the square of the state); ``None`` keeps every landmark to its
      last sighting.
    - ``min_predicted_depth``: m; an observation whose landmark is predicted at a smaller depth in the
      left camera (behind it, or so close that the Jacobian blows up) is never used (``behind_camera``).
    - ``joseph``: Joseph-form covariance update instead of ``P - K S K^T`` (both symmetrised).
    - ``linearisation`` (SLAM mode only, ignored otherwise; module docstring): ``"standard"`` (the course's
      EKF, Jacobians at the current means), ``"fej"`` (first-estimates Jacobians) or ``"invariant"`` (the
      right-invariant error). Both alternatives keep the global transform unobservable, which the standard
      EKF does not (it becomes overconfident on long drives). FEJ helps only when first estimates are
      good: with far landmarks it is worse than the standard EKF unless ``NoiseModel.init_max_depth``
      keeps far first estimates out (the Monte Carlo table of the README at dd049b8).
    """

    mode: str = "slam"
    landmark_init: str = "unscented"
    landmark_init_var: float = 5e-3
    chi2_probability: float | None = 0.999
    posterior_gate: bool = True
    end_failed_tracks: bool = True
    retire_after: int | None = 3
    max_landmarks: int | None = 500
    min_predicted_depth: float = 0.1
    joseph: bool = False
    linearisation: str = "standard"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"EKF mode must be one of {MODES}, got {self.mode!r}")
        if self.linearisation not in LINEARISATIONS:
            raise ValueError(f"linearisation must be one of {LINEARISATIONS}, got {self.linearisation!r}")
        if self.landmark_init not in LANDMARK_INITS:
            raise ValueError(f"landmark_init must be one of {LANDMARK_INITS}, got {self.landmark_init!r}")
        if not self.landmark_init_var > 0:
            raise ValueError(f"landmark_init_var must be positive, got {self.landmark_init_var}")
        if self.chi2_probability is not None:
            chi2.quantile(self.chi2_probability, 4)  # validates the range
        for name in ("retire_after", "max_landmarks"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 or None, got {getattr(self, name)}")
        if not self.min_predicted_depth >= 0:
            raise ValueError(f"min_predicted_depth must be >= 0 m, got {self.min_predicted_depth}")

    @property
    def chi2_gate(self) -> float:
        return np.inf if self.chi2_probability is None else chi2.quantile(self.chi2_probability, 4)


class EKF:
    """The filter as an `Estimator`: feed frames in order with :meth:`process`, read :meth:`result`.

    State: the pose ``mu`` with the joint covariance ``P`` (pose rows first, then 3 rows per active
    landmark in the order of ``_active``; in the left-error coordinates of :mod:`vislam.filters.invariant` with
    ``linearisation="invariant"``) in SLAM mode; the 6x6 pose covariance only otherwise.
    Landmark means (and, outside SLAM or once retired, their 3x3 covariances) live in arrays indexed
    by landmark id.
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel(),
                 config: EKFConfig = EKFConfig(), last_sightings: np.ndarray | None = None):
        """``last_sightings``: by landmark id, the last frame with a row of it, as a file dataset knows
        (`Observations.last_sightings`). With it a landmark is marginalised right after its last
        sighting, so one seen again after a gap stays one variable (as in the smoother) and the
        filter equals the joint EKF that keeps every landmark; ``retire_after`` is for streams
        whose future is unknown."""
        self.camera, self.noise, self.config = camera, noise, config
        self._last_sightings = None if last_sightings is None else np.asarray(last_sightings, dtype=np.int64)
        self._pixel_var = float(noise.pixel_sigma) ** 2
        self._gate = config.chi2_gate
        self._initialisation = DelayedInitialisation(camera, noise)
        slam = config.mode == "slam"
        self._fej = slam and config.linearisation == "fej"
        self._invariant = slam and config.linearisation == "invariant"
        self.mu = np.asarray(world_T_imu0, dtype=float).copy()
        self.P = invariant.pose_from_right(self.mu, noise.prior_covariance) if self._invariant else noise.prior_covariance
        self._active = np.zeros(0, dtype=np.int64)  # active landmark ids, in state order (SLAM)
        self._status = np.zeros(0, dtype=np.int8)  # by id: unseen / active / retired / ended
        self._last_seen = np.zeros(0, dtype=np.int64)
        self._mean = np.zeros((0, 3))
        self._first = np.zeros((0, 3))  # by id: the mean at initialisation (FEJ linearisation point)
        self._cov = np.zeros((0, 3, 3))  # mapping: the state; SLAM: retired landmarks only
        self._slot = np.zeros(0, dtype=np.int64)  # by id: index in _active
        self.stats = dict.fromkeys(STAT_KEYS, 0)
        self._poses, self._pose_covs, self._nis, self._nis_dof, self._state_dim = [], [], [], [], []

    # --- the frame loop ---------------------------------------------------------------------------

    def process(self, frame: Frame) -> None:
        if frame.k > 0:
            self._predict(self.noise.corrected(frame.u), frame.tau)
        nis, dof = 0.0, 0
        if self.config.mode != "deadreckon" and len(frame.landmark_ids):
            ids = np.asarray(frame.landmark_ids, dtype=np.int64)
            nis, dof = self._observe(frame.k, ids, np.asarray(frame.pixels, dtype=float))
        self._poses.append(self.mu.copy())
        pose_cov = self.P[:6, :6]
        self._pose_covs.append(invariant.pose_to_right(self.mu, pose_cov) if self._invariant else pose_cov.copy())
        self._nis.append(nis)
        self._nis_dof.append(dof)
        self._state_dim.append(len(self.P))

    def _predict(self, u: np.ndarray, tau: float) -> None:
        """``Sigma <- F Sigma F^T + W`` with ``F = diag(A, I)``: only the pose rows and columns change.
        Invariant error: ``Sigma <- Sigma + G W G^T``, ``G = Ad_{X_hat}`` on the pose noise (every row changes)."""
        self.mu, A = motion(self.mu, u, tau)
        P = self.P
        if self._invariant:
            # W is diagonal: G W G^T = B B^T with B = G sqrt(W), which numpy computes exactly symmetric
            B = invariant.noise_jacobian(self.mu, self._mean[self._active]) * np.sqrt(np.diag(self.noise.W(tau)))
            P += B @ B.T
            return
        upd.transform_pose(P, A)
        P[:6, :6] += self.noise.W(tau)
        P[:6, :6] = 0.5 * (P[:6, :6] + P[:6, :6].T)

    def _observe(self, k: int, ids: np.ndarray, z: np.ndarray) -> tuple[float, int]:
        """Gate, update with the landmarks in the state, initialise the new ones, retire the stale ones."""
        self._grow(int(ids.max()) + 1)
        self.stats["observations"] += len(ids)
        ok = self.camera.valid(z, self.noise.min_disparity, self.noise.max_depth)
        self.stats["gated_disparity_depth"] += int(np.count_nonzero(~ok))
        repeat = repeated_rows(ids, ok)
        ok &= ~repeat
        self.stats["duplicate_observations"] += int(np.count_nonzero(repeat))
        status = self._status[ids]
        ended = ok & (status == _ENDED)
        self.stats["ignored_ended_tracks"] += int(np.count_nonzero(ended))
        ok &= ~ended
        active = status == _ACTIVE
        use = active & ok
        nis, dof, used, failed = self._update(ids[use], z[use]) if use.any() else (0.0, 0, ids[:0], ids[:0])
        self._last_seen[used] = k  # accepted sightings only, as the smoother counts them
        if self.config.end_failed_tracks and len(failed):
            self._retire(np.isin(self._active, failed))
            self._status[failed] = _ENDED
            self.stats["tracks_ended"] += len(failed)
        new = ok & ~active
        if new.any():
            waiting = np.flatnonzero(new)[~self._initialisation.ready(ids[new], z[new], k)]
            new[waiting] = False
            self.stats["sightings_before_initialisation"] += len(waiting)
        if new.any():
            self._initialise(k, ids[new], z[new], status[new] == _RETIRED)
        if self._last_sightings is not None:
            self._retire(self._last_sightings[self._active] <= k)
        elif self.config.retire_after is not None:
            self._retire(self._last_seen[self._active] <= k - self.config.retire_after)
        cap = self.config.max_landmarks
        if cap is not None and self._active.size > cap:  # the longest unseen go
            old = np.zeros(self._active.size, dtype=bool)
            old[np.argsort(self._last_seen[self._active], kind="stable")[: self._active.size - cap]] = True
            self._retire(old)
        return nis, dof

    def _update(self, ids: np.ndarray, z: np.ndarray) -> tuple[float, int, np.ndarray, np.ndarray]:
        """The update with the sightings of landmarks in the state: NIS, its dof, the ids used and the
        ids whose sightings failed the gates (none after a numerical failure)."""
        depth = self.camera.world_to_camera(self.mu, self._mean[ids])[:, 2]
        front = depth > self.config.min_predicted_depth
        self.stats["behind_camera"] += int(np.count_nonzero(~front))
        ids, z = ids[front], z[front]
        if not len(ids):
            return 0.0, 0, ids, ids
        m = self._mean[ids]
        if self._invariant:
            z_hat, H_pose, H_landmark = invariant.jacobians(self.camera, self.mu, m)
        else:
            z_hat, H_pose, H_landmark = self.camera.jacobians(self.mu, self._first[ids] if self._fej else m)
        if self._fej:  # Jacobians at the first estimates, the residual at the current mean
            z_hat = self.camera.project(self.mu, m)
        r = z - z_hat
        try:
            if self.config.mode == "slam":
                nis, inside, keep = self._joint_update(ids, z, r, H_pose, H_landmark)
            else:
                nis, keep = self._mapping_update(ids, r, H_landmark)
                inside = keep
        except np.linalg.LinAlgError:
            self.stats["numerical_failures"] += 1  # the frame's update is skipped; the state is untouched
            return 0.0, 0, ids[:0], ids[:0]
        used = int(np.count_nonzero(keep))
        self.stats["observations_used"] += used
        self.stats["gated_chi2"] += len(keep) - int(np.count_nonzero(inside))
        self.stats["gated_posterior"] += int(np.count_nonzero(inside)) - used
        return nis, 4 * used, ids[keep], ids[~keep]

    def _joint_update(self, ids, z, r, H_pose, H_landmark) -> tuple[float, np.ndarray, np.ndarray]:
        """The joint update with the rows that pass the innovation gate and then the posterior test
        (`EKFConfig.posterior_gate`): its NIS, the rows inside the gate and the rows used."""
        rows = upd.landmark_rows(self._slot[ids])
        S = upd.observation_covariances(self.P, H_pose, H_landmark, rows, self._pixel_var)
        inside = upd.mahalanobis(S, r) <= self._gate
        keep = inside.copy()
        while keep.any():
            dx, P, nis = upd.joint_update(self.P, H_pose[keep], H_landmark[keep], rows[keep], r[keep],
                                          self._pixel_var, self.config.joseph)
            if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(P))):
                raise np.linalg.LinAlgError("non-finite EKF update")
            mu, means = self._corrected(dx)
            if not self.config.posterior_gate:
                break
            e = z[keep] - self.camera.project(mu, means[self._slot[ids[keep]]])
            fails = ~(np.einsum("ni,ni->n", e, e) <= self._gate * self._pixel_var)  # NaN (behind the camera) fails
            if not fails.any():
                break
            keep[np.flatnonzero(keep)[fails]] = False
        if not keep.any():
            return 0.0, inside, keep
        self.mu, self._mean[self._active] = mu, means
        if self._fej:  # into the tangent at the new mean, nullspace-preserving (module docstring)
            upd.transform_pose(P, se3.adjoint(se3.exp(-dx[:6])))
        self.P = P
        return nis, inside, keep

    def _corrected(self, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose and the active landmarks' means after the correction ``dx`` (module docstring)."""
        if self._invariant:
            return invariant.correct(self.mu, self._mean[self._active], dx)
        return self.mu @ se3.exp(dx[:6]), self._mean[self._active] + dx[6:].reshape(-1, 3)

    def _mapping_update(self, ids, r, H_landmark) -> tuple[float, np.ndarray]:
        dm, P, d2 = upd.independent_updates(self._cov[ids], H_landmark, r, self._pixel_var, self.config.joseph)
        if not (np.all(np.isfinite(dm)) and np.all(np.isfinite(P))):
            raise np.linalg.LinAlgError("non-finite EKF update")
        keep = d2 <= self._gate
        self._mean[ids[keep]] += dm[keep]
        self._cov[ids[keep]] = P[keep]
        return float(d2[keep].sum()), keep

    def _initialise(self, k: int, ids: np.ndarray, z: np.ndarray, again: np.ndarray) -> None:
        """Stereo triangulation from the current (updated) pose; see `EKFConfig.landmark_init` (and
        `DelayedInitialisation.initial_pixels` for the pixels it linearises at)."""
        z, inconsistent = self._initialisation.initial_pixels(ids, z, self.mu, self._poses.__getitem__)
        self.stats["inconsistent_sightings"] += inconsistent
        m, pixel_cov, Hx = self.camera.triangulate(self.mu, z, self._pixel_var, unscented=self.config.landmark_init == "unscented")
        n = len(ids)
        if self.config.landmark_init == "constant":
            pixel_cov = np.broadcast_to(self.config.landmark_init_var * np.eye(3), (n, 3, 3))
            Hx = invariant.initialisation_jacobian(m, triangulated=False) if self._invariant else np.zeros((n, 3, 6))
        elif self._invariant:
            Hx = invariant.initialisation_jacobian(m)
        if self.config.mode == "slam":
            self.P = upd.augment(self.P, Hx, pixel_cov)
            self._slot[ids] = len(self._active) + np.arange(n)
        else:
            self._cov[ids] = pixel_cov
        self._active = np.concatenate([self._active, ids])
        self._mean[ids] = self._first[ids] = m
        self._status[ids] = _ACTIVE
        self._last_seen[ids] = k
        self.stats["landmarks_reinitialised"] += int(np.count_nonzero(again))
        self.stats["landmarks_initialised"] += int(np.count_nonzero(~again))

    def _retire(self, old: np.ndarray) -> None:
        """Marginalise the active landmarks where ``old`` (a mask over them): drop their rows and columns."""
        if not old.any():
            return
        gone, kept = self._active[old], self._active[~old]
        if self.config.mode == "slam":
            self._cov[gone] = self._landmark_blocks(gone)
            keep_rows = np.concatenate([np.arange(6), upd.landmark_rows(self._slot[kept]).ravel()])
            self.P = self.P[np.ix_(keep_rows, keep_rows)]
            self._slot[kept] = np.arange(len(kept))
        self._active = kept
        self._status[gone] = _RETIRED
        self._initialisation.forget(gone)  # a re-initialisation waits for a near sighting again
        self.stats["landmarks_retired"] += len(gone)

    # --- bookkeeping ------------------------------------------------------------------------------

    def _landmark_blocks(self, ids: np.ndarray) -> np.ndarray:
        """Cartesian 3x3 covariances of active landmarks."""
        rows = upd.landmark_rows(self._slot[ids])
        if self._invariant:
            return invariant.landmark_covariances(self.P, rows, self._mean[ids])
        return self.P[rows[:, :, None], rows[:, None, :]]

    def _grow(self, size: int) -> None:
        """Make the by-id arrays hold ids below ``size`` (capacity doubles)."""
        have = len(self._status)
        if size <= have:
            return
        extra = max(size, 2 * have) - have
        self._status = np.concatenate([self._status, np.zeros(extra, dtype=np.int8)])
        self._last_seen = np.concatenate([self._last_seen, np.zeros(extra, dtype=np.int64)])
        self._slot = np.concatenate([self._slot, np.zeros(extra, dtype=np.int64)])
        self._mean = np.concatenate([self._mean, np.zeros((extra, 3))])
        self._first = np.concatenate([self._first, np.zeros((extra, 3))])
        self._cov = np.concatenate([self._cov, np.zeros((extra, 3, 3))])

    def result(self) -> Estimate:
        """Poses and 6x6 covariances per frame; every landmark ever initialised (active: current, retired: last)."""
        cov = self._cov.copy()
        if self.config.mode == "slam" and len(self._active):
            cov[self._active] = self._landmark_blocks(self._active)
        ids = np.flatnonzero(self._status != _UNSEEN)
        return Estimate(
            world_T_imu=np.array(self._poses), landmark_ids=ids, landmarks=self._mean[ids].copy(),
            pose_cov=np.array(self._pose_covs), landmark_cov=cov[ids],
            stats={key: int(value) for key, value in self.stats.items()},
            per_frame={"nis": np.array(self._nis), "nis_dof": np.array(self._nis_dof, dtype=np.int64),
                       "state_dim": np.array(self._state_dim, dtype=np.int64)})
