"""Settings of the smoothers: `ISAM2Config` (the graph both build, and iSAM2) and `BatchConfig` (the batch solve)."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

from vislam.core import chi2


# `ISAM2Config.robust_kernel` -> the GTSAM M-estimator
ROBUST_KERNELS = {"huber": gtsam.noiseModel.mEstimator.Huber, "geman-mcclure": gtsam.noiseModel.mEstimator.GemanMcClure}


@dataclass(frozen=True)
class ISAM2Config:
    """iSAM2 and graph settings.

    ``robust_kernel`` weighs each stereo factor by its whitened 3-D residual norm ``r`` with threshold
    ``robust_k`` (block reweighting): ``"huber"`` (weight ``min(1, k / r)``) or ``"geman-mcclure"``
    (``k^2 / (k^2 + r^2)`` squared: redescending, so a gross outlier loses its pull instead of keeping
    a constant one; Geman & McClure 1987, as in GTSAM's ``mEstimator.GemanMcClure``). 2.8 = sqrt of
    the 95% chi-square quantile with 3 dof. ``robust_k = None`` turns the kernel off (for the
    consistency comparison with the EKF, whose outlier gate is a chi-square test instead).
    """

    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10  # frames between iSAM2's relinearisation checks of every variable
    factorization: str = "CHOLESKY"  # or "QR"
    robust_kernel: str = "huber"  # or "geman-mcclure"
    robust_k: float | None = 2.8
    # Predicted-reprojection check for an existing landmark: squared Mahalanobis distance of
    # z - z_hat with S = H_m P_m H_m^T + H_x W H_x^T + s^2 I (P_m: its triangulation covariance,
    # W: this step's process noise), against the chi-square(4) quantile of this probability (the EKF's
    # gate, EKFConfig.chi2_probability, has the same form). None = no check.
    reprojection_probability: float | None = 0.999
    # ... but never reject an observation that reprojects within this many pixels (every coordinate):
    # the chi-square test alone rejects a third of the real observations of 03.npz, whose errors
    # exceed the 1 px model; the robust kernel handles those, the gate is for gross errors.
    reprojection_floor_px: float = 10.0
    min_depth: float = 0.1  # m; an existing landmark must be this far in front of the predicted camera
    # uR's sigma in a landmark's sightings after its first, in units of its sigma there (`factors`):
    # 1 for a right image matched to the left in every frame; `vislam calibrate` fits it from the data
    # for trackers whose right tracks drift (`calibration.select_right_sigma_ratio`).
    right_sigma_ratio: float = 1.0
    # A landmark's track is cut after this many accepted sightings: the next one starts a new variable,
    # triangulated there. For trackers whose left and right tracks drift apart as a random walk
    # (`vislam calibrate` measures the drift and sets the sighting at which it passes the pixel sigma,
    # `calibration.track_drift`): past it a sighting's offset from the point its first ones fixed is
    # mostly drift, which the independent-sightings model does not represent. None = tracks as recorded.
    max_track_sightings: int | None = None
    # Frames kept in the smoother (vislam.smoothers.fixed_lag): the cost per frame stays flat however long
    # the drive. 0 = keep everything (full smoothing, what the consistency check compares against).
    fixed_lag: int = 100
    marginalize_every: int = 10  # frames between marginalisations (fixed_lag > 0)
    # At each marginalisation, a prior with these standard deviations [dp; dtheta] (m, rad) on the
    # window's new first pose at its estimate (fixed_lag > 0; None = none). Every factor of the window
    # is invariant to a rigid motion of the whole window, so the marginal factor alone fixes its gauge,
    # as loosely as the drift so far: the window's absolute uncertainty grows with the drive while its
    # relative one does not, and GTSAM 4.3's Cholesky rejects a clique whose equilibrated condition
    # number passes 6.7e7, about the square of their ratio (the README at dd049b8, "The window's anchor"). The
    # anchor caps the absolute part: 0.1 m plus 0.01 rad over a window of ~100 m, about 1 m, a
    # thousand times the relative (mm), so a condition number near 1e6. It is loose against what the
    # frames still to come revise of the first pose (mm to cm): frame 0's prior there (1 mm, 1e-4 rad)
    # held it and raised the synthetic ATE by up to 75% at a 30-frame lag. Window covariances are
    # then those of a window known to the anchor's uncertainty.
    window_anchor_sigma: tuple[float, ...] | None = (0.1, 0.1, 0.1, 0.01, 0.01, 0.01)
    # A landmark seen in the frame whose estimate lies farther from its linearisation point than this
    # times its distance from the camera is relinearised in the next frame's update instead of waiting
    # for the skip (before the marginal, in a frame that marginalises next to it). Its move turns the
    # ray to it by up to that angle (rad), and iSAM2 relinearises a pose whose rotation moves
    # `relinearize_threshold` (0.1 rad), hence the same default. A far landmark triangulated from one
    # noisy disparity otherwise jumps by tens of metres on a stale linearisation, can land behind the
    # cameras and drag the poses. One update per frame still: a second update in the same frame (the
    # rule before this one) was about as accurate and twice as slow (the README at dd049b8, "Relinearising a landmark
    # that jumps"). None = plain iSAM2.
    relinearize_landmark_angle: float | None = 0.1
    final_updates: int = 2  # extra forced-relinearisation iSAM2 updates in result(), 0 = none
    # Every this many frames, the online marginal covariance of the new pose (right after its update,
    # in Estimate.pose_cov, NaN on the other frames): what the EKF's pose covariance should match.
    # Each costs a marginal (tens of ms). None = no pose covariances.
    online_covariance_every: int | None = None
    max_recovery_attempts: int = 5  # per failed update, before falling back to the pose chain
    # A weak copy of each new landmark's first sighting (`factors.landmark_priors`: bearing and range
    # from that pose, the stereo covariance times this squared): 1e-4 of one sighting's information,
    # which moves no estimate measurably, but keeps a landmark determinate when its stereo factors
    # carry none (relinearised behind every camera it is seen from, where GTSAM's stereo factor has
    # zero Jacobians, or all of its sightings down-weighted by the kernel). Without it GTSAM finds the
    # system indeterminate, and the rebuild after it moved 0027.npz's heading by 5 degrees (the README at dd049b8).
    # None = no such factor.
    landmark_prior_scale: float | None = 100.0

    def __post_init__(self):
        def positive_or_none(name, minimum=0.0):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v > minimum):
                raise ValueError(f"{name} must be a number > {minimum} or None, got {v!r}")

        if self.factorization.upper() not in ("CHOLESKY", "QR"):
            raise ValueError(f"factorization must be 'CHOLESKY' or 'QR', got {self.factorization!r}")
        every = self.online_covariance_every
        if every is not None and not (isinstance(every, int) and not isinstance(every, bool) and every >= 1):
            raise ValueError(f"online_covariance_every must be a whole number >= 1 or None, got {every!r}")
        lag = self.fixed_lag
        if not (isinstance(lag, int) and not isinstance(lag, bool) and (lag == 0 or lag >= 2)):
            raise ValueError(f"fixed_lag must be at least 2 frames (or 0: full smoothing), got {lag!r}")
        cut = self.max_track_sightings
        if cut is not None and not (isinstance(cut, int) and not isinstance(cut, bool) and cut >= 2):
            raise ValueError(f"max_track_sightings must be a whole number >= 2 or None, got {cut!r}")
        if not (isinstance(self.right_sigma_ratio, (int, float)) and self.right_sigma_ratio >= 1.0):
            raise ValueError(f"right_sigma_ratio must be a number >= 1, got {self.right_sigma_ratio!r}")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"robust_kernel must be one of {', '.join(ROBUST_KERNELS)}, got {self.robust_kernel!r}")
        for name in ("robust_k", "relinearize_landmark_angle", "landmark_prior_scale"):
            positive_or_none(name)
        anchor = self.window_anchor_sigma
        if anchor is not None and not (len(anchor) == 6 and all(isinstance(v, (int, float)) and v > 0 for v in anchor)):
            raise ValueError(f"window_anchor_sigma must be 6 numbers > 0 (m, m, m, rad, rad, rad) or None, got {anchor!r}")
        if self.reprojection_probability is not None:
            chi2.quantile(self.reprojection_probability, 4)  # validates the range
        for name in ("relinearize_threshold", "reprojection_floor_px", "min_depth"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("relinearize_skip", "marginalize_every", "max_recovery_attempts"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.final_updates < 0:
            raise ValueError(f"final_updates must be >= 0, got {self.final_updates}")

    def isam2_params(self) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.relinearize_threshold)
        p.relinearizeSkip = 1  # the smoother counts frames (ISAM2Smoother._update_params)
        p.setFactorization(self.factorization.upper())
        return p


@dataclass(frozen=True)
class BatchConfig:
    """The batch solve of `vislam.smoothers.batch.BatchSmoother` (see `vislam.smoothers.factors.solve_batch`)."""

    method: str = "lm"  # "lm" (diagonal damping) or "dogleg"
    max_iterations: int = 100

    def __post_init__(self):
        if self.method not in ("lm", "dogleg"):
            raise ValueError(f"method must be 'lm' or 'dogleg', got {self.method!r}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
