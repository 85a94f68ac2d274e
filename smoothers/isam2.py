"""GTSAM iSAM2 smoother over the EKF's landmarks: one ``update`` per frame of the shared graph
(:mod:`vislam.smoothers.frontend`), over a fixed lag (:mod:`vislam.smoothers.fixed_lag`; ``fixed_lag = 0``
keeps every frame).

The smoother never aborts: GTSAM raises ``RuntimeError`` for indeterminate systems (and, with
``throwCheirality``, for points behind the camera), and a failed ``update`` leaves the ISAM2 object
unusable. On an exception the smoother drops the landmark GTSAM names (or, when it names none, this
frame's new stereo factors), rebuilds a fresh ISAM2 from the accumulated factors and the last
estimate, and counts everything in ``Estimate.stats``. The last resort keeps the pose chain only, and
if the fixed lag's marginal factors make even that indeterminate, restarts the window from its first
pose's estimate: every frame gets a pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from vislam.core import se3
from vislam.core.camera import StereoCamera
from vislam.core.estimation import Estimate, NoiseModel
from vislam.smoothers import factors
from vislam.smoothers.config import ISAM2Config
from vislam.smoothers.fixed_lag import FixedLag
from vislam.smoothers.frontend import GraphFrontEnd
from vislam.smoothers.factors import L, X
from vislam.smoothers.ledger import FactorLedger


@dataclass(frozen=True)
class _Leaving:
    """What a frame's update marginalises: poses, landmarks, their keys, those keys' neighbours in the
    graph, and the window's anchor (no factor or one)."""

    poses: range
    landmarks: list[int]
    keys: list[int]
    near: set[int]
    anchor: list[gtsam.NonlinearFactor]


