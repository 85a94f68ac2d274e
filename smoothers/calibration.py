"""The noise model fitted from the data alone: variance-component estimation over windowed smoother solves.

The drive is cut into windows of ``CalibrationConfig.window`` frames. Each window is the smoother's
own graph (:mod:`vislam.smoothers.factors`): a Pose3 per frame, a ``BetweenFactorPose3`` per step with
``W(tau) = tau diag(q)`` and a ``GenericStereoFactor3D`` per valid observation of a landmark seen at
least twice in it (Huber on the stereo residual), its first pose held by a tight prior (the gauge).
Each window is solved by Levenberg-Marquardt and linearised at its solution: whitened Jacobian
``A`` (rows = residual components), whitened residual ``r``.

Helmert's variance-component estimation (Förstner 1979; Koch, *Parameter Estimation and Hypothesis
Testing in Linear Models*, 1999, 3.6): for a correctly weighted linear-Gaussian problem a residual
component ``i`` at the solution has ``E[r_i^2] = 1 - h_i`` with the leverage
``h_i = a_i^T (A^T A)^-1 a_i`` (the diagonal of the hat matrix; ``sum h_i`` = the number of unknowns).
So the studentised residuals ``t_i = r_i / sqrt(1 - h_i)`` of one noise component (one axis of the
process noise, or all pixels) have unit variance, and a variance ``s^2`` is rescaled by the robust
variance of its ``t_i`` (:func:`robust_scale`: outliers and the Huber tail do not inflate it):

    s^2  <-  s^2 * (1.4826 median |t_i|)^2.

Windows are independent problems, so their studentised residuals pool exactly. Re-solve with the
new values and repeat until every fitted standard deviation changes by less than ``tolerance``.
Where the map from values to rescaled values overshoots (a slope below -1 at its fixed point, as for
the forward process noise on drives with lagging tracks, which otherwise settles into a two-cycle of
+-1%), a component's step turns against its last one: the share of the step applied is then halved,
and doubled back (up to the whole step) while the steps keep their sign (the sign rule of Rprop,
Riedmiller & Braun 1993). Convergence is judged on the whole step: the fixed point is the same.
A component whose redundancy ``sum (1 - h_i)`` at the starting values is below ``min_redundancy`` (e.g.
the process noise of a drive with almost no features) is not identifiable: it keeps its starting
value and is reported.

With ``fit_velocity_bias`` (the default) a constant bias ``b`` of the measured body velocities is
fitted with the variances: ``b <- b + median(e_k / tau_k)``, where the between-factor residual
``e_k`` (our ``[dp; dtheta]`` order) is the motion the visual constraints took away from the
integrated velocities. The window solutions absorb part of a bias, so each step under-corrects and
the iteration approaches the fixed point from one side (dividing by ``1 - h`` overshoots and
oscillates on drives with few features). The forward speed's bias is not fitted
(``velocity_bias_axes``): a stereo depth scale error ``s`` (a baseline or a disparity offset off; the
upstream tracks show ~1% of it) makes the visual forward motion ``(1 + s) v tau`` and a bias ``b``
makes the measured one ``(v + b) tau``, the same residual while the speed stays near constant, as it
does over a drive's windows: the data cannot tell them apart, and a fitted ``b`` then moves dead
reckoning by the vision's scale error (0036: 0.10 m/s; 0001: 0.18 m/s). The other axes have no such double: the
vehicle's lateral and vertical velocities are near zero, so a scale error makes no residual there,
and rotation is scale-free.

For the same reason the forward process noise is fitted with a depth scale per window as a nuisance
(``forward_depth_scale``): the scale error ``s`` of a window puts ``s x_k`` into the studentised forward
between residual of its step ``k``, with ``x_k = v_k sqrt(tau_k / q_px)`` (the whitened forward motion
the velocities measure). Left in, it is read as forward velocity noise: 59% of the fitted ``q_px`` on
the upstream drive 0036, 77% on 0001 and 12% on 0095, so that the smoother then
lets the vision's scale pull the forward motion. Each window's ``s`` is the L1 fit of ``t_k = s x_k``
(the median of ``t_k / x_k`` weighted by ``|x_k|``: the tracks' outliers do not move it), its
``t_k - s x_k`` times ``sqrt(n / (n - 1))`` (the degree of freedom it takes) are what the scale is
taken from, and the window's redundancy loses one.

The smoother's robust kernel is chosen by the asymptotic variance it would give on these residuals
(Huber 1964; Hampel et al., *Robust Statistics*, 1986, 4.2): an M-estimator with the radial weight
``w(r)`` of the whitened 3-vector ``e`` (``psi(e) = w(|e|) e``) has, for isotropic ``e``, the
variance ``V = (E[w^2 r^2] / 3) / (E[w] + E[r w'(r)] / 3)^2`` relative to least squares on Gaussian
data (the sandwich ``E[psi psi^T] E[d psi / d e]^-2``). The expectations are taken over the
studentised stereo residuals of the last iteration, without Huber's weight (:func:`unweighted`), of
the observations the smoother's reprojection gate would keep (every coordinate within ``gate_px``:
beyond it the gate, not the kernel, rejects). :func:`kernel_weights` has Huber's and Geman-McClure's
``w`` and ``r w'`` at the smoother's threshold; the smaller ``V`` wins. On Gaussian residuals Huber
gives ~1.00 and Geman-McClure ~1.17 (it down-weights inliers); when moderate errors within the gate
are common, Huber's constant pull of each inflates its ``V`` and the redescending kernel wins. No
choice is made from fewer observations than would put 10 Gaussian components beyond 3 sigma.

Nothing here reads ground truth.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.stats

from vislam.core.datasets.base import Dataset
from vislam.core.estimation import NoiseModel, motion_increment, repeated_rows
from vislam.smoothers import factors
from vislam.smoothers.config import ROBUST_KERNELS
from vislam.smoothers.factors import L, X

MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian / its median absolute deviation
_GAUGE_SIGMA = 1e-6  # the prior holding each window's first pose
_GTSAM_TO_OURS = np.array([3, 4, 5, 0, 1, 2])  # GTSAM row [dtheta; dp] -> our axis [dp; dtheta]
COMPONENTS = ("q_px", "q_py", "q_pz", "q_rx", "q_ry", "q_rz", "pixel")
TAIL = 3.0  # |t| of a pixel residual component counted in the reported tail share
GAUSSIAN_TAIL = math.erfc(TAIL / math.sqrt(2.0))  # P(|N(0, 1)| > TAIL) = 0.27%
MIN_EXPECTED_TAIL = 10.0  # Gaussian components beyond TAIL the kernel choice needs to see


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of the fit (see the module docstring)."""

    window: int = 40  # frames per window
    max_iterations: int = 30
    tolerance: float = 0.01  # largest relative change of a fitted standard deviation at convergence
    # ... or in standard errors of the value (a bias always). The bias iteration under-corrects by the
    # fraction the windows absorb (up to ~0.9 with few features), so what remains is below ~10 steps:
    # half a standard error at most.
    se_tolerance: float = 0.05
    min_redundancy: float = 20.0  # per component; below it the value is kept and reported
    max_leverage: float = 0.95  # residual components with a larger leverage carry no information
    huber_k: float = 2.8  # on the whitened stereo residual, as the smoother's default
    right_sigma_ratio: float = 1.0  # of uR in tracked sightings (ISAM2Config.right_sigma_ratio), as the smoother's
    gate_px: float = 10.0  # the smoother's reprojection floor (ISAM2Config.reprojection_floor_px): the kernel choice's bound
    fit_velocity_bias: bool = True
    fit_right_sigma_ratio: bool = True  # choose right_sigma_ratio first (`select_right_sigma_ratio`)
    fit_track_cut: bool = True  # measure the tracks' drift and where the smoother cuts them (`track_drift`)
    # The axes [v; w] of the velocity bias the fit estimates (module docstring): not the forward speed's.
    velocity_bias_axes: tuple[bool, ...] = (False, True, True, True, True, True)
    forward_depth_scale: bool = True  # a depth scale per window, a nuisance of the forward process noise's fit
    lm_iterations: int = 30

    def __post_init__(self):
        if self.window < 3:
            raise ValueError(f"window must be at least 3 frames, got {self.window}")
        if self.max_iterations < 1 or self.lm_iterations < 1:
            raise ValueError("max_iterations and lm_iterations must be >= 1")
        if not 0 < self.tolerance < 1 or not 0 < self.se_tolerance < 1 or not 0 < self.max_leverage < 1:
            raise ValueError("tolerance, se_tolerance and max_leverage must lie in (0, 1)")
        if self.min_redundancy < 0 or not self.huber_k > 0 or not self.gate_px > 0:
            raise ValueError("min_redundancy must be >= 0, huber_k and gate_px > 0")


