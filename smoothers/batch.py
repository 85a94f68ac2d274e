"""The batch reference solve: the graph of :mod:`vislam.smoothers.frontend`, solved once at the end."""

from __future__ import annotations

import gtsam
import numpy as np

from vislam.core.camera import StereoCamera
from vislam.core.estimation import Estimate, NoiseModel
from vislam.smoothers import factors
from vislam.smoothers.config import BatchConfig, ISAM2Config
from vislam.smoothers.frontend import GraphFrontEnd
from vislam.smoothers.factors import L, X


class BatchSmoother(GraphFrontEnd):
    """The same graph, accumulated and solved once at ``result()`` (LM with diagonal damping, or Dogleg).

    Gates use the initial guesses (dead-reckoned poses, first triangulations): there is no online
    estimate, so ``world_T_imu`` and ``smoothed_world_T_imu`` both hold the batch solution.
    Marginal covariances for ``marginal_ids`` come from ``gtsam.Marginals``.
    """

    def __init__(self, camera: StereoCamera, world_T_imu0: np.ndarray, noise: NoiseModel = NoiseModel(),
                 config: ISAM2Config = ISAM2Config(), batch: BatchConfig = BatchConfig()):
        """``config``: the graph's settings (gates, robust kernel); ``batch``: the solve's."""
        super().__init__(camera, world_T_imu0, noise, config)
        self.batch = batch
        self.graph = gtsam.NonlinearFactorGraph()
        self.initial = gtsam.Values()

    def _pose_estimate(self, k: int) -> np.ndarray:
        return self.initial.atPose3(X(k)).matrix()

    def _landmark_estimate(self, landmark_id: int) -> np.ndarray:
        return self.initial.atPoint3(L(landmark_id))

    def _commit(self, k, motion, stereo, values, new_ids, priors) -> None:
        for f in motion:
            self.graph.add(f)
        for _, f in priors:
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
        sol = factors.solve_batch(self.graph, self.initial, self.batch.method, self.batch.max_iterations)
        world_T_imu = np.array([sol.atPose3(X(j)).matrix() for j in range(self._k + 1)])
        lm = {lid: sol.atPoint3(L(lid)) for lid in self._landmarks}
        covs = {}
        chosen = self.map_variables(lm)
        asked = self.asked_variables(chosen, marginal_ids)
        if asked:
            marginals = gtsam.Marginals(self.graph, sol)
            covs = {lid: marginals.marginalCovariance(L(lid)) for lid in asked}
        out = self._estimate(world_T_imu, world_T_imu.copy(), lm, covs, chosen)
        out.stats["backend"] = "batch"
        out.stats["final_error"] = float(self.graph.error(sol))
        out.stats["initial_error"] = float(self.graph.error(self.initial))
        return out
