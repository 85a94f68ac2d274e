"""The graph both smoothers build, frame by frame: gating, landmark initialisation and factors.

The graph (see :mod:`vislam.smoothers.factors`): a Pose3 ``X(k) = world_T_imu`` per frame, a prior on
``X(0)``, one ``BetweenFactorPose3`` per step with the EKF's ``W(tau)``, and one
``GenericStereoFactor3D`` per accepted stereo observation of landmark ``L(id)``, and a wide prior on each
landmark tied to the pose of its first sighting (``ISAM2Config.landmark_prior_scale``, `factors.landmark_priors`).

Observations pass the EKF's gates (:meth:`StereoCamera.valid`: disparity and depth) and, for a
landmark already in the graph, a predicted-reprojection check at the predicted pose of the frame
(the point must lie in front of the camera and its reprojection error must pass a chi-square test,
``ISAM2Config.reprojection_probability``). A new landmark is triangulated from the predicted pose of
its first accepted sighting (with ``NoiseModel.init_max_depth`` or ``init_sightings``, the EKF's rule of
:class:`vislam.core.estimation.DelayedInitialisation` picks that sighting and the point it starts at).
With ``ISAM2Config.max_track_sightings``, an accepted sighting of a landmark variable that already has
that many starts a new variable there (a new piece of the track, triangulated from that sighting).
"""

from __future__ import annotations

import gtsam
import numpy as np

from vislam.core import chi2
from vislam.core.camera import StereoCamera
from vislam.core.estimation import DelayedInitialisation, Estimate, Frame, NoiseModel, repeated_rows
from vislam.smoothers import factors
from vislam.smoothers.config import ISAM2Config
from vislam.smoothers.factors import L, X

VARIABLES_BASE = 1 << 40  # new variables of re-sighted landmarks: above any dataset id (a Symbol holds 56 bits)

COUNTERS = (
    "frames",
    "observations",  # stereo observations received
    "factors_added",  # stereo factors in the graph (ever added)
    "landmarks_added",
    "gated_disparity_depth",  # camera.valid: disparity <= min_disparity or depth > max_depth
    "behind_camera",  # existing landmark behind (or too close to) the camera at the predicted pose
    "gated_reprojection",  # existing landmark fails the predicted-reprojection chi-square test
    "ignored_dropped_landmark",  # observation of a landmark dropped by a recovery
    "landmarks_reinitialised",  # fixed lag: a landmark seen again after it left the window, as a new variable
    "tracks_cut",  # ISAM2Config.max_track_sightings: a landmark's track goes on as a new variable
    "duplicate_observations",  # a second observation of one landmark in one frame
    "sightings_before_initialisation",  # NoiseModel.init_max_depth / init_sightings: sightings before a landmark may enter
    "inconsistent_sightings",  # init_sightings: held sightings that do not fit one point (the landmark starts from the last)
    "dropped_factors",  # stereo factors removed by recoveries
    "dropped_landmarks",
    "dropped_degenerate",  # of which: behind every camera observing them when a rebuild was needed
    "jumped_landmarks",  # landmarks relinearised in the next update, see ISAM2Config.relinearize_landmark_angle
    "relinearizations_before_marginal",  # extra updates for those next to the keys a marginalisation removes
    "recoveries",  # failed updates recovered by dropping factors and rebuilding
    "last_resort_rebuilds",  # recoveries that kept only the pose chain
    "window_restarts",  # fixed lag: last resorts whose marginal factors were indeterminate (see ISAM2Smoother._recover)
    "failed_marginalizations",  # fixed lag: a marginalisation that failed (recovered; the window stays until the next)
    "failed_marginal_covariances",  # result(marginal_ids): a landmark whose covariance GTSAM could not give
    "rebuilds",  # fresh ISAM2 objects built (recoveries; a marginalisation works on the live one)
    "marginalizations",
    "marginalized_poses",
    "marginalized_landmarks",
)