@dataclass
class Calibration:
    """The fitted noise model and how the fit went."""

    noise: NoiseModel
    converged: bool
    iterations: int
    redundancy: dict[str, float]  # per component, at the last iteration
    identifiable: dict[str, bool]
    history: list[dict] = field(default_factory=list)  # per iteration: process_noise, pixel_sigma, velocity_bias
    windows: int = 0
    windows_failed: int = 0
    observations: int = 0  # stereo observations in the window graphs
    outlier_fraction: float = 0.0  # of stereo residual components with |t| > TAIL (a Gaussian has 0.27%)
    tail_components: int = 0  # the components behind outlier_fraction and kernel_variance
    kernel_variance: dict[str, float] = field(default_factory=dict)  # asymptotic V per kernel (module docstring)
    right_sigma: RightSigmaChoice | None = None  # `select_right_sigma_ratio`'s choice (fit_right_sigma_ratio)
    depth_scales: int = 0  # windows whose depth scale was taken out of q_px's residuals (forward_depth_scale), last iteration
    drift: TrackDrift | None = None  # the tracks' drift (`track_drift`, fit_track_cut)

    @property
    def max_track_sightings(self) -> int | None:
        """Where the smoother cuts the tracks (`TrackDrift.cut_after` at the fitted pixel sigma)."""
        return None if self.drift is None else self.drift.cut_after(self.noise.pixel_sigma)

    @property
    def right_sigma_ratio(self) -> float:
        return 1.0 if self.right_sigma is None else self.right_sigma.ratio

    @property
    def robust_kernel(self) -> str | None:
        """The kernel with the smallest asymptotic variance on the residuals; None when too few to tell."""
        return min(self.kernel_variance, key=self.kernel_variance.get) if self.kernel_variance else None

    def summary(self) -> dict:
        n = self.noise
        return {
            "process_noise": list(n.process_noise), "pixel_sigma": n.pixel_sigma,
            "velocity_bias": list(n.velocity_bias), "converged": self.converged, "iterations": self.iterations,
            "redundancy": self.redundancy, "identifiable": self.identifiable, "windows": self.windows,
            "windows_failed": self.windows_failed, "observations": self.observations,
            "outlier_fraction": self.outlier_fraction, "tail_components": self.tail_components,
            "kernel_variance": self.kernel_variance, "robust_kernel": self.robust_kernel, "history": self.history,
            "right_sigma_ratio": self.right_sigma_ratio, "depth_scales": self.depth_scales,
            "right_sigma_mean_square_m2": None if self.right_sigma is None else self.right_sigma.mean_square,
            "track_drift_px2": None if self.drift is None else self.drift.rate,
            "track_drift_standard_error_px2": None if self.drift is None else self.drift.standard_error,
            "max_track_sightings": self.max_track_sightings,
        }


