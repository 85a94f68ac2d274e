"""GTSAM iSAM2 smoother over the EKF's landmarks, and the batch reference solve.

Both smoothers consume the same `Frame` stream as the EKF and build the same graph (see
:mod:`vislam.smoothers.graph`): a Pose3 ``X(k) = world_T_imu`` per frame, a prior on ``X(0)``, one
``BetweenFactorPose3`` per step with the EKF's ``W(tau)``, and one ``GenericStereoFactor3D`` per
accepted stereo observation of landmark ``L(id)``.

Observations pass the EKF's gates (:meth:`StereoCamera.valid`: disparity and depth) and, for a
landmark already in the graph, a predicted-reprojection check at the predicted pose of the frame
(the point must lie in front of the camera and its reprojection error must pass a chi-square test,
``ISAM2Config.reprojection_probability``). A new landmark is triangulated from the predicted pose of
its first accepted sighting (with ``NoiseModel.init_max_depth``, the EKF's rule of
:class:`vislam.core.estimation.DelayedInitialisation` picks that sighting).

The iSAM2 smoother never aborts: GTSAM raises ``RuntimeError`` for indeterminate systems (and, with
``throwCheirality``, for points behind the camera), and a failed ``update`` leaves the ISAM2 object
unusable. On an exception the smoother drops the landmark GTSAM names (or, when it names none, this
frame's new stereo factors), rebuilds a fresh ISAM2 from the accumulated factors and the last
estimate, and counts everything in ``Estimate.stats``.

Bounded memory (``ISAM2Config.fixed_lag``): every ``marginalize_every`` frames, poses older than the
lag and the landmarks last seen before it (given ``last_sightings``, only those never seen again) are
marginalised exactly (at the current linearisation point) into ``LinearContainerFactor``s on the remaining variables, and iSAM2 is rebuilt over the
window. Their last estimates are kept for the smoothed outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from vislam.core import chi2, se3
from vislam.core.camera import StereoCamera
from vislam.core.estimation import DelayedInitialisation, Estimate, Frame, NoiseModel, motion_increment, repeated_rows
from vislam.smoothers import graph as G
from vislam.smoothers.graph import L, X

_COUNTERS = (
    "frames",
    "observations",  # stereo observations received
    "factors_added",  # stereo factors in the graph (ever added)
    "landmarks_added",
    "gated_disparity_depth",  # camera.valid: disparity <= min_disparity or depth > max_depth
    "behind_camera",  # existing landmark behind (or too close to) the camera at the predicted pose
    "gated_reprojection",  # existing landmark fails the predicted-reprojection chi-square test
    "ignored_dropped_landmark",  # observation of a landmark dropped by a recovery
    "ignored_marginalized_landmark",  # observation of a landmark already marginalised (fixed lag)
    "duplicate_observations",  # a second observation of one landmark in one frame
    "sightings_before_initialisation",  # NoiseModel.init_max_depth: sightings before a landmark may enter
    "dropped_factors",  # stereo factors removed by recoveries
    "dropped_landmarks",
    "dropped_degenerate",  # of which: behind every camera observing them when a rebuild was needed
    "forced_relinearizations",  # extra updates, see ISAM2Config.relinearize_landmark_m
    "recoveries",  # failed updates recovered by dropping factors and rebuilding
    "last_resort_rebuilds",  # recoveries that kept only the pose chain
    "failed_marginalizations",  # fixed lag: an elimination that failed (the window is kept as it is)
    "failed_marginal_covariances",  # result(marginal_ids): a landmark whose covariance GTSAM could not give
    "rebuilds",  # fresh ISAM2 objects built (recoveries and marginalisations)
    "marginalizations",
    "marginalized_poses",
    "marginalized_landmarks",
)


@dataclass(frozen=True)
class ISAM2Config:
    """iSAM2 and graph settings; the defaults are the ones of the issue / our probe.

    ``huber_k`` is the Huber threshold on the whitened 3-D stereo residual norm (block reweighting);
    2.8 = sqrt of the 95% chi-square quantile with 3 dof. ``None`` turns the robust kernel off (for the
    consistency comparison with the EKF, whose outlier gate is a chi-square test instead).
    """

    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10
    factorization: str = "CHOLESKY"  # or "QR"
    huber_k: float | None = 2.8
    # Predicted-reprojection check for an existing landmark: squared Mahalanobis distance of
    # z - z_hat with S = H_m P_m H_m^T + H_x W H_x^T + s^2 I (P_m: its triangulation covariance,
    # W: this step's process noise), against the chi-square(4) quantile of this probability (the EKF's
    # gate, EKFConfig.chi2_probability, has the same form). None = no check.
    reprojection_probability: float | None = 0.999
    # ... but never reject an observation that reprojects within this many pixels (every coordinate):
    # the chi-square test alone rejects a third of the real observations of 03.npz, whose errors
    # exceed the 1 px model; the Huber kernel handles those, the gate is for gross errors.
    reprojection_floor_px: float = 10.0
    min_depth: float = 0.1  # m; an existing landmark must be this far in front of the predicted camera
    fixed_lag: int | None = None  # frames kept in the smoother; None = keep everything (full smoothing)
    marginalize_every: int = 10  # frames between marginalisations when fixed_lag is set
    # When a landmark seen in this frame sits farther than this (m) from its linearisation point after
    # the update, relinearise at once (a second, forced update) instead of waiting for the skip: a
    # far landmark triangulated from one noisy disparity otherwise jumps by tens of metres on a stale
    # linearisation, can land behind the cameras and drag the poses. None = plain iSAM2.
    relinearize_landmark_m: float | None = 1.0
    final_updates: int = 2  # extra forced-relinearisation iSAM2 updates in result(), 0 = none
    # Every this many frames, the online marginal covariance of the new pose (right after its update,
    # in Estimate.pose_cov, NaN on the other frames): what the EKF's pose covariance should match.
    # Each costs a marginal (tens of ms). None = no pose covariances.
    online_covariance_every: int | None = None
    max_recovery_attempts: int = 5  # per failed update, before falling back to the pose chain
    batch_method: str = "lm"  # BatchSmoother: "lm" (diagonal damping) or "dogleg"
    batch_max_iterations: int = 100

    def __post_init__(self):
        def positive_or_none(name, minimum=0.0):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v > minimum):
                raise ValueError(f"{name} must be a number > {minimum} or None, got {v!r}")

        if self.factorization.upper() not in ("CHOLESKY", "QR"):
            raise ValueError(f"factorization must be 'CHOLESKY' or 'QR', got {self.factorization!r}")
        if self.batch_method not in ("lm", "dogleg"):
            raise ValueError(f"batch_method must be 'lm' or 'dogleg', got {self.batch_method!r}")
        every = self.online_covariance_every
        if every is not None and not (isinstance(every, int) and not isinstance(every, bool) and every >= 1):
            raise ValueError(f"online_covariance_every must be a whole number >= 1 or None, got {every!r}")
        if self.fixed_lag is not None and not (isinstance(self.fixed_lag, int) and self.fixed_lag >= 2):
            raise ValueError(f"fixed_lag must be at least 2 frames (or None), got {self.fixed_lag!r}")
        for name in ("huber_k", "relinearize_landmark_m"):
            positive_or_none(name)
        if self.reprojection_probability is not None:
            chi2.quantile(self.reprojection_probability, 4)  # validates the range
        if self.relinearize_threshold < 0 or self.reprojection_floor_px < 0 or self.min_depth < 0:
            raise ValueError("relinearize_threshold, reprojection_floor_px and min_depth must be >= 0")
        if min(self.relinearize_skip, self.marginalize_every, self.max_recovery_attempts, self.batch_max_iterations) < 1:
            raise ValueError("relinearize_skip, marginalize_every, max_recovery_attempts and batch_max_iterations must be >= 1")
        if self.final_updates < 0:
            raise ValueError(f"final_updates must be >= 0, got {self.final_updates}")

    def isam2_params(self) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.relinearize_threshold)
        p.relinearizeSkip = self.relinearize_skip
        p.setFactorization(self.factorization.upper())
        return p


class _GraphFrontEnd:
    """What both smoothers share: gating, landmark initialisation and factor construction.

    Subclasses provide the current estimates (``_pose_estimate``, ``_landmark_estimate``) and commit
    one frame's new factors and values (``_commit``).
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel, config: ISAM2Config):
        self.camera, self.noise, self.config = camera, noise, config
        self.world_T_imu0 = np.asarray(world_T_imu0, dtype=float).copy()
        self.stereo = G.StereoFactory(camera, noise.pixel_sigma, config.huber_k)
        p = config.reprojection_probability
        self._reprojection_gate = None if p is None else chi2.quantile(p, 4)
        self._initialisation = DelayedInitialisation(camera, noise.init_max_depth)
        self.stats = {name: 0 for name in _COUNTERS}
        self._k = -1
        self._landmarks: dict[int, int] = {}  # live landmark id -> frame of its latest accepted sighting
        self._lm_cov: dict[int, np.ndarray] = {}  # triangulation covariance at first sighting (for the gate)
        self._dropped: set[int] = set()
        self._marginalized: set[int] = set()
        self._timestamps: list[float] = []
        self._per_frame: dict[str, list] = {"stereo_factors": [], "new_landmarks": []}

    # -- to provide ------------------------------------------------------------------------
    def _pose_estimate(self, k: int) -> np.ndarray:
        raise NotImplementedError

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        raise NotImplementedError

    def _commit(self, k: int, motion: list, stereo: list, values: gtsam.Values, new_ids: list[int]) -> None:
        raise NotImplementedError

    # -- the frame -------------------------------------------------------------------------
    def _initial_landmarks(self, world_T_imu: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (n, 3) triangulated at their first accepted sighting and their pixel-noise covariances
        (n, 3, 3) (a hook for tests)."""
        m, cov, _ = self.camera.triangulate(world_T_imu, z, self.noise.pixel_sigma**2)
        return m, cov

    def process(self, frame: Frame) -> None:
        k = int(frame.k)
        if k != self._k + 1:
            raise ValueError(f"frames must arrive in order: expected frame {self._k + 1}, got {k}")
        self._k = k
        self.stats["frames"] += 1
        self._timestamps.append(frame.t)
        values = gtsam.Values()
        if k == 0:
            pose = self.world_T_imu0
            motion = [G.prior_factor(pose, self.noise)]
        else:
            u = self.noise.corrected(frame.u)
            pose = self._pose_estimate(k - 1) @ motion_increment(u, frame.tau)
            motion = [G.between_factor(k, u, frame.tau, self.noise)]
        values.insert(X(k), G.pose3(pose))

        stereo: list[tuple[int, gtsam.NonlinearFactor]] = []
        new_ids: list[int] = []
        ids = np.asarray(frame.landmark_ids, dtype=np.int64)
        z = np.asarray(frame.pixels, dtype=float).reshape(-1, 4)
        self.stats["observations"] += int(ids.size)
        if ids.size:
            ok = self.camera.valid(z, self.noise.min_disparity, self.noise.max_depth)
            self.stats["gated_disparity_depth"] += int(np.count_nonzero(~ok))
            repeat = repeated_rows(ids, ok)
            self.stats["duplicate_observations"] += int(np.count_nonzero(repeat))
            existing_rows, new_rows = [], []
            for row in np.flatnonzero(ok & ~repeat):
                lid = int(ids[row])
                if lid in self._landmarks:
                    existing_rows.append(row)
                elif lid in self._dropped:
                    self.stats["ignored_dropped_landmark"] += 1
                elif lid in self._marginalized:
                    self.stats["ignored_marginalized_landmark"] += 1
                else:
                    new_rows.append(row)
            if existing_rows:
                rows = np.array(existing_rows)
                m = np.array([self._landmark_estimate(int(ids[r])) for r in rows])
                q = self.camera.world_to_camera(pose, m)
                in_front = q[:, 2] > self.config.min_depth
                self.stats["behind_camera"] += int(np.count_nonzero(~in_front))
                accept = in_front.copy()
                if self._reprojection_gate is not None and np.any(in_front):
                    d2 = np.full(rows.size, np.inf)
                    d2[in_front] = self._reprojection_d2(pose, m[in_front], z[rows[in_front]],
                                                         [int(ids[r]) for r in rows[in_front]], frame.tau)
                    with np.errstate(divide="ignore", invalid="ignore"):
                        px = np.max(np.abs(self.camera.project_camera(q) - z[rows]), axis=1)
                    far = in_front & ~(d2 <= self._reprojection_gate) & ~(px <= self.config.reprojection_floor_px)
                    self.stats["gated_reprojection"] += int(np.count_nonzero(far))
                    accept &= ~far
                for r in rows[accept]:
                    lid = int(ids[r])
                    stereo.append((lid, self.stereo(k, lid, z[r])))
            new = np.array(new_rows, dtype=np.int64)
            if new.size:
                ready = self._initialisation.ready(ids[new], z[new])
                self.stats["sightings_before_initialisation"] += int(np.count_nonzero(~ready))
                new = new[ready]
            if new.size:
                m, cov = self._initial_landmarks(pose, z[new])
                for r, point, P in zip(new, m, cov):
                    lid = int(ids[r])
                    self._lm_cov[lid] = P
                    values.insert(L(lid), np.asarray(point, dtype=float))
                    stereo.append((lid, self.stereo(k, lid, z[r])))
                    new_ids.append(lid)
        self._per_frame["stereo_factors"].append(len(stereo))
        self._per_frame["new_landmarks"].append(len(new_ids))
        self._commit(k, motion, stereo, values, new_ids)

    def _reprojection_d2(self, pose, m, z, lids, tau) -> np.ndarray:
        """``r^T S^-1 r`` for ``r = z - z_hat`` at the predicted pose (see ``reprojection_probability``)."""
        z_hat, Hx, Hm = self.camera.jacobians(pose, m)
        P = np.array([self._lm_cov[lid] for lid in lids])
        W = self.noise.W(max(float(tau), 0.0))
        S = Hm @ P @ np.swapaxes(Hm, 1, 2) + Hx @ W @ np.swapaxes(Hx, 1, 2) + self.noise.pixel_sigma**2 * np.eye(4)
        r = z - z_hat
        try:
            return np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
        except np.linalg.LinAlgError:
            return np.full(len(lids), np.inf)

    # -- outputs ---------------------------------------------------------------------------
    def _estimate(self, smoothed: np.ndarray, online: np.ndarray, lm: dict[int, np.ndarray],
                  covs: dict[int, np.ndarray]) -> Estimate:
        ids = np.array(sorted(lm), dtype=np.int64)
        points = np.array([lm[i] for i in ids]).reshape(-1, 3)
        cov = np.full((ids.size, 3, 3), np.nan)
        for j, i in enumerate(ids):
            if int(i) in covs:
                cov[j] = covs[int(i)]
        stats = dict(self.stats)
        stats["landmarks"] = int(ids.size)
        per_frame = {name: np.asarray(v) for name, v in self._per_frame.items()}
        return Estimate(world_T_imu=online, landmark_ids=ids, landmarks=points, landmark_cov=cov,
                        smoothed_world_T_imu=smoothed, stats=stats, per_frame=per_frame)


class ISAM2Smoother(_GraphFrontEnd):
    """Incremental smoothing with iSAM2: one ``update`` per frame.

    ``result(marginal_ids)`` returns the online estimate (each pose right after its own frame's
    update) as ``world_T_imu``, the final smoothed trajectory as ``smoothed_world_T_imu``, the final
    landmark estimates, and ``landmark_cov`` (world frame, 3x3) only for ``marginal_ids`` (NaN for
    the others and for landmarks already marginalised by the fixed lag): each costs 100+ ms.
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel(),
                 config: ISAM2Config = ISAM2Config(), last_sightings: np.ndarray | None = None):
        """``last_sightings`` (by landmark id, the last frame with a row of it, as a file dataset knows):
        with a fixed lag, a landmark is marginalised only after its last sighting, so no later
        sighting is ignored."""
        super().__init__(camera, world_T_imu0, noise, config)
        self._last_sightings = None if last_sightings is None else np.asarray(last_sightings, dtype=np.int64)
        self._params = config.isam2_params()
        self.isam = gtsam.ISAM2(self._params)
        # The ledger of live factors: position -> (factor, landmark id or -1); slots in the ISAM2 object.
        self._factors: list[gtsam.NonlinearFactor | None] = []
        self._factor_lm: list[int] = []
        self._lm_factors: dict[int, list[int]] = {}
        self._cache: dict[int, np.ndarray] = {}  # latest estimate per key (fallback for rebuilds)
        self._online: list[np.ndarray] = []
        self._frozen_poses: dict[int, np.ndarray] = {}  # marginalised poses: their last estimate
        self._frozen_landmarks: dict[int, np.ndarray] = {}
        self._first_live_pose = 0
        self._online_cov: dict[int, np.ndarray] = {}  # frame -> 6x6 [dp; dtheta], ISAM2Config.online_covariance_every
        self._held: gtsam.KeyList | None = None  # all keys, for noRelinKeys (None = rebuild lazily)
        self._per_frame.update({"forced_relinearization": [], "variables_relinearized": [], "variables_reeliminated": [], "live_factors": []})

    # -- estimates -------------------------------------------------------------------------
    def _pose_estimate(self, k: int) -> np.ndarray:
        return self._cache[X(k)]

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        key = L(landmark_id)
        value = self.isam.calculateEstimatePoint3(key)
        self._cache[key] = value
        return value

    # -- the update ------------------------------------------------------------------------
    def _add_to_ledger(self, factor, landmark_id: int) -> None:
        self._factors.append(factor)
        self._factor_lm.append(landmark_id)
        if landmark_id >= 0:
            self._lm_factors.setdefault(landmark_id, []).append(len(self._factors) - 1)

    def _commit(self, k, motion, stereo, values, new_ids) -> None:
        start = len(self._factors)
        graph = gtsam.NonlinearFactorGraph()
        for f in motion:
            graph.add(f)
            self._add_to_ledger(f, -1)
        for lid, f in stereo:
            graph.add(f)
            self._add_to_ledger(f, lid)
        for lid in new_ids:
            self._landmarks[lid] = k
            self.stats["landmarks_added"] += 1
        for lid, _ in stereo:
            self._landmarks[lid] = k
        self.stats["factors_added"] += len(stereo)
        result = None
        try:
            result = self.isam.update(graph, values)
            if self._held is not None:
                for key in values.keys():
                    self._held.push_back(key)
        except RuntimeError as exc:
            self._recover(exc, k, start, values)
        forced = False
        limit = self.config.relinearize_landmark_m
        if result is not None and limit is not None and stereo:
            delta = self.isam.getDelta()
            lids = {lid for lid, _ in stereo if lid in self._landmarks}
            far = [L(lid) for lid in lids if np.linalg.norm(delta.at(L(lid))) > limit]
            if far:
                # Relinearise these landmarks only: every other key is held (noRelinKeys).
                forced = True
                self.stats["forced_relinearizations"] += 1
                held = self._held_keys()
                for key in far:
                    held.remove(key)
                p = gtsam.ISAM2UpdateParams()
                p.force_relinearize = True
                p.noRelinKeys = held
                try:
                    result = self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), p)
                except RuntimeError as exc:
                    result = None
                    self._recover(exc, k, len(self._factors), None)
                for key in far:
                    held.push_back(key)
        self._per_frame["forced_relinearization"].append(forced)
        self._per_frame["variables_relinearized"].append(result.getVariablesRelinearized() if result else -1)
        self._per_frame["variables_reeliminated"].append(result.getVariablesReeliminated() if result else -1)
        pose = self.isam.calculateEstimatePose3(X(k)).matrix()
        self._cache[X(k)] = pose
        self._online.append(pose)
        every = self.config.online_covariance_every
        if every is not None and k % every == 0:
            try:
                self._online_cov[k] = se3.covariance_from_gtsam(self.isam.marginalCovariance(X(k)))
            except RuntimeError:
                self.stats["failed_marginal_covariances"] += 1
        if self.config.fixed_lag is not None and k >= self.config.fixed_lag and k % self.config.marginalize_every == 0:
            self._marginalize(k)
        self._per_frame["live_factors"].append(len(self._factors) - self._factors.count(None))

    def _held_keys(self) -> gtsam.KeyList:
        """Every key of the ISAM2 object (kept incrementally; rebuilt after a rebuild)."""
        if self._held is None:
            self._held = gtsam.KeyList()
            for key in self.isam.getLinearizationPoint().keys():
                self._held.push_back(key)
        return self._held

    # -- recovery --------------------------------------------------------------------------
    def _snapshot(self, new_values: gtsam.Values | None) -> None:
        """Refresh the estimate cache from the (possibly broken) ISAM2 object, then add ``new_values``."""
        try:
            est = self.isam.calculateEstimate()
            for key in est.keys():
                kind, _ = G.key_kind(key)
                self._cache[key] = est.atPose3(key).matrix() if kind == "x" else est.atPoint3(key)
        except RuntimeError:
            pass  # keep the cache: the poses and landmarks touched by the last good updates
        if new_values is not None:
            for key in new_values.keys():
                kind, _ = G.key_kind(key)
                self._cache[key] = new_values.atPose3(key).matrix() if kind == "x" else new_values.atPoint3(key)

    def _drop_landmark(self, lid: int) -> None:
        for pos in self._lm_factors.pop(lid, []):
            if self._factors[pos] is not None:
                self._factors[pos] = None
                self.stats["dropped_factors"] += 1
        self._landmarks.pop(lid, None)  # (its cached value stays: a marginal factor may still hold it)
        self._dropped.add(lid)
        self.stats["dropped_landmarks"] += 1

    def _drop_degenerate_landmarks(self) -> None:
        """Drop every landmark that is behind (or too close to) all the cameras that observe it at the
        cached estimates: its stereo factors all have zero Jacobians there, so a rebuild would fail."""
        for lid, positions in list(self._lm_factors.items()):
            if lid not in self._landmarks or L(lid) not in self._cache:
                continue
            m = self._cache[L(lid)]
            poses = [self._cache.get(self._factors[p].keys()[0]) for p in positions if self._factors[p] is not None]
            poses = np.array([T for T in poses if T is not None])
            if poses.size == 0:
                continue
            q = np.einsum("nij,j->ni", self.camera.cam_T_imu @ np.linalg.inv(poses), np.append(m, 1.0))
            if not np.any(q[:, 2] > self.config.min_depth):
                self._drop_landmark(lid)
                self.stats["dropped_degenerate"] += 1

    def _recover(self, exc: RuntimeError, k: int, start: int, new_values: gtsam.Values | None) -> None:
        """Rebuild after a failed update, dropping as little as it takes, until a rebuild succeeds.

        Each attempt drops what the error blames: the landmark GTSAM names; else (a pose, or no key)
        the stereo factors of the frame being added (``start`` on in the ledger); else, when the
        failure comes from an update that added nothing (forced relinearisation, final updates,
        marginalisation), the landmarks seen in the newest frame. Degenerate landmarks go too. Only
        when every attempt fails is the pose chain all that is kept (``last_resort_rebuilds``)."""
        self.stats["recoveries"] += 1
        self._snapshot(new_values)
        for attempt in range(self.config.max_recovery_attempts):
            key = G.key_from_error(str(exc))
            kind, index = G.key_kind(key) if key is not None else (None, -1)
            if kind == "l" and index in self._landmarks:
                self._drop_landmark(index)
            elif attempt > 0 or kind is not None:
                if not self._drop_frame_factors(start) and not self._drop_landmarks_of_frame(k):
                    break
            # (a first failure naming no key is retried as a plain rebuild at the cached estimates)
            self._drop_degenerate_landmarks()
            start -= self._factors[:start].count(None)  # the rebuild compacts the ledger
            try:
                self._rebuild()
                return
            except RuntimeError as again:
                exc = again
        self.stats["last_resort_rebuilds"] += 1
        for lid in list(self._landmarks):
            self._drop_landmark(lid)
        self._rebuild()

    def _drop_frame_factors(self, start: int) -> bool:
        """Drop the stereo factors from ledger position ``start`` on (a landmark they introduced, whole)."""
        lids = {self._factor_lm[p] for p in range(start, len(self._factors))
                if self._factor_lm[p] >= 0 and self._factors[p] is not None}
        for lid in lids:
            if lid in self._lm_factors and all(p >= start for p in self._lm_factors[lid]):
                self._drop_landmark(lid)  # seen for the first time in this frame
            else:
                for p in range(start, len(self._factors)):
                    if self._factor_lm[p] == lid and self._factors[p] is not None:
                        self._factors[p] = None
                        self.stats["dropped_factors"] += 1
        return bool(lids)

    def _drop_landmarks_of_frame(self, k: int) -> bool:
        """Drop the live landmarks whose latest accepted sighting is frame ``k``."""
        lids = [lid for lid, last in self._landmarks.items() if last == k]
        for lid in lids:
            self._drop_landmark(lid)
        return bool(lids)

    def _rebuild(self) -> None:
        """A fresh ISAM2 over the live factors, linearised at the cached estimates; compacts the ledger."""
        self.stats["rebuilds"] += 1
        live = [(f, lid) for f, lid in zip(self._factors, self._factor_lm) if f is not None]
        self._factors, self._factor_lm, self._lm_factors = [], [], {}
        graph = gtsam.NonlinearFactorGraph()
        keys: set[int] = set()
        for f, lid in live:
            self._add_to_ledger(f, lid)
            graph.add(f)
            keys.update(f.keys())
        values = gtsam.Values()
        for key in keys:
            kind, _ = G.key_kind(key)
            if kind == "x":
                values.insert(key, G.pose3(self._cache[key]))
            else:
                values.insert(key, np.asarray(self._cache[key], dtype=float))
        self.isam = gtsam.ISAM2(self._params)
        self._held = None
        self.isam.update(graph, values)

    # -- bounded memory --------------------------------------------------------------------
    def _marginalize(self, k: int) -> None:
        """Marginalise poses before ``k - fixed_lag + 1`` and landmarks last seen before it, then rebuild."""
        cut = k - self.config.fixed_lag + 1
        if cut <= self._first_live_pose:
            return
        self._snapshot(None)
        old_poses = range(self._first_live_pose, cut)
        old_lms = [lid for lid, last in self._landmarks.items()
                   if last < cut and (self._last_sightings is None or self._last_sightings[lid] <= k)]
        drop = {X(j) for j in old_poses} | {L(lid) for lid in old_lms}
        marg_graph, keep = gtsam.NonlinearFactorGraph(), []
        for f, lid in zip(self._factors, self._factor_lm):
            if f is None:
                continue
            if any(key in drop for key in f.keys()):
                marg_graph.add(f)
            else:
                keep.append((f, lid))
        lin_values = gtsam.Values()
        for key in marg_graph.keyVector():
            kind, _ = G.key_kind(key)
            lin_values.insert(key, G.pose3(self._cache[key]) if kind == "x" else np.asarray(self._cache[key], float))
        try:
            gfg = marg_graph.linearize(lin_values)
            _, remaining = gfg.eliminatePartialMultifrontal(gtsam.KeyVector(sorted(drop)))
        except RuntimeError:
            self.stats["failed_marginalizations"] += 1
            return  # leave the window as it is this time; try again at the next marginalisation
        for j in old_poses:
            self._frozen_poses[j] = self._cache[X(j)]
        for lid in old_lms:
            self._frozen_landmarks[lid] = self._cache[L(lid)]
            self._landmarks.pop(lid)
            self._marginalized.add(lid)
        self._factors = [f for f, _ in keep]
        self._factor_lm = [lid for _, lid in keep]
        for i in range(remaining.size()):
            factor = remaining.at(i)
            if factor is None or len(factor.keys()) == 0:
                continue
            point = gtsam.Values()
            for key in factor.keys():
                point.insert(key, lin_values.atPose3(key) if G.key_kind(key)[0] == "x" else lin_values.atPoint3(key))
            self._factors.append(gtsam.LinearContainerFactor(factor, point))
            self._factor_lm.append(-1)
        self.stats["marginalizations"] += 1
        self.stats["marginalized_poses"] += len(old_poses)
        self.stats["marginalized_landmarks"] += len(old_lms)
        self._first_live_pose = cut
        for key in drop:
            self._cache.pop(key, None)
        try:
            self._rebuild()
        except RuntimeError as exc:  # the window alone can be indeterminate: recover as for an update
            self._recover(exc, k, len(self._factors), None)

    # -- outputs ---------------------------------------------------------------------------
    def _final_updates(self) -> None:
        p = gtsam.ISAM2UpdateParams()
        p.force_relinearize = True
        for _ in range(self.config.final_updates):
            try:
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), p)
            except RuntimeError as exc:
                self._recover(exc, self._k, len(self._factors), None)

    def graph(self) -> gtsam.NonlinearFactorGraph:
        """The live factors (every factor iSAM2 holds), e.g. for a batch solve of the same problem."""
        g = gtsam.NonlinearFactorGraph()
        for f in self._factors:
            if f is not None:
                g.add(f)
        return g

    def values(self) -> gtsam.Values:
        """The current iSAM2 estimate of every live variable."""
        return self.isam.calculateEstimate()

    def result(self, marginal_ids=None) -> Estimate:
        if self._k < 0:
            raise ValueError("no frame processed")
        self._final_updates()
        est = self.isam.calculateEstimate()
        smoothed = np.array([self._frozen_poses[j] if j in self._frozen_poses else est.atPose3(X(j)).matrix()
                             for j in range(self._k + 1)])
        lm = dict(self._frozen_landmarks)
        for lid in self._landmarks:
            lm[lid] = est.atPoint3(L(lid))
        covs = {}
        for lid in (marginal_ids if marginal_ids is not None else []):
            lid = int(lid)
            if lid in self._landmarks:
                try:
                    covs[lid] = self.isam.marginalCovariance(L(lid))
                except RuntimeError:
                    self.stats["failed_marginal_covariances"] += 1
        out = self._estimate(smoothed, np.array(self._online), lm, covs)
        if self._online_cov:
            out.pose_cov = np.full((self._k + 1, 6, 6), np.nan)
            for k, P in self._online_cov.items():
                out.pose_cov[k] = P
        out.stats["backend"] = "isam2"
        return out