class GraphFrontEnd:
    """What both smoothers share: gating, landmark initialisation and factor construction.

    Subclasses provide the current estimates (``_pose_estimate``, ``_landmark_estimate``) and commit
    one frame's new factors and values (``_commit``: ``stereo`` and ``priors`` are (variable, factor)
    pairs, ``priors`` those of the new landmarks ``new_ids``).
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel, config: ISAM2Config):
        self.camera, self.noise, self.config = camera, noise, config
        self.world_T_imu0 = np.asarray(world_T_imu0, dtype=float).copy()
        self.stereo = factors.StereoFactory(camera, noise.pixel_sigma, config.robust_k, config.robust_kernel,
                                            config.right_sigma_ratio)
        p = config.reprojection_probability
        self._reprojection_gate = None if p is None else chi2.quantile(p, 4)
        self._initialisation = DelayedInitialisation(camera, noise)
        self.stats = {name: 0 for name in COUNTERS}
        self._k = -1
        # Variables: a landmark is the variable of its id, or (seen again after the fixed lag marginalised
        # it) a new one, numbered from VARIABLES_BASE; every graph key and table here is by variable.
        self._variable: dict[int, int] = {}  # landmark id -> its current variable, where not the id itself
        self._landmark_of: dict[int, int] = {}  # variable -> landmark id, for the new variables
        self._next_variable = VARIABLES_BASE
        self._landmarks: dict[int, int] = {}  # live variable -> frame of its latest accepted sighting
        self._sightings: dict[int, int] = {}  # variable -> its accepted sightings (ISAM2Config.max_track_sightings)
        self._piece_before: dict[int, int] = {}  # a cut track's piece -> the variable it continues
        self._lm_cov: dict[int, np.ndarray] = {}  # triangulation covariance at first sighting (for the gate)
        self._dropped: set[int] = set()
        self._marginalized: set[int] = set()
        self._per_frame: dict[str, list] = {"stereo_factors": [], "new_landmarks": []}

    # -- to provide ------------------------------------------------------------------------
    def _pose_estimate(self, k: int) -> np.ndarray:
        """``world_T_imu`` of frame ``k``."""
        raise NotImplementedError

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        raise NotImplementedError

    def _sighting_pose(self, k: int) -> np.ndarray:
        """``world_T_imu`` at which an earlier sighting in frame ``k`` places a landmark (``init_sightings``)."""
        return self._pose_estimate(k)

    def _commit(self, k: int, motion: list, stereo: list, values: gtsam.Values, new_ids: list[int],
                priors: list) -> None:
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
        values = gtsam.Values()
        if k == 0:
            world_T_imu = self.world_T_imu0
            motion = [factors.prior_factor(world_T_imu, self.noise)]
        else:
            u = self.noise.corrected(frame.u)
            motion = [factors.between_factor(k, u, frame.tau, self.noise)]
            world_T_imu = self._pose_estimate(k - 1) @ motion[0].measured().matrix()  # (its measurement: motion_increment(u, tau))
        values.insert(X(k), factors.pose3(world_T_imu))

        stereo: list[tuple[int, gtsam.NonlinearFactor]] = []
        priors: list[tuple[int, gtsam.NonlinearFactor]] = []
        new_ids: list[int] = []
        ids = np.asarray(frame.landmark_ids, dtype=np.int64)
        z = np.asarray(frame.pixels, dtype=float).reshape(-1, 4)
        self.stats["observations"] += int(ids.size)
        if ids.size:
            ok = self.camera.valid(z, self.noise.min_disparity, self.noise.max_depth)
            self.stats["gated_disparity_depth"] += int(np.count_nonzero(~ok))
            repeat = repeated_rows(ids, ok)
            self.stats["duplicate_observations"] += int(np.count_nonzero(repeat))
            existing_rows, new_rows, cut_rows = [], [], []
            variables = self.variables_of(ids)
            for row in np.flatnonzero(ok & ~repeat):
                var = variables[row]
                if var in self._landmarks:
                    existing_rows.append(row)
                elif var in self._dropped:
                    self.stats["ignored_dropped_landmark"] += 1
                else:
                    new_rows.append(row)  # (a marginalised one gets a new variable below)
            if existing_rows:
                rows = np.array(existing_rows)
                m = np.array([self._landmark_estimate(variables[r]) for r in rows])
                q = self.camera.world_to_camera(world_T_imu, m)
                in_front = q[:, 2] > self.config.min_depth
                self.stats["behind_camera"] += int(np.count_nonzero(~in_front))
                accept = in_front.copy()
                if self._reprojection_gate is not None and np.any(in_front):
                    d2 = np.full(rows.size, np.inf)
                    d2[in_front] = self._reprojection_d2(world_T_imu, m[in_front], z[rows[in_front]],
                                                         [variables[r] for r in rows[in_front]], frame.tau)
                    with np.errstate(divide="ignore", invalid="ignore"):
                        px = np.max(np.abs(self.camera.project_camera(q) - z[rows]), axis=1)
                    far = in_front & ~(d2 <= self._reprojection_gate) & ~(px <= self.config.reprojection_floor_px)
                    self.stats["gated_reprojection"] += int(np.count_nonzero(far))
                    accept &= ~far
                limit = self.config.max_track_sightings
                full = (np.zeros(rows.size, dtype=bool) if limit is None
                        else np.array([self._sightings[variables[r]] >= limit for r in rows], dtype=bool))
                cut_rows = rows[accept & full].tolist()  # accepted sightings that start a new piece of their track
                accepted = [variables[r] for r in rows[accept & ~full]]
                stereo += zip(accepted, self.stereo.of_sightings([k] * len(accepted), accepted, z[rows[accept & ~full]], tracked=True))
            new = np.array(new_rows, dtype=np.int64)
            if new.size:
                ready = self._initialisation.ready(ids[new], z[new], k)
                self.stats["sightings_before_initialisation"] += int(np.count_nonzero(~ready))
                new = new[ready]
            at = np.zeros((0, 4))
            if new.size:
                at, inconsistent = self._initialisation.initial_pixels(ids[new], z[new], world_T_imu, self._sighting_pose)
                self.stats["inconsistent_sightings"] += inconsistent
            # a cut track's new piece starts at this sighting alone (whatever init_sightings says: the
            # track is established), triangulated and weighed as a first sighting
            self.stats["tracks_cut"] += len(cut_rows)
            new, at = np.r_[new, np.array(cut_rows, dtype=np.int64)], np.r_[at, z[cut_rows]]
            if new.size:
                m, cov = self._initial_landmarks(world_T_imu, at)
                for r, point, P in zip(new, m, cov):
                    var = variables[r]
                    if var in self._marginalized:
                        self.stats["landmarks_reinitialised"] += 1
                        var = self._new_variable(int(ids[r]))
                    elif var in self._landmarks:  # a cut track: its last piece stays live, not seen again
                        piece = self._new_variable(int(ids[r]))
                        self._piece_before[piece], var = var, piece
                    self._lm_cov[var] = P
                    values.insert(L(var), np.asarray(point, dtype=float))
                    new_ids.append(var)
                stereo += zip(new_ids, self.stereo.of_sightings([k] * len(new_ids), new_ids, z[new]))
                if self.config.landmark_prior_scale is not None:
                    priors = list(zip(new_ids, factors.landmark_priors(k, new_ids, z[new], self.camera, self.noise.pixel_sigma,
                                                                       self.config.landmark_prior_scale)))

        for var, _ in stereo:
            self._sightings[var] = self._sightings.get(var, 0) + 1
        self._per_frame["stereo_factors"].append(len(stereo))
        self._per_frame["new_landmarks"].append(len(new_ids))
        self._commit(k, motion, stereo, values, new_ids, priors)

    def _new_variable(self, landmark_id: int) -> int:
        """A new variable for a landmark seen again after the fixed lag marginalised its last one, or
        whose track is cut (``ISAM2Config.max_track_sightings``)."""
        var = self._next_variable
        self._next_variable += 1
        self._variable[landmark_id], self._landmark_of[var] = var, landmark_id
        return var

    def _dropped_variable(self, var: int) -> None:
        """``var`` was dropped: a cut track's piece hands its landmark back to the piece before it (whose
        next sighting then starts a new one), so that one failed frame does not end the track."""
        before = self._piece_before.get(var)
        landmark_id = self._landmark_of.get(var)
        if before is not None and self._variable.get(landmark_id) == var:
            if before == landmark_id:
                del self._variable[landmark_id]
            else:
                self._variable[landmark_id] = before

    def variables_of(self, landmark_ids) -> list[int]:
        """The current variable of each landmark id."""
        return [self._variable.get(int(i), int(i)) for i in landmark_ids]

    def _reprojection_d2(self, world_T_imu, m, z, lids, tau) -> np.ndarray:
        """``r^T S^-1 r`` for ``r = z - z_hat`` at the predicted pose (see ``reprojection_probability``)."""
        z_hat, Hx, Hm = self.camera.jacobians(world_T_imu, m)
        P = np.array([self._lm_cov[lid] for lid in lids])
        W = self.noise.W(max(float(tau), 0.0))
        S = Hm @ P @ np.swapaxes(Hm, 1, 2) + Hx @ W @ np.swapaxes(Hx, 1, 2) + self.noise.pixel_sigma**2 * np.eye(4)
        r = z - z_hat
        try:
            return np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
        except np.linalg.LinAlgError:
            return np.full(len(lids), np.inf)

    # -- outputs ---------------------------------------------------------------------------
    def map_variables(self, variables) -> dict[int, int]:
        """Landmark id -> the variable that gives its map point, of ``variables`` (those with an estimate):
        the one with the most accepted sightings, the latest of those tied. A cut track's newest piece
        (or a landmark's new variable after the fixed lag) may hold a sighting or two; a full piece
        is triangulated from many."""
        best: dict[int, int] = {}
        for var in sorted(variables):  # variables of one landmark are numbered in the order they were made
            landmark_id = self._landmark_of.get(var, var)
            if landmark_id not in best or self._sightings.get(var, 0) >= self._sightings.get(best[landmark_id], 0):
                best[landmark_id] = var
        return best

    def asked_variables(self, chosen: dict[int, int], marginal_ids) -> list[int]:
        """The live variables whose covariances ``marginal_ids`` (landmark ids) ask for: those giving their
        map points (``chosen``, `map_variables`)."""
        asked = (chosen.get(int(i)) for i in (marginal_ids if marginal_ids is not None else []))
        return [var for var in asked if var in self._landmarks]

    def _estimate(self, smoothed_world_T_imu: np.ndarray, online_world_T_imu: np.ndarray,
                  lm: dict[int, np.ndarray], covs: dict[int, np.ndarray], chosen: dict[int, int]) -> Estimate:
        """``lm`` and ``covs`` are by variable; a landmark id's point and covariance are those of its
        variable in ``chosen`` (`map_variables` of ``lm``)."""
        ids = np.array(sorted(chosen), dtype=np.int64)
        points = np.array([lm[chosen[i]] for i in ids]).reshape(-1, 3)
        cov = np.full((ids.size, 3, 3), np.nan)
        for j, i in enumerate(ids):
            if chosen[int(i)] in covs:
                cov[j] = covs[chosen[int(i)]]
        stats = dict(self.stats)
        stats["landmarks"] = int(ids.size)
        per_frame = {name: np.asarray(v) for name, v in self._per_frame.items()}
        return Estimate(world_T_imu=online_world_T_imu, landmark_ids=ids, landmarks=points, landmark_cov=cov,
                        smoothed_world_T_imu=smoothed_world_T_imu, stats=stats, per_frame=per_frame)