@dataclass
class _Window:
    """One window's data: its frames ``[start, stop)`` and the stereo rows it uses."""

    dataset: Dataset
    start: int
    stop: int
    frames: np.ndarray  # (n,) frame of each stereo row
    ids: np.ndarray  # (n,) landmark id
    z: np.ndarray  # (n, 4)
    tracked: np.ndarray  # (n,) bool: a sighting after the landmark's first usable one in the drive
    values: gtsam.Values | None = None  # the last solution (warm start)


def _windows(dataset: Dataset, noise: NoiseModel, length: int) -> list[_Window]:
    """Windows of ``length`` frames (the last one absorbs a short remainder) with their usable rows:
    valid (disparity/depth gates), one per landmark and frame, landmarks seen at least twice."""
    out = []
    T = dataset.num_frames
    obs = dataset.observations
    usable = dataset.camera.valid(obs.pixels, noise.min_disparity, noise.max_depth) if obs.count else np.zeros(0, bool)
    first_frame = np.full(int(obs.landmark_ids.max()) + 1 if obs.count else 0, T)
    np.minimum.at(first_frame, obs.landmark_ids[usable], obs.frames_of_rows()[usable])
    starts = list(range(0, max(T - length // 2, 1), length))
    for i, a in enumerate(starts):
        b = starts[i + 1] if i + 1 < len(starts) else T
        rows = np.arange(dataset.observations.frame_ptr[a], dataset.observations.frame_ptr[b])
        ids = dataset.observations.landmark_ids[rows]
        z = dataset.observations.pixels[rows]
        fr = dataset.observations.frames_of_rows()[rows] if rows.size else np.zeros(0, dtype=np.int64)
        ok = dataset.camera.valid(z, noise.min_disparity, noise.max_depth) if rows.size else np.zeros(0, bool)
        keep = np.zeros(rows.size, dtype=bool)
        for k in np.unique(fr):
            sel = np.flatnonzero(fr == k)
            keep[sel] = ok[sel] & ~repeated_rows(ids[sel], ok[sel])
        ids, z, fr = ids[keep], z[keep], fr[keep]
        uniq, counts = np.unique(ids, return_counts=True)
        twice = np.isin(ids, uniq[counts >= 2])
        if np.any(twice):  # a window without stereo rows tells nothing: its poses follow the velocities
            out.append(_Window(dataset, a, b, fr[twice], ids[twice], z[twice], fr[twice] > first_frame[ids[twice]]))
    return out


def _graph(w: _Window, noise: NoiseModel, huber_k: float, right_sigma_ratio: float = 1.0,
           motion: bool = True) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The window's graph (prior, then between factors, then stereo factors: the row order the
    statistics rely on) and its initial values (the last solution, else dead reckoning and the
    triangulation at each landmark's first sighting). ``motion = False`` leaves the between factors out
    (the vision-only solve of `select_right_sigma_ratio`), but for steps into a frame without stereo rows,
    which keep the measured motion tightly: such a frame is otherwise indeterminate."""
    ds = w.dataset
    g = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    pose = np.eye(4)
    g.add(gtsam.PriorFactorPose3(X(w.start), factors.pose3(pose), gtsam.noiseModel.Isotropic.Sigma(6, _GAUGE_SIGMA)))
    poses = {w.start: pose}
    seen = set(w.frames.tolist())
    for k in range(w.start + 1, w.stop):
        tau = float(ds.timestamps[k] - ds.timestamps[k - 1])
        u = noise.corrected(ds.velocities[k - 1])
        if motion:
            g.add(factors.between_factor(k, u, tau, noise))
        elif k not in seen:
            g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), factors.pose3(motion_increment(u, tau)),
                                           gtsam.noiseModel.Isotropic.Sigma(6, _GAUGE_SIGMA)))
        pose = pose @ motion_increment(u, tau)
        poses[k] = pose
    stereo = factors.StereoFactory(ds.camera, noise.pixel_sigma, huber_k, right_sigma_ratio=right_sigma_ratio)
    for f in stereo.of_sightings(w.frames, w.ids, w.z, w.tracked):
        g.add(f)
    if w.values is not None:
        return g, w.values
    for k, T in poses.items():
        values.insert(X(k), factors.pose3(T))
    first = np.unique(w.ids, return_index=True)[1]
    world_T_cam = np.array([poses[int(k)] for k in w.frames[first]]) @ ds.camera.imu_T_cam
    q = ds.camera.triangulate_camera(w.z[first])
    m = np.einsum("nij,nj->ni", world_T_cam[:, :3, :3], q) + world_T_cam[:, :3, 3]
    for lid, point in zip(w.ids[first], m):
        values.insert(L(int(lid)), np.asarray(point, dtype=float))
    return g, values


def _leverages(gfg: gtsam.GaussianFactorGraph, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals ``r`` (rows,) and leverages ``h`` (rows,) of a linearised window graph:
    ``h_i = a_i^T (A^T A)^-1 a_i`` from the sparse Jacobian (``sparseJacobian_``: 1-based
    ``(i, j, value)`` triplets in key order, the right-hand side ``b = -r`` in column ``ncols + 1``).

    Only the blocks of ``(A^T A)^-1`` that share a row are needed, and they come from the Schur
    complement on the landmarks (Triggs et al., *Bundle Adjustment: A Modern Synthesis*, 2000, 6.1):
    with ``A^T A = [[U, W], [W^T, V]]`` (poses, landmarks; ``V`` block-diagonal 3x3),
    ``S = U - W V^-1 W^T``, ``C_pp = S^-1``, ``C_pl = -C_pp W V^-1`` and the 3x3 blocks
    ``C_ll = V^-1 + V^-1 W^T C_pp W V^-1``. The cost is linear in the landmarks."""
    i, j, v = gfg.sparseJacobian_()
    i, j = i.astype(np.int64) - 1, j.astype(np.int64) - 1
    ncols = int(j.max())  # the b column is the last one
    is_b = j == ncols
    r = np.zeros(rows)
    r[i[is_b]] = -v[is_b]
    i, j, v = i[~is_b], j[~is_b], v[~is_b]
    # columns in GTSAM's key order: landmark keys (3 columns) -> landmark block, pose keys (6) -> pose column
    keys = sorted(gfg.keys())
    is_landmark = np.array([factors.key_kind(key)[0] == "l" for key in keys])
    dims = np.where(is_landmark, 3, 6)
    start = np.concatenate([[0], np.cumsum(dims)[:-1]])
    col_key = np.repeat(np.arange(len(keys)), dims)
    col_in_key = np.arange(ncols) - start[col_key]
    landmark_of_key = np.cumsum(is_landmark) - 1
    pose_col = np.full(ncols, -1)
    pose_col[~is_landmark[col_key]] = np.arange(int(np.sum(~is_landmark[col_key])))
    nl, npc = int(is_landmark.sum()), int(np.sum(~is_landmark) * 6)
    on_landmark = is_landmark[col_key[j]]
    # per row: its landmark part a_l (3,) and landmark (-1: none), its pose part in padded (cols, values)
    a_l = np.zeros((rows, 3))
    row_landmark = np.full(rows, -1)
    a_l[i[on_landmark], col_in_key[j[on_landmark]]] = v[on_landmark]
    row_landmark[i[on_landmark]] = landmark_of_key[col_key[j[on_landmark]]]
    ip, jp, vp = i[~on_landmark], pose_col[j[~on_landmark]], v[~on_landmark]
    order = np.argsort(ip, kind="stable")
    ip, jp, vp = ip[order], jp[order], vp[order]
    counts = np.bincount(ip, minlength=rows)
    slot = np.arange(ip.size) - np.repeat(np.cumsum(counts) - counts, counts)
    C = np.zeros((rows, int(counts.max())), dtype=np.int64)
    P = np.zeros((rows, int(counts.max())))
    C[ip, slot], P[ip, slot] = jp, vp
    # U (npc, npc), V (nl, 3, 3), W (npc, nl, 3)
    pairs = C[:, :, None] * npc + C[:, None, :]
    U = np.bincount(pairs.ravel(), weights=(P[:, :, None] * P[:, None, :]).ravel(),
                    minlength=npc * npc).reshape(npc, npc)
    seen = row_landmark >= 0
    V = np.zeros((nl, 3, 3))
    np.add.at(V, row_landmark[seen], a_l[seen, :, None] * a_l[seen, None, :])
    W = np.zeros((npc, nl, 3))
    rs = np.flatnonzero(seen)
    np.add.at(W, (C[rs].ravel(), np.repeat(row_landmark[rs], C.shape[1])),
              (P[rs, :, None] * a_l[rs, None, :]).reshape(-1, 3))
    V_inv = np.linalg.inv(V)
    WV = np.einsum("pla,lab->plb", W, V_inv)  # W V^-1
    C_pp = np.linalg.inv(U - WV.reshape(npc, -1) @ W.reshape(npc, -1).T)
    C_pl = -(C_pp @ WV.reshape(npc, -1)).reshape(npc, nl, 3)
    C_ll = V_inv - np.einsum("pla,plb->lab", WV, C_pl)
    h = np.einsum("rp,rq,rpq->r", P, P, C_pp[C[:, :, None], C[:, None, :]])
    lm = np.maximum(row_landmark, 0)
    cross = np.einsum("rp,rpa,ra->r", P, C_pl[C, lm[:, None]], a_l)
    h += seen * (2.0 * cross + np.einsum("ra,rab,rb->r", a_l, C_ll[lm], a_l))
    return r, h


def _studentised(w: _Window, noise: NoiseModel, cfg: CalibrationConfig):
    """Solve one window; its between residuals (n-1, 6) in our axis order with their leverages, the
    between residuals in per-second units, the whitened forward motion ``x`` (n-1,) of each step (the
    residual a unit depth scale error makes, module docstring), and the stereo residuals (3 n,) with leverages."""
    g, initial = _graph(w, noise, cfg.huber_k, cfg.right_sigma_ratio)
    sol = factors.solve_batch(g, initial, "lm", cfg.lm_iterations, 1e-6, 1e-9)
    w.values = sol
    rows = 6 + 6 * (w.stop - w.start - 1) + 3 * w.ids.size
    r, h = _leverages(g.linearize(sol), rows)
    nb = w.stop - w.start - 1
    rb = r[6: 6 + 6 * nb].reshape(nb, 6)[:, _GTSAM_TO_OURS]
    hb = h[6: 6 + 6 * nb].reshape(nb, 6)[:, _GTSAM_TO_OURS]
    tau = np.diff(w.dataset.timestamps[w.start: w.stop])
    # the residual per second, -r sqrt(tau q) / tau: GTSAM's error is Local(measured, X1^-1 X2), the
    # visual motion less the measured one, which a velocity bias b makes -tau b
    per_second = -rb * np.sqrt(np.asarray(noise.process_noise) / tau[:, None])
    x = noise.corrected(w.dataset.velocities[w.start: w.stop - 1])[:, 0] * np.sqrt(tau / noise.process_noise[0])
    return rb, hb, per_second, x, r[6 + 6 * nb:], h[6 + 6 * nb:], unweighted(r[6 + 6 * nb:], cfg.huber_k)


RIGHT_SIGMA_RATIOS = (1.0, 3.0, 10.0, 30.0)  # the candidates of `select_right_sigma_ratio`, a factor ~3 apart
STEP_LANDMARKS = 8  # landmarks both frames of a step must see for the step to count (as the extrinsic check's pairs)
MIN_STEPS = 30  # steps that count, below which the choice is not made (the ratio stays 1)


@dataclass
class RightSigmaChoice:
    """`select_right_sigma_ratio`'s choice and, per candidate, the mean squared step error (m^2)
    with its standard error against the best candidate's (paired over the same steps)."""

    ratio: float
    mean_square: dict[float, float]
    standard_error: dict[float, float]
    steps: int


def _counted_steps(w: _Window, noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """The steps ``k - 1 -> k`` of a window whose frames share ``STEP_LANDMARKS`` landmarks (n,), and
    the translation (m) the velocities integrate to over each (n, 3), in the frame of the step's start."""
    ids_of = {k: set(w.ids[w.frames == k].tolist()) for k in range(w.start, w.stop)}
    steps = np.array([k for k in range(w.start + 1, w.stop) if len(ids_of[k] & ids_of[k - 1]) >= STEP_LANDMARKS], dtype=np.int64)
    ds = w.dataset
    measured = [motion_increment(noise.corrected(ds.velocities[k - 1]), float(ds.timestamps[k] - ds.timestamps[k - 1]))[:3, 3]
                for k in steps]
    return steps, np.array(measured).reshape(-1, 3)


def _vision_steps(w: _Window, noise: NoiseModel, cfg: CalibrationConfig, ratio: float, steps: np.ndarray) -> np.ndarray:
    """The window solved from its stereo factors alone (``ratio`` for uR of tracked sightings); the
    translation (m) of each of ``steps``' visual motion (n, 3), in the frame of the step's start."""
    g, initial = _graph(dataclasses.replace(w, values=None), noise, cfg.huber_k, ratio, motion=False)
    sol = factors.solve_batch(g, initial, "lm", cfg.lm_iterations, 1e-6, 1e-9)
    return np.array([sol.atPose3(X(k - 1)).inverse().compose(sol.atPose3(X(k))).translation() for k in steps]).reshape(-1, 3)


def select_right_sigma_ratio(datasets: list[Dataset], noise: NoiseModel = NoiseModel(),
                             config: CalibrationConfig = CalibrationConfig(),
                             candidates=RIGHT_SIGMA_RATIOS) -> RightSigmaChoice:
    """The ``right_sigma_ratio`` whose vision-only motion agrees best with the velocities.

    Each window is solved from its stereo factors alone (its first pose held) with each candidate
    ratio, and each step's visual translation is compared with the one the velocities integrate to.
    Over one step the velocities' own error is far below the vision's (their white noise, from their
    second differences, is ~1e-6 m^2/s on the upstream drives against ~1e-2 for the disagreement), and
    it is the same for every candidate, so the candidate with the smallest mean squared difference is
    the stereo model under which vision measures motion best: a right image whose tracks drift from
    the stereo match of the first sighting (the upstream KLT tracker follows each point separately in
    each image) is worth less in later sightings; one matched to the left in every frame is not. Of the
    candidates within one standard error (of the paired differences over the same steps) of the best,
    the smallest is chosen (the one-standard-error rule; Hastie, Tibshirani & Friedman, *The Elements
    of Statistical Learning*, 2009, 7.10). Windows that fail to solve for a candidate are left out of
    every candidate; with fewer than ``MIN_STEPS`` steps (a drive with a few features a frame) nothing
    is chosen and the ratio stays 1."""
    return _select_right_sigma_ratio([w for ds in datasets for w in _windows(ds, noise, config.window)], noise, config,
                                     candidates)


def step_squared_errors(windows: list[_Window], noise: NoiseModel, config: CalibrationConfig,
                        ratios=RIGHT_SIGMA_RATIOS) -> np.ndarray:
    """Per right-sigma ratio, the squared difference (m^2) of each counted step's vision-only translation
    from the velocities' (len(ratios), n), over the same steps for every ratio: windows that fail to
    solve for one ratio are left out of all (their warm starts are left alone)."""
    per_window = []
    for w in windows:
        steps, measured = _counted_steps(w, noise)
        if not steps.size:
            continue
        try:
            per_window.append([_vision_steps(w, noise, config, ratio, steps) - measured for ratio in ratios])
        except (RuntimeError, np.linalg.LinAlgError):
            continue
    return np.array([np.concatenate([np.sum(w[i] ** 2, axis=1) for w in per_window] or [np.zeros(0)])
                     for i in range(len(ratios))])


def _select_right_sigma_ratio(windows: list[_Window], noise: NoiseModel, config: CalibrationConfig,
                              candidates=RIGHT_SIGMA_RATIOS) -> RightSigmaChoice:
    """`select_right_sigma_ratio` over windows already cut (their warm starts are left alone)."""
    squares = step_squared_errors(windows, noise, config, candidates)
    if squares.shape[1] < MIN_STEPS:
        return RightSigmaChoice(1.0, {}, {}, int(squares.shape[1]))
    mean = squares.mean(axis=1)
    best = int(np.argmin(mean))
    se = np.std(squares - squares[best], axis=1, ddof=1) / np.sqrt(squares.shape[1])  # (MIN_STEPS of them at least)
    chosen = next(i for i in range(len(candidates)) if mean[i] - mean[best] <= se[i])
    return RightSigmaChoice(float(candidates[chosen]), dict(zip(map(float, candidates), mean.tolist())),
                            dict(zip(map(float, candidates), se.tolist())), int(squares.shape[1]))


DRIFT_MAX_AGE = 30  # sightings after a track's first over which the drift is fitted
DRIFT_MIN_ROWS = 100  # sightings an age needs to enter the fit (the fit ends at the first age with fewer)
DRIFT_MIN_AGES = 5  # ages the line needs
DRIFT_GROUPS = 10  # groups of tracks the jackknife leaves out in turn
DRIFT_FALSE_ALARM = 0.001  # one-sided probability that a tracker without drift is found drifting


@dataclass(frozen=True)
class TrackDrift:
    """How fast a drive's tracks wander (`track_drift`)."""

    rate: float  # q, px^2 per sighting, of each image's coordinate
    standard_error: float  # the jackknife's, over DRIFT_GROUPS groups of tracks
    ages: int  # the fit used ages 1 .. ages
    rows: int  # sightings in the fit

    @property
    def detected(self) -> bool:
        """The rate above 0 by the one-sided ``DRIFT_FALSE_ALARM`` quantile of Student's t with
        ``DRIFT_GROUPS - 1`` degrees of freedom (the jackknife's) of its standard error."""
        return self.rate > scipy.stats.t.ppf(1 - DRIFT_FALSE_ALARM, DRIFT_GROUPS - 1) * self.standard_error

    def cut_after(self, pixel_sigma: float) -> int | None:
        """The sightings after which a track's accumulated drift ``q a`` passes the pixel variance, at
        least 2 (``ISAM2Config.max_track_sightings``); None without drift."""
        return max(2, round(pixel_sigma**2 / self.rate)) if self.detected else None


def _drift_line(age: np.ndarray, dv: np.ndarray) -> tuple[float, int, int]:
    """The rate ``q`` of ``var(d_a - d_0) = c + 2 q a`` (`track_drift`), the last age used and its rows;
    NaN with fewer than ``DRIFT_MIN_AGES`` ages."""
    ages, variances, counts = [], [], []
    for a in range(1, DRIFT_MAX_AGE + 1):
        x = dv[age == a]
        if x.size < DRIFT_MIN_ROWS:
            break
        ages.append(a), variances.append((MAD_TO_SIGMA * np.median(np.abs(x - np.median(x)))) ** 2), counts.append(x.size)
    if len(ages) < DRIFT_MIN_AGES:
        return math.nan, len(ages), int(sum(counts))
    a, v, n = (np.asarray(x, dtype=float) for x in (ages, variances, counts))
    design = np.stack([np.ones_like(a), a], axis=1)
    line = v
    for _ in range(2):  # weights n / V^2 from the line, not the noisy V themselves
        sw = np.sqrt(n) / np.maximum(line, 1e-12)
        coef = np.linalg.lstsq(design * sw[:, None], v * sw, rcond=None)[0]
        line = design @ coef
    return float(coef[1] / 2), int(a[-1]), int(n.sum())


def track_drift(datasets: list[Dataset], noise: NoiseModel = NoiseModel()) -> TrackDrift:
    """The rate ``q`` at which each image's track of a landmark wanders, from the rectified stereo's
    epipolar constraint (no pose needed, so nothing here reads ground truth).

    In a rectified pair a point has ``vL = vR``, so ``d = vL - vR`` is the two tracks' vertical error
    difference. A tracker that follows each point separately in each image (KLT) adds a random
    increment per frame to each track, so at a track's ``a``-th usable sighting after its first
    (valid for the gates of ``noise``, one per frame) ``var(d_a - d_0) = c + 2 q a``, with ``c`` the
    white part; a tracker that matches the right image to the left in every frame gives a slope 0.
    The variance at each age is the MAD-scaled one (a lost track's jump does not inflate it); the line
    is fitted by weighted least squares with weights ``n_a / V_a^2`` at the line's ``V_a`` (a variance
    estimated from ``n`` values varies as ``V^2 / n``), over ages 1 .. with at least ``DRIFT_MIN_ROWS``
    sightings each. The ages share their tracks, so the rate's standard error is the jackknife's
    (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993, 11.2) over ``DRIFT_GROUPS`` groups
    of tracks left out in turn. The vertical drift stands in for the horizontal one (a corner's
    tracking error is isotropic to first order).
    """
    dv, age, group, tracks = [], [], [], 0
    for ds in datasets:
        obs = ds.observations
        frames, ids = obs.frames_of_rows(), obs.landmark_ids
        usable = ds.camera.valid(obs.pixels, noise.min_disparity, noise.max_depth) if obs.count else np.zeros(0, bool)
        for k in range(ds.num_frames):
            a, b = obs.frame_ptr[k], obs.frame_ptr[k + 1]
            usable[a:b] &= ~repeated_rows(ids[a:b], usable[a:b])
        rows = np.flatnonzero(usable)
        order = rows[np.lexsort((frames[rows], ids[rows]))]
        sorted_ids = ids[order]
        start = np.r_[True, sorted_ids[1:] != sorted_ids[:-1]] if order.size else np.zeros(0, bool)
        index = np.arange(order.size)
        first = np.maximum.accumulate(np.where(start, index, 0)) if order.size else index
        d = obs.pixels[order, 1] - obs.pixels[order, 3]
        dv.append(d - d[first])
        age.append(index - first)
        group.append((tracks + np.cumsum(start) - 1) % DRIFT_GROUPS)
        tracks += int(start.sum())
    dv, age, group = (np.concatenate(x) if x else np.zeros(0) for x in (dv, age, group))
    rate, ages, rows = _drift_line(age, dv)
    if not math.isfinite(rate):  # too few ages to fit a line
        return TrackDrift(0.0, math.inf, ages, rows)
    leave_out = np.array([_drift_line(age[group != g], dv[group != g])[0] for g in range(DRIFT_GROUPS)])
    if not np.all(np.isfinite(leave_out)):
        return TrackDrift(rate, math.inf, ages, rows)
    G = DRIFT_GROUPS
    se = math.sqrt((G - 1) / G * float(np.sum((leave_out - leave_out.mean()) ** 2)))
    return TrackDrift(rate, se, ages, rows)


def without_depth_scale(t: np.ndarray, x: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, int]:
    """The studentised forward residuals ``t`` less each window's depth scale (module docstring): per
    window with 3 or more steps, ``(t - s x) sqrt(n / (n - 1))`` with ``s`` the median of ``t / x``
    weighted by ``|x|`` (the L1 fit of ``t = s x``); and the number of scales fitted."""
    out, fitted = t.astype(float).copy(), 0
    for k in np.unique(window):
        sel = np.flatnonzero((window == k) & (x != 0))
        n = sel.size
        if n < 3:
            continue
        ratio = t[sel] / x[sel]
        order = np.argsort(ratio)
        weight = np.cumsum(np.abs(x[sel])[order])
        s = ratio[order][np.searchsorted(weight, 0.5 * weight[-1])]
        out[sel] = (t[sel] - s * x[sel]) * np.sqrt(n / (n - 1))
        fitted += 1
    return out, fitted


def unweighted(r: np.ndarray, k: float) -> np.ndarray:
    """The stereo residuals (3 n,) without Huber's weight. GTSAM whitens a robust factor's rows by
    ``sqrt(w)`` with ``w = min(1, k / |e|)`` of its whitened 3-vector ``e``, so the weighted norm is
    ``sqrt(k |e|)`` beyond ``k`` and ``e = r |r| / k`` there (below ``k``, ``e = r``)."""
    e = r.reshape(-1, 3)
    norm = np.linalg.norm(e, axis=1, keepdims=True)
    return (e * np.maximum(1.0, norm / k)).ravel()


TAPER = (2.5, 3.5)  # robust_scale weighs |t| by 1 up to the first, 0 from the second (in MAD-scales)


def _taper(x: np.ndarray) -> np.ndarray:
    """The weight of ``x = |t| / MAD-scale``: 1 up to ``TAPER[0]``, a raised cosine down to 0 at ``TAPER[1]``."""
    a, b = TAPER
    return np.where(x <= a, 1.0, np.where(x >= b, 0.0, 0.5 * (1.0 + np.cos(np.pi * (np.clip(x, a, b) - a) / (b - a)))))


# E[w t^2] / E[w] for a standard normal t (whose MAD-scale is 1), by the trapezoidal rule on [0, TAPER[1]]
_x = np.linspace(0.0, TAPER[1], 200001)
_TAPER_CONSISTENCY = float(np.trapezoid(_taper(_x) * _x**2 * np.exp(-0.5 * _x**2), _x) / np.trapezoid(_taper(_x) * np.exp(-0.5 * _x**2), _x))


def robust_scale(t: np.ndarray) -> float:
    """The standard deviation of the Gaussian core of ``t``: the weighted root mean square of the values,
    with weight 1 within ``TAPER[0]`` MAD-scales (``1.4826 median |t|``) falling smoothly to 0 at
    ``TAPER[1]``, corrected for what the weights take off a normal's variance. Outliers beyond it do not
    count; on Gaussian data it is nearly as efficient as the plain RMS.

    The taper is smooth so that the scale is a continuous function of the data: with a hard cut (at 3
    MAD-scales) every value crossing it would move the scale by a step, and `calibrate`'s
    fixed-point iteration cycled on drives with lagging tracks (the forward process noise alternating by
    +-5% for all 30 iterations). With the taper and `calibrate`'s damping it converges in 7-11."""
    if not t.size:
        return float("nan")
    mad = MAD_TO_SIGMA * np.median(np.abs(t))
    if mad == 0:
        return 0.0  # (more than half the values are exactly 0)
    w = _taper(np.abs(t) / mad)
    return float(np.sqrt(np.sum(w * t**2) / np.sum(w) / _TAPER_CONSISTENCY))


@dataclass
class _Residuals:
    """One iteration's studentised statistics, pooled over the windows."""

    between: np.ndarray  # (n, 6) whitened between residuals, our axis order
    between_leverage: np.ndarray  # (n, 6)
    per_second: np.ndarray  # (n, 6) the same residuals in velocity units (bias estimate)
    forward_motion: np.ndarray  # (n,) whitened forward motion of each step (the depth scale's regressor)
    window: np.ndarray  # (n,) the window of each step
    pixel: np.ndarray  # (m,) whitened stereo residual components
    pixel_leverage: np.ndarray  # (m,)
    pixel_unweighted: np.ndarray  # (m,) the same without the Huber weight (the kernel choice)

    def redundancy(self) -> dict[str, float]:
        out = {c: float(np.sum(1 - self.between_leverage[:, a])) for a, c in enumerate(COMPONENTS[:6])}
        out["pixel"] = float(np.sum(1 - self.pixel_leverage))
        return out


def _solve_windows(windows: list[_Window], noise: NoiseModel, config: CalibrationConfig, progress) -> tuple[_Residuals | None, int]:
    """Every window solved with ``noise``; the pooled residuals and the number of windows that failed."""
    parts, failed = [], 0
    for index, w in enumerate(windows):
        try:
            rb, hb, per_second, x, *stereo = _studentised(w, noise, config)
            parts.append((rb, hb, per_second, x, np.full(len(x), index), *stereo))
        except (RuntimeError, np.linalg.LinAlgError):  # an indeterminate window: left out this iteration
            failed += 1
            w.values = None
        if progress is not None:
            progress(len(windows))
    if not parts:
        return None, failed
    return _Residuals(*(np.concatenate(arrays) for arrays in zip(*parts))), failed


def calibrate(datasets: list[Dataset], noise: NoiseModel = NoiseModel(), config: CalibrationConfig = CalibrationConfig(),
              progress=None) -> Calibration:
    """Fit ``process_noise``, ``pixel_sigma`` and ``velocity_bias`` of ``noise`` to the datasets, pooled
    (module docstring), after choosing the smoother's ``right_sigma_ratio`` (`select_right_sigma_ratio`,
    with ``fit_right_sigma_ratio``), with which the windows are then built. ``progress``: None, or a
    callable told ``progress(windows_per_iteration)`` after each window solve."""
    windows = [w for ds in datasets for w in _windows(ds, noise, config.window)]
    right_sigma = _select_right_sigma_ratio(windows, noise, config) if config.fit_right_sigma_ratio else None
    if right_sigma is not None:
        config = dataclasses.replace(config, right_sigma_ratio=right_sigma.ratio)
    q = np.asarray(noise.process_noise, dtype=float).copy()
    pixel = float(noise.pixel_sigma)
    bias = np.asarray(noise.velocity_bias, dtype=float).copy()
    step_s = float(np.median(np.concatenate([np.diff(ds.timestamps) for ds in datasets])))
    history, converged, failed = [], False, 0
    redundancy, identifiable = {}, {c: False for c in COMPONENTS}
    tail = np.zeros(0)
    depth_scales = 0
    iteration = 0
    gain, last_step = np.ones(13), np.zeros(13)  # per log-scale (7) and bias (6) step: the share applied
    for iteration in range(1, config.max_iterations + 1):
        current = dataclasses.replace(noise, process_noise=tuple(q), pixel_sigma=pixel, velocity_bias=tuple(bias))
        res, failed = _solve_windows(windows, current, config, progress)
        if res is None:
            break
        redundancy = res.redundancy()
        if iteration == 1:  # judged once, at the starting values: a redundancy depends on the weights
            identifiable = {c: redundancy[c] >= config.min_redundancy for c in COMPONENTS}
        scale, step_bias = np.ones(7), np.zeros(6)
        for a in range(6):
            use = res.between_leverage[:, a] < config.max_leverage
            if identifiable[COMPONENTS[a]] and np.any(use):
                t = res.between[use, a] / np.sqrt(1 - res.between_leverage[use, a])
                if a == 0 and config.forward_depth_scale:
                    t, depth_scales = without_depth_scale(t, res.forward_motion[use], res.window[use])
                    redundancy["q_px"] -= depth_scales
                scale[a] = robust_scale(t)
                if config.fit_velocity_bias and config.velocity_bias_axes[a]:
                    step_bias[a] = float(np.median(res.per_second[use, a]))
        use = res.pixel_leverage < config.max_leverage
        t_pixel = res.pixel[use] / np.sqrt(1 - res.pixel_leverage[use])
        if identifiable["pixel"] and t_pixel.size:
            scale[6] = robust_scale(t_pixel)
        # the kernel choice sees what passes the smoother's reprojection floor: beyond it the gate rejects
        pixel_error = np.abs(res.pixel_unweighted.reshape(-1, 3)) * pixel * factors.STEREO_SIGMA_RATIOS
        whole = (res.pixel_leverage.reshape(-1, 3) < config.max_leverage).all(axis=1)
        inside = np.repeat(whole & (pixel_error.max(axis=1) <= config.gate_px), 3)
        tail = res.pixel_unweighted[inside] / np.sqrt(1 - res.pixel_leverage[inside]) / scale[6]  # (3 n,), whole observations
        step = np.concatenate([np.log(scale), step_bias])
        turned = step * last_step < 0  # a step against the last one: the map overshoots here
        gain = np.where(turned, 0.5 * gain, np.minimum(1.0, 2.0 * gain))
        last_step = step
        applied = gain * step
        q, pixel, bias = q * np.exp(2 * applied[:6]), pixel * np.exp(applied[6]), bias + applied[7:]
        for a, c in enumerate(COMPONENTS[:6]):  # what the data cannot tell keeps its starting value
            if not identifiable[c]:
                q[a], bias[a] = noise.process_noise[a], noise.velocity_bias[a]
        if not identifiable["pixel"]:
            pixel = float(noise.pixel_sigma)
        history.append({"process_noise": q.tolist(), "pixel_sigma": pixel, "velocity_bias": bias.tolist()})
        # converged: every step is below `tolerance` (relative, for a standard deviation) or below
        # `se_tolerance` of the value's standard error; with redundancy r that is sqrt(1 / (2 r))
        # relative for a standard deviation and sqrt(q / (tau r)) for a bias (the mean of r steps)
        r = np.maximum([redundancy[c] for c in COMPONENTS], 1.0)
        sigma_steps = np.abs(scale - 1.0)
        sigma_done = (sigma_steps < config.tolerance) | (sigma_steps < config.se_tolerance * np.sqrt(1 / (2 * r)))
        bias_done = np.abs(step_bias) < config.se_tolerance * np.sqrt(q / (step_s * r[:6]))
        if np.all(sigma_done) and np.all(bias_done):
            converged = True
            break
    fitted = dataclasses.replace(noise, process_noise=tuple(float(v) for v in q), pixel_sigma=pixel,
                                 velocity_bias=tuple(float(v) for v in bias))
    n = tail.size
    variance = {}
    if n * GAUSSIAN_TAIL >= MIN_EXPECTED_TAIL:
        r = np.linalg.norm(tail.reshape(-1, 3), axis=1)
        variance = {name: asymptotic_variance(*kernel_weights(name, r, config.huber_k), r) for name in ROBUST_KERNELS}
    drift = track_drift(datasets, fitted) if config.fit_track_cut else None
    return Calibration(fitted, converged, iteration, redundancy, identifiable, history, len(windows), failed,
                       int(sum(w.ids.size for w in windows)), float(np.mean(np.abs(tail) > TAIL)) if n else 0.0, n,
                       variance, right_sigma, depth_scales, drift)


def kernel_weights(kernel: str, r: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """``w(r)`` and ``r w'(r)`` of a kernel of `vislam.smoothers.config.ROBUST_KERNELS` with threshold ``k``:
    Huber ``w = min(1, k / r)``; Geman-McClure ``w = (k^2 / (k^2 + r^2))^2``, ``r w' = -4 r^2 k^4 / (k^2 + r^2)^3``."""
    if kernel == "huber":
        return np.minimum(1.0, k / r), np.where(r > k, -k / r, 0.0)
    if kernel == "geman-mcclure":
        return (k**2 / (k**2 + r**2)) ** 2, -4.0 * r**2 * k**4 / (k**2 + r**2) ** 3
    raise ValueError(f"no weights for kernel {kernel!r}")


def asymptotic_variance(w: np.ndarray, r_dw: np.ndarray, r: np.ndarray) -> float:
    """``V = (E[w^2 r^2] / 3) / (E[w] + E[r w'] / 3)^2`` of a radial M-estimator in 3-D (module docstring):
    1 for least squares on Gaussian residuals."""
    return float(np.mean(w**2 * r**2) / 3.0 / (np.mean(w) + np.mean(r_dw) / 3.0) ** 2)
