"""Bounded memory for the iSAM2 smoother (``ISAM2Config.fixed_lag``).

Every ``marginalize_every`` frames, poses older than the lag and the landmarks last seen before it
are marginalised at the current linearisation point on iSAM2's Bayes tree
(`vislam.smoothers.isam2.ISAM2Smoother._marginalize`). Their last estimates are kept for the
smoothed outputs. A landmark seen again after it left becomes a new variable (the front end's), so
every accepted observation is used and the window holds only what was seen within the lag: the cost
per frame stays flat however often a drive comes back to old landmarks.
"""

from __future__ import annotations

import gtsam
import numpy as np

from vislam.smoothers.factors import L, X


class FixedLag:
    """Which variables leave the window and when, and the last estimates of those that left."""

    def __init__(self, lag: int, every: int):
        """``lag`` frames kept (0: every frame, full smoothing), marginalised every ``every`` frames."""
        self.lag, self.every = lag, every
        self.first_live_pose = 0
        self.poses: dict[int, np.ndarray] = {}  # pose index -> its last world_T_imu
        self.landmarks: dict[int, np.ndarray] = {}  # landmark id -> its last point

    def due(self, k: int) -> bool:
        return self.lag > 0 and k >= self.lag and k % self.every == 0

    def leaving(self, k: int, landmarks: dict[int, int]) -> tuple[range, list[int]]:
        """The poses before ``k - lag + 1`` still live, and the live ``landmarks`` (variable -> frame of
        its latest sighting) last seen before it."""
        cut = k - self.lag + 1
        old_lms = [lid for lid, last in landmarks.items() if last < cut]
        return range(self.first_live_pose, max(cut, self.first_live_pose)), old_lms

    def freeze(self, poses: range, landmark_ids: list[int], estimates: dict[int, np.ndarray]) -> None:
        """Keep the last estimates of the variables that left; the window now starts after ``poses``."""
        for j in poses:
            self.poses[j] = estimates[X(j)]
        for lid in landmark_ids:
            self.landmarks[lid] = estimates[L(lid)]
        self.first_live_pose = poses.stop

    def smoothed(self, estimate: gtsam.Values, num_poses: int) -> np.ndarray:
        """``world_T_imu`` of frames ``0 .. num_poses - 1``: frozen, or from ``estimate``."""
        return np.array([self.poses[j] if j in self.poses else estimate.atPose3(X(j)).matrix()
                         for j in range(num_poses)])