class BatchSmoother(_GraphFrontEnd):
    """The same graph, accumulated and solved once at ``result()`` (LM with diagonal damping, or Dogleg).

    Gates use the initial guesses (dead-reckoned poses, first triangulations): there is no online
    estimate, so ``world_T_imu`` and ``smoothed_world_T_imu`` both hold the batch solution.
    Marginal covariances for ``marginal_ids`` come from ``gtsam.Marginals``.
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel(),
                 config: ISAM2Config = ISAM2Config()):
        super().__init__(camera, world_T_imu0, noise, config)
        self.graph = gtsam.NonlinearFactorGraph()
        self.initial = gtsam.Values()

    def _pose_estimate(self, k: int) -> np.ndarray:
        return self.initial.atPose3(X(k)).matrix()

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        return self.initial.atPoint3(L(landmark_id))

    def _commit(self, k, motion, stereo, values, new_ids) -> None:
        for f in motion:
            self.graph.add(f)
        for lid, f in stereo:
            self.graph.add(f)
            self._landmarks[lid] = k
        self.stats["landmarks_added"] += len(new_ids)
        self.stats["factors_added"] += len(stereo)
        self.initial.insert(values)

    def result(self, marginal_ids=None) -> Estimate:
        if self._k < 0:
            raise ValueError("no frame processed")
        cfg = self.config
        sol = G.solve_batch(self.graph, self.initial, cfg.batch_method, cfg.batch_max_iterations)
        poses = np.array([sol.atPose3(X(j)).matrix() for j in range(self._k + 1)])
        lm = {lid: sol.atPoint3(L(lid)) for lid in self._landmarks}
        covs = {}
        if marginal_ids is not None and len(marginal_ids):
            marginals = gtsam.Marginals(self.graph, sol)
            for lid in marginal_ids:
                if int(lid) in self._landmarks:
                    covs[int(lid)] = marginals.marginalCovariance(L(int(lid)))
        out = self._estimate(poses, poses.copy(), lm, covs)
        out.stats["backend"] = "batch"
        out.stats["final_error"] = float(self.graph.error(sol))
        out.stats["initial_error"] = float(self.graph.error(self.initial))
        return out