class ISAM2Smoother(GraphFrontEnd):
    """Incremental smoothing with iSAM2: one ``update`` per frame.

    ``result(marginal_ids)`` returns the online estimate (each pose right after its own frame's
    update) as ``world_T_imu``, the final smoothed trajectory as ``smoothed_world_T_imu``, the final
    landmark estimates, and ``landmark_cov`` (world frame, 3x3) only for ``marginal_ids`` (NaN for
    the others and for landmarks already marginalised by the fixed lag): each costs 100+ ms.
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel(),
                 config: ISAM2Config = ISAM2Config()):
        super().__init__(camera, world_T_imu0, noise, config)
        self._lag = FixedLag(config.fixed_lag, config.marginalize_every)
        self._params = config.isam2_params()
        self.isam = gtsam.ISAM2(self._params)
        self._ledger = FactorLedger()  # the factors of the ISAM2 object
        self._cache: dict[int, np.ndarray] = {}  # latest estimate per key (fallback for rebuilds)
        self._online: list[np.ndarray] = []
        self._online_cov: dict[int, np.ndarray] = {}  # frame -> 6x6 [dp; dtheta], ISAM2Config.online_covariance_every
        self._held: gtsam.KeyList | None = None  # all keys, for noRelinKeys (None = rebuild lazily)
        self._jumped: list[int] = []  # keys to relinearise in the next update (`_jumped_landmarks`)
        self._imu_p_cam = camera.imu_T_cam[:3, 3]  # the left camera's centre in the IMU frame
        self._per_frame.update({"jumped_landmarks": [], "variables_relinearized": [], "variables_reeliminated": [], "live_factors": []})

    # -- estimates -------------------------------------------------------------------------
    def _pose_estimate(self, k: int) -> np.ndarray:
        return self._cache[X(k)]

    def _sighting_pose(self, k: int) -> np.ndarray:
        return self._online[k]  # the EKF's choice too (its pose right after frame k); the lag may have dropped X(k)

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        key = L(landmark_id)
        value = self.isam.calculateEstimatePoint3(key)
        self._cache[key] = value
        return value

    # -- the update ------------------------------------------------------------------------
    def _commit(self, k, motion, stereo, values, new_ids, priors) -> None:
        leaving = self._leaving(k, stereo)  # (before this frame's factors enter the ledger)
        start = self._ledger.next_index
        graph = gtsam.NonlinearFactorGraph()
        for f in motion:
            graph.add(f)
            self._ledger.add(f)
        for lid, f in stereo + priors:
            graph.add(f)
            self._ledger.add(f, lid)
        if leaving:
            observed = {key for i in range(graph.size()) for key in graph.at(i).keys()}  # (not the anchor's)
            for f in leaving.anchor:
                graph.add(f)
                self._ledger.add(f)
        for lid in new_ids:
            self._landmarks[lid] = k
            self.stats["landmarks_added"] += 1
        for lid, _ in stereo:
            self._landmarks[lid] = k
        self.stats["factors_added"] += len(stereo)
        result = None
        params = self._update_params(regular=k % self.config.relinearize_skip == 0)
        if leaving:
            self._order_leaving_first(params, leaving, observed, values)
        try:
            result = self.isam.update(graph, values, params)
            if self._held is not None:
                for key in values.keys():
                    self._held.push_back(key)
        except RuntimeError as exc:
            if leaving:  # the window stays as it is until the next marginalisation
                self.stats["failed_marginalizations"] += 1
                leaving = None
            self._recover(exc, k, start, values)
        self._per_frame["variables_relinearized"].append(result.getVariablesRelinearized() if result else -1)
        self._per_frame["variables_reeliminated"].append(result.getVariablesReeliminated() if result else -1)
        world_T_imu = self._new_pose(k, values)
        self._cache[X(k)] = world_T_imu
        self._online.append(world_T_imu)
        self._jumped = self._jumped_landmarks(world_T_imu, [lid for lid, _ in stereo]) if result is not None else []
        self._per_frame["jumped_landmarks"].append(len(self._jumped))
        self.stats["jumped_landmarks"] += len(self._jumped)
        every = self.config.online_covariance_every
        if every is not None and k % every == 0:
            try:
                self._online_cov[k] = se3.covariance_from_gtsam(self.isam.marginalCovariance(X(k)))
            except RuntimeError:
                self.stats["failed_marginal_covariances"] += 1
        if leaving:
            self._marginalize(k, leaving)
        self._per_frame["live_factors"].append(len(self._ledger))

    def _new_pose(self, k: int, values: gtsam.Values) -> np.ndarray:
        """``X(k)`` after its frame's update. GTSAM can fail in the back-substitution too (an
        indeterminate landmark, seen with QR): then the smoother recovers as after a failed update, and
        if even that pose cannot be computed, keeps its prediction."""
        try:
            return self.isam.calculateEstimatePose3(X(k)).matrix()
        except RuntimeError as exc:
            self._recover(exc, k, self._ledger.next_index, values)
        try:
            return self.isam.calculateEstimatePose3(X(k)).matrix()
        except RuntimeError:
            return self._cache[X(k)]

    def _jumped_landmarks(self, world_T_imu: np.ndarray, lids: list[int]) -> list[int]:
        """Keys of the landmarks ``lids`` (seen in this frame) whose estimate lies farther from their
        linearisation point than ``relinearize_landmark_angle`` times their distance from the camera.
        Not those a marginal factor holds: iSAM2 keeps their linearisation point (``getFixedVariables``)."""
        angle = self.config.relinearize_landmark_angle
        if angle is None or not lids:
            return []
        fixed = self.isam.getFixedVariables()
        keys = [key for key in (L(lid) for lid in set(lids) if lid in self._landmarks) if not fixed.count(key)]
        if not keys:
            return []
        delta = self.isam.getDelta().vector(gtsam.KeyVector(keys)).reshape(-1, 3)
        theta = self.isam.getLinearizationPoint()
        points = np.array([theta.atPoint3(key) for key in keys]) + delta  # (a Point3 retracts by adding)
        centre = world_T_imu[:3, :3] @ self._imu_p_cam + world_T_imu[:3, 3]
        jumped = np.linalg.norm(delta, axis=1) > angle * np.linalg.norm(points - centre, axis=1)
        return [key for key, jump in zip(keys, jumped) if jump]

    def _update_params(self, regular: bool) -> gtsam.ISAM2UpdateParams:
        """The relinearisation of the next update. On a frame where it is ``regular`` (every
        ``relinearize_skip``-th), iSAM2's own check: every variable past ``relinearize_threshold``.
        Otherwise only the landmarks that jumped in the last update (`_jumped_landmarks`): every
        other key is held (``noRelinKeys``, which the parameters copy). GTSAM's ``relinearizeSkip``
        is 1, so that no other update (a rebuild's, one before a marginal) shifts the schedule."""
        p = gtsam.ISAM2UpdateParams()
        jumped, self._jumped = self._jumped, []
        if regular:
            return p
        held = self._held_keys()
        for key in jumped:
            held.remove(key)
        p.noRelinKeys = held
        for key in jumped:
            held.push_back(key)
        return p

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
            self._cache.update(factors.estimates_of(self.isam.calculateEstimate()))
        except RuntimeError:
            pass  # keep the cache: the poses and landmarks touched by the last good updates
        if new_values is not None:
            self._cache.update(factors.estimates_of(new_values))

    def _drop_landmark(self, lid: int) -> None:
        self.stats["dropped_factors"] += self._ledger.remove_landmark(lid)
        self._landmarks.pop(lid, None)  # (its cached value stays: a marginal factor may still hold it)
        self._dropped.add(lid)
        self._dropped_variable(lid)
        self.stats["dropped_landmarks"] += 1

    def _drop_degenerate_landmarks(self) -> None:
        """Drop every landmark that is behind (or too close to) all the cameras that observe it at the
        cached estimates: its stereo factors all have zero Jacobians there, so a rebuild would fail."""
        for lid in self._ledger.landmarks():
            if lid not in self._landmarks or L(lid) not in self._cache:
                continue
            m = self._cache[L(lid)]
            world_T_imus = [self._cache.get(self._ledger.factor(i).keys()[0]) for i in self._ledger.of_landmark(lid)]
            world_T_imus = np.array([T for T in world_T_imus if T is not None])
            if world_T_imus.size == 0:
                continue
            q = np.einsum("nij,j->ni", self.camera.cam_T_imu @ np.linalg.inv(world_T_imus), np.append(m, 1.0))
            if not np.any(q[:, 2] > self.config.min_depth):
                self._drop_landmark(lid)
                self.stats["dropped_degenerate"] += 1

    def _recover(self, exc: RuntimeError, k: int, start: int, new_values: gtsam.Values | None) -> None:
        """Rebuild after a failed update, dropping as little as it takes, until a rebuild succeeds.

        Each attempt drops what the error blames: the landmark GTSAM names; else (a pose, or no key)
        the stereo factors of the frame being added (ledger index ``start`` on); else, when the
        failure comes from an update that added nothing (final updates, the relinearisation before a
        marginal), the landmarks seen in the newest frame. Degenerate landmarks go too. Only
        when every attempt fails is the pose chain all that is kept (``last_resort_rebuilds``). The
        pose chain alone is determinate unless the fixed lag's marginal factors are not (they can
        leave a landmark without information); then the window restarts (`_restart_window`)."""
        self.stats["recoveries"] += 1
        self._snapshot(new_values)
        for attempt in range(self.config.max_recovery_attempts):
            key = factors.key_from_error(str(exc))
            kind, index = factors.key_kind(key) if key is not None else (None, -1)
            if kind == "l" and index in self._landmarks:
                self._drop_landmark(index)
            elif attempt > 0 or kind is not None:
                if not self._drop_frame_factors(start) and not self._drop_landmarks_of_frame(k):
                    break
            # (a first failure naming no key is retried as a plain rebuild at the cached estimates)
            self._drop_degenerate_landmarks()
            start = self._ledger.compacted_index(start)  # the rebuild compacts the ledger
            try:
                self._rebuild()
                return
            except RuntimeError as again:
                exc = again
        self.stats["last_resort_rebuilds"] += 1
        for lid in list(self._landmarks):
            self._drop_landmark(lid)
        try:
            self._rebuild()
        except RuntimeError:
            self._restart_window()

    def _restart_window(self) -> None:
        """Start the smoother again from the estimate of the window's first pose: the marginal factors
        are dropped and that pose gets the prior frame 0 has (``window_restarts``). What the marginal
        factors held about the past is lost; the pose chain from there is determinate."""
        self.stats["window_restarts"] += 1
        for i in self._ledger.live():
            if isinstance(self._ledger.factor(i), gtsam.LinearContainerFactor):
                self._ledger.remove(i)
        first = self._lag.first_live_pose
        self._ledger.add(factors.prior_factor(self._cache[X(first)], self.noise, first))
        self._rebuild()

    def _drop_frame_factors(self, start: int) -> bool:
        """Drop the stereo factors from ledger index ``start`` on (a landmark they introduced, whole)."""
        lids = {self._ledger.landmark(i) for i in self._ledger.since(start)} - {None}
        for lid in lids:
            own = self._ledger.of_landmark(lid)
            if all(i >= start for i in own):
                self._drop_landmark(lid)  # seen for the first time in this frame
            else:
                self.stats["dropped_factors"] += sum(self._ledger.remove(i) for i in own if i >= start)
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
        self._ledger.compact()
        graph = gtsam.NonlinearFactorGraph()
        keys: set[int] = set()
        for f in self._ledger.factors():
            graph.add(f)
            keys.update(f.keys())
        self.isam = gtsam.ISAM2(self._params)
        self._held = None
        self.isam.update(graph, factors.values_at(self._cache, keys))

    # -- bounded memory --------------------------------------------------------------------
    def _leaving(self, k: int, stereo: list) -> _Leaving | None:
        """What frame ``k``'s update marginalises (`FixedLag.leaving`, less the landmarks of its ``stereo`` factors),
        with the window's anchor (``ISAM2Config.window_anchor_sigma``): a prior on the new first pose at
        its estimate. None when nothing is due, or when that estimate fails (a failed marginalisation:
        the smoother recovers, and the window stays as it is until the next)."""
        if not self._lag.due(k):
            return None
        old_poses, old_lms = self._lag.leaving(k, self._landmarks)
        if not old_poses:
            return None
        seen = {lid for lid, _ in stereo}
        old_lms = [lid for lid in old_lms if lid not in seen]
        anchor = []
        if self.config.window_anchor_sigma is not None:
            try:
                world_T_imu = self.isam.calculateEstimatePose3(X(old_poses.stop)).matrix()
            except RuntimeError as exc:
                self.stats["failed_marginalizations"] += 1
                self._recover(exc, k, self._ledger.next_index, None)
                return None
            anchor.append(factors.prior_factor(world_T_imu, self.noise, old_poses.stop, sigma=self.config.window_anchor_sigma))
        keys = [X(j) for j in old_poses] + [L(lid) for lid in old_lms]
        index, graph = self.isam.getVariableIndex(), self.isam.getFactorsUnsafe()
        near = set(keys)
        for key in keys:
            for i in index.at(key):
                near.update(graph.at(i).keys())
        return _Leaving(old_poses, old_lms, keys, near, anchor)

    def _order_leaving_first(self, params: gtsam.ISAM2UpdateParams, leaving: _Leaving, observed: set[int],
                             values: gtsam.Values) -> None:
        """Make the update re-eliminate the cliques that hold the leaving keys or their neighbours in the
        graph (and their ancestors), with the leaving keys ordered first (``constrainedKeys``) and the
        keys of the frame's factors last, as iSAM2 orders them by itself.

        Why the neighbours suffice: the separator of a clique is the set of variables outside its
        subtree adjacent to one inside, so a clique whose separator holds a leaving key has a neighbour
        of that key in its subtree, and is re-eliminated as that neighbour's clique or its ancestor.
        (GTSAM's smoother marks the same cliques by walking the Bayes tree, which the Python wrapper
        does not expose.)"""
        order, gone = gtsam.KeyGroupMap(), set(leaving.keys)
        for key in list(self.isam.getLinearizationPoint().keys()) + list(values.keys()):
            order.insert2(key, 0 if key in gone else 2 if key in observed else 1)
        marked = gtsam.KeyList()
        for key in leaving.near:
            marked.push_back(key)
        params.constrainedKeys = order
        params.extraReelimKeys = marked

    def _marginalize(self, k: int, leaving: _Leaving) -> None:
        """Marginalise the leaving poses and landmarks on iSAM2's own Bayes tree, as GTSAM's
        ``IncrementalFixedLagSmoother`` does: the frame's update made them leaves
        (`_order_leaving_first`), and ``marginalizeLeaves`` replaces their factors by the marginal, a
        ``LinearContainerFactor`` at the current linearisation point; iSAM2 keeps the linearisation
        points of its variables fixed. A rebuild at the current estimate instead takes a Gauss-Newton
        step from there for the whole window, which moved 0027.npz's online pose by 0.8 m at its first
        marginalisation.

        The marginal keeps the linearisation point of the leaving keys' neighbours for good. So a
        landmark among them that jumped in this frame's update (`_jumped_landmarks`: one tracked across
        the whole window) is relinearised first, in an update of its own, instead of in the next frame's
        (``relinearizations_before_marginal``). Taken at its stale point, such a marginal lifted the
        online ATE of the default synthetic drive's seed 0 from 0.10 to 0.18 m."""
        leaves = gtsam.KeyList()
        for key in leaving.keys:
            leaves.push_back(key)
        try:
            if any(key in leaving.near for key in self._jumped):
                self.stats["relinearizations_before_marginal"] += 1
                params = self._update_params(regular=False)
                self._order_leaving_first(params, leaving, set(), gtsam.Values())
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            for j in leaving.poses:
                self._cache[X(j)] = self.isam.calculateEstimatePose3(X(j)).matrix()
            for lid in leaving.landmarks:
                self._cache[L(lid)] = self.isam.calculateEstimatePoint3(L(lid))
            added, deleted = self.isam.marginalizeLeavesWithIndices(leaves)
        except RuntimeError as exc:  # leave the window as it is this time; try again at the next marginalisation
            self.stats["failed_marginalizations"] += 1
            self._recover(exc, k, self._ledger.next_index, None)
            return
        added = sorted(added)
        if added != list(range(self._ledger.next_index, self._ledger.next_index + len(added))):
            # iSAM2 appends the marginal factors, as the ledger does; anything else is a bug
            raise RuntimeError(f"factor ledger out of step with iSAM2: marginal factors {added}, ledger at {self._ledger.next_index}")
        self._lag.freeze(leaving.poses, leaving.landmarks, self._cache)
        for lid in leaving.landmarks:
            self._landmarks.pop(lid)
            self._marginalized.add(lid)
        for i in deleted:
            self._ledger.remove(i)
        held = self.isam.getFactorsUnsafe()
        for i in added:
            self._ledger.add(held.at(i))
        self.stats["marginalizations"] += 1
        self.stats["marginalized_poses"] += len(leaving.poses)
        self.stats["marginalized_landmarks"] += len(leaving.landmarks)
        for key in leaving.keys:
            self._cache.pop(key, None)
        self._held = None  # (rebuilt from the live keys when next needed)

    # -- outputs ---------------------------------------------------------------------------
    def _final_updates(self) -> None:
        p = gtsam.ISAM2UpdateParams()
        p.force_relinearize = True
        for _ in range(self.config.final_updates):
            try:
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), p)
            except RuntimeError as exc:
                self._recover(exc, self._k, self._ledger.next_index, None)

    def graph(self) -> gtsam.NonlinearFactorGraph:
        """The live factors (every factor iSAM2 holds), e.g. for a batch solve of the same problem."""
        g = gtsam.NonlinearFactorGraph()
        for f in self._ledger.factors():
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
        smoothed = self._lag.smoothed(est, self._k + 1)
        lm = dict(self._lag.landmarks)
        for lid in self._landmarks:
            lm[lid] = est.atPoint3(L(lid))
        covs = {}
        chosen = self.map_variables(lm)
        for lid in self.asked_variables(chosen, marginal_ids):
            try:
                covs[lid] = self.isam.marginalCovariance(L(lid))
            except RuntimeError:
                self.stats["failed_marginal_covariances"] += 1
        out = self._estimate(smoothed, np.array(self._online), lm, covs, chosen)
        if self._online_cov:
            out.pose_cov = np.full((self._k + 1, 6, 6), np.nan)
            for k, P in self._online_cov.items():
                out.pose_cov[k] = P
        out.stats["backend"] = "isam2"
        return out
