"""The GTSAM backend: conventions at the GTSAM boundary, exactness, recovery, robustness."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import Frame, NoiseModel, frames, motion_increment
from vislam.filters.prediction import DeadReckoning, motion
from vislam.smoothers import factors
from vislam.smoothers.batch import BatchSmoother
from vislam.smoothers.config import ISAM2Config
from vislam.smoothers.isam2 import ISAM2Smoother

RNG = np.random.default_rng(7)


def _run(smoother, dataset):
    for frame in frames(dataset):
        smoother.process(frame)
    return smoother


def _ate(poses, truth):
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def tiny_drive():
    """40 frames of the small drive: a graph small enough for repeated batch solves."""
    return synthetic.generate(synthetic.preset("small", frames=40), name="tiny")


# --- conventions -------------------------------------------------------------------------------

def test_tangent_order_round_trips_and_matches_pose3_retract():
    for _ in range(20):
        xi = RNG.normal(scale=[1, 1, 1, 0.5, 0.5, 0.5])
        g = se3.to_gtsam_tangent(xi)
        np.testing.assert_array_equal(se3.from_gtsam_tangent(g), xi)
        np.testing.assert_array_equal(g[:3], xi[3:])  # GTSAM: rotation first
        T = se3.exp(RNG.normal(size=6))
        # GTSAM's Pose3 retract / Expmap is the right perturbation of the EKF: T exp(xi^).
        np.testing.assert_allclose(factors.pose3(T).retract(g).matrix(), T @ se3.exp(xi), atol=1e-10)
        np.testing.assert_allclose(gtsam.Pose3.Expmap(g).matrix(), se3.exp(xi), atol=1e-10)
        np.testing.assert_allclose(se3.from_gtsam_tangent(gtsam.Pose3.Logmap(factors.pose3(se3.exp(xi)))), xi, atol=1e-9)
    A = RNG.normal(size=(6, 6))
    P = A @ A.T
    Pg = se3.covariance_to_gtsam(P)
    np.testing.assert_array_equal(se3.covariance_from_gtsam(Pg), P)
    np.testing.assert_array_equal(Pg[:3, :3], P[3:, 3:])


def test_between_covariance_is_the_ekf_process_noise():
    """The marginal of X(k) on a prior + between chain equals the EKF's A P A^T + W, converted back."""
    noise = NoiseModel(process_noise=(4e-3, 1e-3, 2e-3, 1e-5, 3e-6, 2e-5), prior_sigma=(0.1, 0.2, 0.05, 0.01, 0.02, 0.03))
    T0 = se3.exp(RNG.normal(size=6))
    us = [np.array([8.0, 0.1, -0.2, 0.02, -0.01, 0.3]), np.array([6.0, 0.0, 0.1, -0.03, 0.02, -0.2])]
    taus = [0.1, 0.25]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(factors.prior_factor(T0, noise))
    values.insert(factors.X(0), factors.pose3(T0))
    mu, P = T0, noise.prior_covariance
    for k, (u, tau) in enumerate(zip(us, taus), start=1):
        graph.add(factors.between_factor(k, u, tau, noise))
        mu, A = motion(mu, u, tau)
        P = A @ P @ A.T + noise.W(tau)
        values.insert(factors.X(k), factors.pose3(mu))
    marginals = gtsam.Marginals(graph, values)
    P_gtsam = se3.covariance_from_gtsam(marginals.marginalCovariance(factors.X(2)))
    np.testing.assert_allclose(P_gtsam, P, rtol=1e-9, atol=1e-14)
    # And the per-step measurement is the EKF's motion increment, and its noise model W in GTSAM order.
    factor = factors.between_factor(1, us[0], taus[0], noise)
    np.testing.assert_allclose(factor.measured().matrix(), motion_increment(us[0], taus[0]), atol=1e-12)
    sigmas = factor.noiseModel().sigmas()
    np.testing.assert_allclose(sigmas, np.sqrt(np.diag(se3.covariance_to_gtsam(noise.W(taus[0])))), rtol=1e-12)


def test_stereo_factor_uses_the_ekf_measurement_model(tiny_drive):
    """Zero residual at the truth (extrinsic, calibration, pixel order) and sigmas (s, s, s/sqrt 2)."""
    d = tiny_drive
    factory = factors.StereoFactory(d.camera, 2.0, robust_k=None)
    np.testing.assert_allclose(factory.model.sigmas(), [2.0, 2.0, 2.0 / np.sqrt(2.0)])
    values = gtsam.Values()
    values.insert(factors.X(5), factors.pose3(d.gt_world_T_imu[5]))
    ids, _ = d.observations.frame(5)
    for lid in ids[:10]:
        m = d.gt_landmarks[lid]
        z = d.camera.project(d.gt_world_T_imu[5], m)
        values.insert(factors.L(lid), m)
        np.testing.assert_allclose(factory(5, lid, z).unwhitenedError(values), 0.0, atol=1e-5)
        z_off = z + np.array([1.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(factory(5, lid, z_off).unwhitenedError(values), [-1.0, 0.0, 0.0], atol=1e-5)
    robust = factors.StereoFactory(d.camera, 1.0, robust_k=2.8).model
    assert isinstance(robust, gtsam.noiseModel.Robust)
    assert not isinstance(factory.model, gtsam.noiseModel.Robust)


@pytest.mark.parametrize("kernel", ["huber", "geman-mcclure"])
def test_the_robust_kernel_weighs_a_stereo_factor_by_its_whitened_residual(tiny_drive, kernel):
    """The factor's error for a pixel offset of ``r`` sigmas along uL, against the kernel's loss in
    closed form (Huber: r^2/2 up to k, then k r - k^2/2; Geman-McClure: k^2 r^2 / (2 (k^2 + r^2)),
    which tends to k^2/2: a gross outlier's pull vanishes)."""
    d, k = tiny_drive, 2.8
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(pixel_sigma=1.0),
                       ISAM2Config(robust_kernel=kernel, robust_k=k))
    values = gtsam.Values()
    values.insert(factors.X(5), factors.pose3(d.gt_world_T_imu[5]))
    lid = int(d.observations.frame(5)[0][0])
    values.insert(factors.L(lid), d.gt_landmarks[lid])
    z = d.camera.project(d.gt_world_T_imu[5], d.gt_landmarks[lid])
    for r in (1.0, 2.0, 5.0, 50.0):
        error = sm.stereo(5, lid, z + np.array([r, 0.0, 0.0, 0.0])).error(values)
        if kernel == "huber":
            expected = 0.5 * r**2 if r <= k else k * r - 0.5 * k**2
        else:
            expected = k**2 * r**2 / (2 * (k**2 + r**2))
        assert error == pytest.approx(expected, rel=1e-4), r
    with pytest.raises(ValueError, match="robust_kernel"):
        ISAM2Config(robust_kernel="cauchy")


# --- exactness ---------------------------------------------------------------------------------

def test_noise_free_drive_gives_the_truth(noise_free_drive):
    d = noise_free_drive
    noise = NoiseModel(pixel_sigma=1e-3, process_noise=(1e-8,) * 6, prior_sigma=(1e-6,) * 6)
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, noise, ISAM2Config()), d).result()
    for poses in (est.world_T_imu, est.smoothed_world_T_imu):
        assert np.max(np.linalg.norm(poses[:, :3, 3] - d.gt_world_T_imu[:, :3, 3], axis=1)) < 1e-4
        assert np.max(se3.rotation_angle(np.swapaxes(poses[:, :3, :3], 1, 2) @ d.gt_world_T_imu[:, :3, :3])) < 1e-6
    assert est.landmark_ids.size == np.unique(d.observations.landmark_ids).size
    np.testing.assert_allclose(est.landmarks, d.gt_landmarks[est.landmark_ids], atol=1e-3)
    assert est.stats["recoveries"] == 0 and est.stats["gated_reprojection"] == 0


def _converged_config(**changes):
    # Relinearise everything on every update, and iterate at the end: iSAM2 then reaches the batch optimum.
    return ISAM2Config(**{"relinearize_threshold": 0.0, "relinearize_skip": 1, "final_updates": 10, **changes})


def test_the_landmark_priors_move_the_optimum_by_a_hundredth_of_its_uncertainty(tiny_drive):
    """Each prior adds 1e-4 of one sighting's information (`ISAM2Config.landmark_prior_scale` = 100),
    a few of that sighting's sigmas from the optimum. It pulls a landmark
    seen n times by about 1e-4 x (a few) x sqrt(n) of its posterior sigma: below 1e-2 for n up to
    hundreds, and the poses by less still. Measured: 3.0e-4 sigma at most, poses 4.1e-6 m."""
    d = tiny_drive
    plain = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), _converged_config(landmark_prior_scale=None)), d)
    ids = np.array(sorted(plain._landmarks))
    plain = plain.result(marginal_ids=ids)
    with_priors = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), _converged_config()), d).result()
    np.testing.assert_array_equal(plain.landmark_ids, with_priors.landmark_ids)
    moved = with_priors.landmarks - plain.landmarks
    d2 = np.einsum("ni,ni->n", moved, np.linalg.solve(plain.landmark_cov, moved[..., None])[..., 0])
    assert 0 < np.sqrt(d2.max()) < 1e-2
    assert np.abs(with_priors.smoothed_world_T_imu - plain.smoothed_world_T_imu).max() < 1e-4


def test_isam2_equals_the_batch_solve_on_the_same_graph(tiny_drive):
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), _converged_config()), d)
    est = sm.result()
    batch = factors.solve_batch(sm.graph(), sm.values(), "lm")
    poses = np.array([batch.atPose3(factors.X(k)).matrix() for k in range(d.num_frames)])
    np.testing.assert_allclose(est.smoothed_world_T_imu, poses, atol=1e-6)
    points = np.array([batch.atPoint3(factors.L(i)) for i in est.landmark_ids])
    np.testing.assert_allclose(est.landmarks, points, atol=1e-6)
    # Dogleg reaches the same optimum.
    dogleg = factors.solve_batch(sm.graph(), sm.values(), "dogleg")
    np.testing.assert_allclose(np.array([dogleg.atPose3(factors.X(k)).matrix() for k in range(d.num_frames)]), poses, atol=1e-6)


def test_batch_smoother_matches_isam2(tiny_drive):
    """The batch reference, fed the same frames, builds the same graph and finds the same optimum."""
    d = tiny_drive
    cfg = _converged_config()
    isam = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), cfg), d).result()
    batch = _run(BatchSmoother(d.camera, d.initial_world_T_imu, NoiseModel(), cfg), d).result(marginal_ids=[0])
    assert batch.stats["factors_added"] == isam.stats["factors_added"]
    np.testing.assert_array_equal(batch.landmark_ids, isam.landmark_ids)
    np.testing.assert_allclose(batch.smoothed_world_T_imu, isam.smoothed_world_T_imu, atol=1e-6)
    assert batch.stats["final_error"] < batch.stats["initial_error"]
    assert np.all(np.isfinite(batch.landmark_cov[0])) and np.all(np.isnan(batch.landmark_cov[1:]))


def test_marginal_covariance_equals_gtsam_marginals(tiny_drive):
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d)
    asked = [0, 3, 17]
    est = sm.result(marginal_ids=asked)
    marginals = gtsam.Marginals(sm.graph(), sm.isam.getLinearizationPoint())
    for lid in asked:
        j = int(np.flatnonzero(est.landmark_ids == lid)[0])
        np.testing.assert_allclose(est.landmark_cov[j], marginals.marginalCovariance(factors.L(lid)), rtol=1e-6, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(est.landmark_cov[j]) > 0)
    others = ~np.isin(est.landmark_ids, asked)
    assert np.all(np.isnan(est.landmark_cov[others]))


# --- never abort -------------------------------------------------------------------------------

def test_landmark_seen_behind_the_camera_is_gated_and_counted():
    """An observation of a landmark that the estimate puts behind the camera adds no factor."""
    camera = synthetic.kitti_camera()
    T0 = np.eye(4)
    m_cam = np.array([[0.5, 0.2, 5.0], [-1.0, 0.1, 20.0]])  # 5 m and 20 m ahead of the left camera
    z0 = camera.project_camera(m_cam)
    u = np.array([80.0, 0, 0, 0, 0, 0])  # 8 m forward in 0.1 s: the first landmark is then behind
    sm = ISAM2Smoother(camera, T0, NoiseModel(), ISAM2Config())
    sm.process(Frame(0, 0.0, 0.0, np.zeros(6), np.array([0, 1]), z0))
    z1 = camera.project(T0 @ se3.exp(0.1 * u), se3.transform_points(T0 @ camera.imu_T_cam, m_cam))
    z1[0] = z0[0]  # a crafted sighting of landmark 0: plausible pixels, but it is behind the camera now
    sm.process(Frame(1, 0.1, 0.1, u, np.array([0, 1]), z1))
    for k in range(2, 4):
        sm.process(Frame(k, 0.1 * k, 0.1, u, np.zeros(0, dtype=np.int64), np.zeros((0, 4))))
    est = sm.result()
    assert est.world_T_imu.shape == (4, 4, 4)
    assert est.stats["behind_camera"] == 1
    assert est.stats["factors_added"] == 3  # two first sightings, landmark 1 again
    np.testing.assert_allclose(est.smoothed_world_T_imu[1][:3, 3], [8.0, 0, 0], atol=1e-6)


class _BehindAtInitialisation(ISAM2Smoother):
    """Puts the first new landmark of every frame behind the camera (mirrors its triangulation)."""

    def _initial_landmarks(self, world_T_imu, z):
        m, cov = super()._initial_landmarks(world_T_imu, z)
        q = self.camera.world_to_camera(world_T_imu, m)
        q[0] *= -1.0
        return se3.transform_points(world_T_imu @ self.camera.imu_T_cam, q), cov


def test_landmark_behind_the_camera_after_initialisation_is_recovered(tiny_drive):
    """Without landmark priors, GTSAM raises (indeterminate system: the factor has a zero Jacobian
    behind the camera); the run goes on with the landmark dropped and a fresh ISAM2 built from the
    accumulated graph."""
    d = tiny_drive
    config = ISAM2Config(landmark_prior_scale=None)
    sm = _run(_BehindAtInitialisation(d.camera, d.initial_world_T_imu, NoiseModel(), config), d)
    est = sm.result()
    frames_with_new = int(np.count_nonzero(np.asarray(est.per_frame["new_landmarks"]) > 0))
    assert est.world_T_imu.shape[0] == d.num_frames
    assert est.stats["recoveries"] == frames_with_new > 0
    assert est.stats["dropped_landmarks"] == frames_with_new
    assert est.stats["landmarks"] == est.stats["landmarks_added"] - frames_with_new
    assert est.stats["ignored_dropped_landmark"] > 0  # later sightings of the dropped landmarks
    # The rest of the map still constrains the trajectory.
    clean = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), config), d).result()
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    assert _ate(est.smoothed_world_T_imu, d.gt_world_T_imu) < _ate(dead.world_T_imu, d.gt_world_T_imu)
    assert np.all(np.isfinite(est.landmarks)) and np.all(np.isfinite(clean.landmarks))


def test_a_landmark_prior_keeps_a_landmark_behind_the_camera_determinate(tiny_drive):
    """With its prior (the default) the same landmarks raise nothing: no recovery, no rebuild. Their
    later sightings are gated as behind the camera, and the trajectory is that of the run without
    them, to the prior's effect (< 1e-4 m on this drive, above)."""
    d = tiny_drive
    est = _run(_BehindAtInitialisation(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d).result()
    assert est.stats["recoveries"] == est.stats["rebuilds"] == est.stats["dropped_landmarks"] == 0
    assert est.stats["behind_camera"] > 0
    dropped = _run(_BehindAtInitialisation(d.camera, d.initial_world_T_imu, NoiseModel(),
                                           ISAM2Config(landmark_prior_scale=None)), d).result()
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    assert _ate(est.smoothed_world_T_imu, d.gt_world_T_imu) < _ate(dead.world_T_imu, d.gt_world_T_imu)
    assert abs(_ate(est.smoothed_world_T_imu, d.gt_world_T_imu) - _ate(dropped.smoothed_world_T_imu, d.gt_world_T_imu)) < 0.01


class _FailsOnce:
    """An ISAM2 whose ``update`` after ``skip`` good ones raises as GTSAM does for an indeterminate
    system, naming no key."""

    def __init__(self, isam, skip: int = 0):
        self.isam, self.skip, self.armed = isam, skip, True

    def update(self, *args):
        if self.armed and self.skip == 0:
            self.armed = False
            raise RuntimeError("Indeterminant linear system detected while working near variable")
        self.skip -= 1
        return self.isam.update(*args)

    def __getattr__(self, name):
        return getattr(self.isam, name)


def test_a_failed_update_that_added_nothing_drops_little(tiny_drive):
    """A failure in an update that adds no factor (result()'s final updates) is rebuilt at the cached
    estimates: no landmark is lost, and the pose chain alone is never all that is left. (It used to
    delete every landmark.)"""
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d)
    sm.isam = _FailsOnce(sm.isam)
    est = sm.result()
    assert est.stats["recoveries"] == 1 and est.stats["last_resort_rebuilds"] == 0
    assert est.stats["dropped_landmarks"] == 0 and est.stats["landmarks"] == est.stats["landmarks_added"]


class _CountsUpdates(_FailsOnce):
    """An ISAM2 that counts its updates."""

    def __init__(self, isam):
        super().__init__(isam)
        self.updates = 0

    def update(self, *args):
        self.updates += 1
        return self.isam.update(*args)


def test_a_landmark_that_jumped_is_relinearised_in_the_next_update_and_nothing_else(tiny_drive):
    """``ISAM2Config.relinearize_landmark_angle``, with one iSAM2 update per frame: the landmarks that
    moved past the angle in frame k's update take their estimate as linearisation point in frame
    k+1's update, and every other variable keeps its own (frame k+1 is no relinearisation frame of
    ``relinearize_skip``). A small angle, so that many jump."""
    d = tiny_drive
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(relinearize_landmark_angle=0.01))
    counter = sm.isam = _CountsUpdates(sm.isam)
    for frame in frames(d):
        if frame.k == 13:
            jumped = set(sm._jumped)
            estimate, before = sm.isam.calculateEstimate(), gtsam.Values(sm.isam.getLinearizationPoint())
        sm.process(frame)
        if frame.k == 13:
            after = gtsam.Values(sm.isam.getLinearizationPoint())  # (a copy: GTSAM returns its own)
    assert counter.updates == d.num_frames  # no marginalisation in 40 frames
    assert jumped and jumped < set(before.keys())
    for key in before.keys():
        if factors.key_kind(key)[0] == "x":
            np.testing.assert_allclose(after.atPose3(key).matrix(), before.atPose3(key).matrix(), atol=1e-12)
        else:
            want = estimate.atPoint3(key) if key in jumped else before.atPoint3(key)
            np.testing.assert_allclose(after.atPoint3(key), want, atol=1e-9)


class _FailsToEstimate(_FailsOnce):
    """An ISAM2 whose updates pass and whose first ``calculateEstimatePose3`` (of ``key``, if given)
    raises as GTSAM does for an indeterminate system."""

    def __init__(self, isam, key=None):
        super().__init__(isam)
        self.key = key

    def update(self, *args):
        return self.isam.update(*args)

    def calculateEstimatePose3(self, key):
        if self.armed and self.key in (None, key):
            self.armed = False
            raise RuntimeError("Indeterminant linear system detected while working near variable")
        return self.isam.calculateEstimatePose3(key)


def test_a_failed_back_substitution_is_recovered(tiny_drive):
    """GTSAM can raise when the new pose is computed, after an update that passed (seen with QR on
    0027.npz): the frame had no pose, and the next one failed looking it up. Now the smoother
    recovers as after a failed update, and every frame gets a pose."""
    d = tiny_drive
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config())
    for frame in frames(d):
        if frame.k == 20:
            sm.isam = _FailsToEstimate(sm.isam)
        sm.process(frame)
    est = sm.result()
    assert est.stats["recoveries"] == 1 and est.world_T_imu.shape[0] == d.num_frames
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    assert _ate(est.world_T_imu, d.gt_world_T_imu) < _ate(dead.world_T_imu, d.gt_world_T_imu)


def _process_with_an_uninformative_marginal(d, config, fail_at):
    """Run ``d`` through a fixed-lag smoother; before frame ``fail_at`` its marginal factors leave a
    landmark without information (as when a recovery drops the stereo factors of a landmark the marginal
    holds: GTSAM's Cholesky then finds the system indeterminate), and that frame's update fails."""
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), config)
    for frame in frames(d):
        if frame.k == fail_at:
            assert sm.stats["marginalizations"] > 0
            bare = factors.L(10**6)
            sm._cache[bare] = np.zeros(3)
            sm._ledger.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(bare, np.zeros((3, 3)), np.zeros(3),
                                                                            gtsam.noiseModel.Unit.Create(3)),
                                                       factors.values_at(sm._cache, [bare])))
            sm.isam = _FailsOnce(sm.isam)
        sm.process(frame)
    return sm


def test_the_last_resort_restarts_a_fixed_lag_window_whose_marginals_are_indeterminate(tiny_drive, monkeypatch):
    """A failed update whose rebuilds all fail, even of the pose chain alone, restarts the window from
    its first pose's estimate instead of raising out of the frame (which left the frame, and every later
    one, without a pose: 86 frames of 0027.npz in a fixed-lag run). The run goes on and maps again."""
    d = tiny_drive
    config = ISAM2Config(fixed_lag=10, marginalize_every=5)
    sm = _process_with_an_uninformative_marginal(d, config, fail_at=21)
    est = sm.result()
    assert est.stats["last_resort_rebuilds"] == est.stats["window_restarts"] == 1
    assert est.world_T_imu.shape[0] == d.num_frames and np.all(np.isfinite(est.world_T_imu))
    assert est.stats["landmarks_added"] > est.stats["dropped_landmarks"]  # new landmarks after the restart
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    assert _ate(est.world_T_imu, d.gt_world_T_imu) < _ate(dead.world_T_imu, d.gt_world_T_imu)
    # Without the restart the last resort raises out of the frame.
    monkeypatch.setattr(ISAM2Smoother, "_restart_window", ISAM2Smoother._rebuild)
    with pytest.raises(RuntimeError):
        _process_with_an_uninformative_marginal(d, config, fail_at=21)


def test_a_failed_marginal_covariance_is_counted(tiny_drive):
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d)
    ids = np.array(sorted(sm._landmarks))[:3]

    class Broken(_FailsOnce):
        def marginalCovariance(self, key):
            raise RuntimeError("indeterminate")

    sm.isam = Broken(sm.isam)
    sm.isam.armed = False
    est = sm.result(marginal_ids=ids)
    assert est.stats["failed_marginal_covariances"] == 3 and np.isnan(est.landmark_cov).all()


# --- robustness and memory ---------------------------------------------------------------------

def test_three_percent_outliers_still_beat_dead_reckoning():
    d = synthetic.generate(synthetic.preset("small", outlier_fraction=0.03), name="outliers")
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d).result()
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    ate_dr = _ate(dead.world_T_imu, d.gt_world_T_imu)
    assert _ate(est.smoothed_world_T_imu, d.gt_world_T_imu) < ate_dr
    assert _ate(est.world_T_imu, d.gt_world_T_imu) < ate_dr
    assert est.stats["gated_reprojection"] > 0  # the gate sees the outliers


def test_fixed_lag_bounds_the_graph(small_drive):
    d = small_drive
    lag = ISAM2Config(fixed_lag=20, marginalize_every=5)
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), lag), d).result(marginal_ids=[0])
    full = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=0)), d).result()
    live = np.asarray(est.per_frame["live_factors"])
    assert est.stats["marginalizations"] > 0 and est.stats["marginalized_poses"] >= d.num_frames - 20 - 5
    assert live[-1] < 0.5 * np.asarray(full.per_frame["live_factors"])[-1]
    assert np.all(np.isnan(est.landmark_cov[est.landmark_ids == 0]))  # marginalised: no covariance
    dead = _run(DeadReckoning(d.initial_world_T_imu, NoiseModel()), d).result()
    ate_dr = _ate(dead.world_T_imu, d.gt_world_T_imu)
    assert _ate(est.smoothed_world_T_imu, d.gt_world_T_imu) < ate_dr
    assert est.smoothed_world_T_imu.shape == full.smoothed_world_T_imu.shape
    assert est.landmark_ids.tolist() == full.landmark_ids.tolist()  # one estimate per landmark id


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_marginalisation_does_not_move_the_estimate(seed):
    """The fixed lag marginalises on iSAM2's Bayes tree at the linearisation point, which leaves the
    linearised system of the remaining variables as it was: the update after the first marginalisation
    (frame 30 of a 30-frame lag) gives the full smoother's online pose to rounding. (A rebuild at the
    current estimate, as before, relinearised the window and moved it by 1.3-4.0 mm on these seeds.)
    The window's anchor is off here: it is one factor more, and it moved this pose by 0.6 mm on seed 0."""
    d = synthetic.generate(synthetic.preset("small", seed=seed))
    online = {}
    for lag in (0, 30):
        sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=lag, window_anchor_sigma=None))
        for frame in frames(d):
            sm.process(frame)
            if frame.k == 31:
                break
        online[lag] = sm._online[31]
        assert sm.stats["marginalizations"] == (0 if lag == 0 else 1)
    np.testing.assert_allclose(online[30], online[0], atol=1e-6)


def test_a_landmark_that_jumped_next_to_the_leaving_keys_is_relinearised_before_the_marginal(tiny_drive):
    """The marginal keeps the linearisation point of the leaving keys' neighbours for good, so one of
    them that jumped in the frame's update is relinearised (at its estimate) before the marginal is taken,
    not in the next frame's update. A short lag and a small angle, so that it happens."""
    d = tiny_drive
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(),
                       ISAM2Config(fixed_lag=10, marginalize_every=5, relinearize_landmark_angle=0.01))
    marginalize, relinearised = sm._marginalize, []

    def checked(k, leaving):
        stale = [key for key in sm._jumped if key in leaving.near]
        estimate = {key: sm.isam.calculateEstimatePoint3(key) for key in stale}
        marginalize(k, leaving)
        for key in stale:
            np.testing.assert_allclose(sm.isam.getLinearizationPoint().atPoint3(key), estimate[key], atol=1e-9)
        relinearised.append(len(stale))

    sm._marginalize = checked
    est = _run(sm, d).result()
    assert est.stats["relinearizations_before_marginal"] == np.count_nonzero(relinearised) > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_window_anchor_keeps_the_window_determinate_after_a_blind_stretch(seed):
    """GTSAM 4.3's Cholesky rejects a clique whose equilibrated condition number passes 1/sqrt(eps),
    6.7e7. A root clique holds the newest pose and its landmarks with all their uncertainty: the
    absolute one (the drift since the gauge was fixed) and the relative one (stereo, 0.05 px here:
    fractions of a millimetre), so its condition number is about the square of their ratio. Seven
    seconds without features (frames 30-99) with 30x the generator's velocity noise (0.9 m/sqrt(s)
    forward) leave the window's position uncertain by about 0.9 * sqrt(7) = 2.4 m, a ratio of several
    thousand: without the anchor the marginal factor keeps that uncertainty in the window for good,
    and the updates after the stretch fail (3-5 recoveries on these seeds); with it the next
    marginalisations re-fix the gauge at the window's first pose and none fails."""
    base = synthetic.PRESETS["default"]
    density = 30 * np.asarray(base.velocity_noise_density)
    d = synthetic.generate(synthetic.preset("default", seed=seed, frames=160, pixel_sigma=0.05,
                                            velocity_noise_density=tuple(density), velocity_bias=(0.0,) * 6))
    noise = NoiseModel(process_noise=tuple(density**2), pixel_sigma=0.05)
    recoveries = {}
    for anchor in (True, False):
        sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, noise,
                           ISAM2Config(fixed_lag=30, marginalize_every=5,
                                       window_anchor_sigma=ISAM2Config().window_anchor_sigma if anchor else None))
        for frame in frames(d):
            if 30 <= frame.k < 100:
                frame = Frame(frame.k, frame.t, frame.tau, frame.u, frame.landmark_ids[:0], frame.pixels[:0])
            sm.process(frame)
        recoveries[anchor] = sm.stats["recoveries"]
    assert recoveries[True] == 0 < recoveries[False]
    for bad in ((0.1,) * 5, (0.1,) * 5 + (0.0,)):
        with pytest.raises(ValueError, match="window_anchor_sigma"):
            ISAM2Config(window_anchor_sigma=bad)


def test_a_failed_estimate_of_the_anchored_pose_is_a_failed_marginalisation(tiny_drive):
    """The anchor needs the estimate of the window's new first pose; when GTSAM cannot give it, the
    marginalisation fails as any other does (recovered, retried at the next one) and the run goes on."""
    d = tiny_drive
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=10, marginalize_every=5))
    for frame in frames(d):
        if frame.k == 10:  # the first marginalisation: frame 0 leaves, frame 1 is anchored
            sm.isam = _FailsToEstimate(sm.isam, key=factors.X(1))
        sm.process(frame)
    est = sm.result()
    assert est.stats["failed_marginalizations"] == 1 == est.stats["recoveries"]
    assert est.stats["marginalizations"] > 0 and est.world_T_imu.shape[0] == d.num_frames


def test_the_ledger_holds_the_factors_isam2_holds_after_marginalisations(tiny_drive):
    """A recovery rebuilds from the ledger, so after marginalisations it must list iSAM2's factors:
    the marginals added, the marginalised variables' factors gone."""
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=10, marginalize_every=5)), d)
    held = sm.isam.getFactorsUnsafe()
    in_isam2 = [tuple(held.at(i).keys()) for i in range(held.size()) if held.exists(i)]
    assert sm.stats["marginalizations"] >= 5
    assert [tuple(f.keys()) for f in sm._ledger.factors()] == in_isam2
    assert any(isinstance(f, gtsam.LinearContainerFactor) for f in sm._ledger.factors())


UNUSED = ("gated_disparity_depth", "duplicate_observations", "behind_camera", "gated_reprojection",
          "sightings_before_initialisation", "ignored_dropped_landmark")


@pytest.mark.parametrize("lag, cut", [(0, None), (20, None), (0, 5), (20, 5)])
def test_every_observation_is_used_or_counted(small_drive, lag, cut):
    """Accounting: each observation is a stereo factor or counted by the gate that refused it. The small
    drive sees 51 landmarks again after gaps of 4-91 frames; with a lag of 20 those beyond the window
    come back as new variables (``landmarks_reinitialised``), none is ignored. Tracks cut after 5
    sightings go on as new variables, each a factor of its own."""
    d = small_drive
    config = ISAM2Config(fixed_lag=lag, max_track_sightings=cut)
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), config), d).result()
    s = est.stats
    assert s["observations"] == d.observations.count == s["factors_added"] + sum(s[name] for name in UNUSED)
    assert s["ignored_dropped_landmark"] == 0
    assert (s["landmarks_reinitialised"] > 0) == (lag > 0)
    assert (s["tracks_cut"] > 0) == (cut is not None)


def test_a_dropped_piece_of_a_cut_track_hands_its_landmark_back(tiny_drive):
    """A recovery that drops a cut track's newest piece (all its factors are in the failed frame) points
    the landmark back at the piece before it, so its next sighting starts another piece instead of being
    ignored for the rest of the drive."""
    d = tiny_drive
    sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=0, max_track_sightings=3))
    for frame in frames(d):
        sm.process(frame)
        pieces = [var for var in sm._piece_before if var in sm._landmarks]
        if pieces:
            break
    piece = pieces[0]
    landmark_id, before = sm._landmark_of[piece], sm._piece_before[piece]
    assert sm.variables_of([landmark_id]) == [piece]
    sm._drop_landmark(piece)
    assert sm.variables_of([landmark_id]) == [before] and before in sm._landmarks


def test_a_cut_landmarks_map_point_is_its_piece_with_the_most_sightings(tiny_drive):
    """A cut track's newest piece may hold one sighting; the map point under the landmark's id is that of
    its piece with the most accepted sightings (the latest of those tied), and there are landmarks where
    that is not the newest piece."""
    d = tiny_drive
    sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=0, max_track_sightings=3)), d)
    est, values = sm.result(), sm.values()
    pieces: dict[int, list[int]] = {}
    for var in sorted(sm._landmarks):
        pieces.setdefault(sm._landmark_of.get(var, var), []).append(var)
    not_newest = 0
    for landmark_id, point in zip(est.landmark_ids, est.landmarks):
        own = pieces[int(landmark_id)]
        fullest = max(own, key=lambda var: (sm._sightings[var], var))
        not_newest += fullest != own[-1]
        np.testing.assert_allclose(point, values.atPoint3(factors.L(fullest)))
    assert not_newest > 0


def test_the_batch_smoother_gives_the_covariance_of_a_cut_landmarks_map_point(tiny_drive):
    """Covariances are asked for by landmark id and kept by variable: with cut tracks, the batch
    reference gives each asked landmark's (that of the piece its map point is), as iSAM2 does."""
    d = tiny_drive
    cfg = ISAM2Config(fixed_lag=0, max_track_sightings=3)
    asked = [0, 3, 17]
    batch = _run(BatchSmoother(d.camera, d.initial_world_T_imu, NoiseModel(), cfg), d)
    assert any(batch._landmark_of.get(var) in asked for var in batch._piece_before)
    est = batch.result(marginal_ids=asked)
    rows = np.isin(est.landmark_ids, asked)
    assert rows.sum() == 3 and np.all(np.isfinite(est.landmark_cov[rows]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixed_lag_online_estimate_is_within_ten_percent_of_full_smoothing(seed):
    """The online pose of a fixed-lag smoother is the full smoother's but for the linearisation of the
    marginalised part (exact for a linear model) and the new variables of landmarks seen again beyond
    the lag: its ATE must stay within the 10% a user accepts for bounded memory. The lag is half the
    drive (60 of 120 frames), so half the poses are marginalised (seeds 0-2; at a lag of 30 frames
    seed 0 loses 12%, with 25 landmarks back as new variables)."""
    d = synthetic.generate(synthetic.preset("small", seed=seed))
    online = {lag: _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=lag)), d)
              .result().world_T_imu for lag in (0, 60)}
    assert _ate(online[60], d.gt_world_T_imu) <= 1.1 * _ate(online[0], d.gt_world_T_imu)


def test_duplicates_and_delayed_initialisation_match_the_ekf():
    """A handmade stream: both backends use a landmark's first valid row of a frame, and initialise it
    from the sighting after one within ``init_max_depth`` (20 m)."""
    from vislam.filters.ekf import EKF, EKFConfig

    cam = synthetic.kitti_camera()
    at = lambda depth, x: cam.project_camera(np.array([x, 0.2, depth]))  # noqa: E731
    bad = at(15.0, 1.0)
    bad[2] = bad[0] + 3.0  # negative disparity
    stream = [  # (ids, pixels) per frame; the camera stands still
        ([5, 5, 5, 6], [bad, at(50.0, 1.0), at(15.0, 1.0), at(10.0, -1.0)]),  # 5: first valid row is far
        ([5, 6], [at(30.0, 1.0), at(10.0, -1.0)]),  # 6 enters
        ([5, 6], [at(18.0, 1.0), at(10.0, -1.0)]),  # 5 eligible
        ([5, 6], [at(17.0, 1.0), at(10.0, -1.0)]),  # 5 enters
    ]
    noise = NoiseModel(init_max_depth=20.0)
    ekf = EKF(cam, np.eye(4), noise, EKFConfig())
    smoother = ISAM2Smoother(cam, np.eye(4), noise, ISAM2Config())
    for k, (ids, z) in enumerate(stream):
        f = Frame(k, 0.1 * k, 0.1 if k else 0.0, np.zeros(6), np.array(ids), np.array(z))
        ekf.process(f)
        smoother.process(f)
    a, b = ekf.result(), smoother.result()
    assert b.per_frame["new_landmarks"].tolist() == [0, 1, 0, 1]
    assert a.landmark_ids.tolist() == b.landmark_ids.tolist() == [5, 6]
    for key, expected in (("sightings_before_initialisation", 4), ("duplicate_observations", 1), ("gated_disparity_depth", 1)):
        assert a.stats[key] == b.stats[key] == expected, key
    for est in (a, b):  # landmark 5 triangulated from its last sighting, 17 m ahead of the (still) camera
        assert np.isclose(cam.world_to_camera(np.eye(4), est.landmarks[0])[2], 17.0, rtol=0.02)


def test_init_sightings_matches_the_ekf():
    """``init_sightings = 2`` on a handmade stream (the camera stands still): both backends hold each
    landmark's first valid sighting and start it at its second, at the Gauss-Newton point of both (the
    EKF's linearised triangulation; its default, the unscented one, starts at the moments around it)."""
    from vislam.filters.ekf import EKF, EKFConfig

    cam = synthetic.kitti_camera()
    at = lambda depth, x: cam.project_camera(np.array([x, 0.2, depth]))  # noqa: E731
    stream = [  # (ids, pixels) per frame
        ([5, 6], [at(30.0, 1.0), at(10.0, -1.0)]),
        ([5, 6, 7], [at(34.0, 1.0), at(10.0, -1.0), at(12.0, 2.0)]),  # 5 and 6 enter, 7 is held
        ([6, 7], [at(10.0, -1.0), at(12.0, 2.0)]),  # 7 enters
    ]
    noise = NoiseModel(init_sightings=2)
    ekf = EKF(cam, np.eye(4), noise, EKFConfig(landmark_init="triangulation"))
    smoother = ISAM2Smoother(cam, np.eye(4), noise, ISAM2Config())
    starts, triangulate = [], smoother._initial_landmarks
    smoother._initial_landmarks = lambda T, z: starts.append(triangulate(T, z)[0]) or triangulate(T, z)
    for k, (ids, z) in enumerate(stream):
        f = Frame(k, 0.1 * k, 0.1 if k else 0.0, np.zeros(6), np.array(ids), np.array(z))
        ekf.process(f)
        smoother.process(f)
    a, b = ekf.result(), smoother.result()
    assert b.per_frame["new_landmarks"].tolist() == [0, 2, 1]
    assert a.landmark_ids.tolist() == b.landmark_ids.tolist() == [5, 6, 7]
    assert a.stats["sightings_before_initialisation"] == b.stats["sightings_before_initialisation"] == 3
    assert a.stats["observations_used"] == 1 and b.stats["factors_added"] == 4  # the held sightings are not used
    two_views = cam.triangulate_views(np.array([np.eye(4)] * 2), np.array([at(30.0, 1.0), at(34.0, 1.0)]),
                                      cam.triangulate(np.eye(4), at(34.0, 1.0)[None], 1.0)[0][0])
    np.testing.assert_allclose(ekf._first[5], two_views, atol=1e-6)  # both start there
    np.testing.assert_allclose(starts[0][0], two_views, atol=1e-6)
    assert 30.0 < cam.world_to_camera(np.eye(4), two_views)[2] < 34.0


def test_init_sightings_places_a_landmark_held_beyond_the_lag():
    """A landmark first seen at frame 0 and again at frame 12, after the lag marginalised pose 0: it
    enters at frame 12 from the online estimate of pose 0."""
    cam = synthetic.kitti_camera()
    at = lambda depth, x: cam.project_camera(np.array([x, 0.2, depth]))  # noqa: E731
    smoother = ISAM2Smoother(cam, np.eye(4), NoiseModel(init_sightings=2), ISAM2Config(fixed_lag=4, marginalize_every=2))
    for k in range(14):
        ids, z = [1, 2], [at(10.0, -1.0), at(12.0, 2.0)]
        if k in (0, 12):
            ids, z = ids + [9], z + [at(20.0, 1.0)]
        smoother.process(Frame(k, 0.1 * k, 0.1 if k else 0.0, np.zeros(6), np.array(ids), np.array(z)))
    est = smoother.result()
    assert est.stats["marginalized_poses"] > 0 and 9 in est.landmark_ids.tolist()
    assert np.isclose(cam.world_to_camera(np.eye(4), est.landmarks[est.landmark_ids.tolist().index(9)])[2], 20.0, rtol=1e-3)


def _values_of(est) -> gtsam.Values:
    """iSAM2's final estimate (smoothed poses, one point per landmark id) as GTSAM values."""
    values = gtsam.Values()
    for k, T in enumerate(est.smoothed_world_T_imu):
        values.insert(factors.X(k), gtsam.Pose3(T))
    for lid, m in zip(est.landmark_ids, est.landmarks):
        values.insert(factors.L(int(lid)), np.asarray(m, dtype=float))
    return values


# A cost within the optimum's own uncertainty. Near the optimum x* of the whole drive's graph, the
# cost at x is F(x) = F* + |x - x*|^2_H / 2 (H the information), and the optimum's own error has
# E|e*|^2_H = n, the number of unknowns. An estimate x* + d then has E|e* + d|^2_H = n + 2 (F - F*):
# its error in the metric of the optimum's covariance is within 10% of the optimum's (the accuracy a
# bench user would lose by not running batch) when 2 (F - F*) <= (1.1^2 - 1) n = 0.21 n. Unlike the
# ATE, this does not depend on how near the truth the seed's optimum happens to be (the ATE ratio of
# these seeds ranges 0.98-1.33 at 2 (F - F*) / n <= 0.09).
EXCESS_COST_MAX = 1.1**2 - 1.0
OPTIMUM_SEEDS = range(5)


@pytest.fixture(scope="module")
def optima():
    """Seeds 0..4 of the small drive: the drive, the full smoother's graph and its batch optimum (LM to convergence)."""
    out = {}
    for seed in OPTIMUM_SEEDS:
        d = synthetic.generate(synthetic.preset("small", seed=seed))
        full = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=0)), d)
        full.result()
        graph = full.graph()
        out[seed] = d, graph, factors.solve_batch(graph, full.values(), "lm")
    return out


def _excess_cost(graph, optimum, est) -> float:
    """``2 (F(est) - F*) / n``, n the unknowns of the optimum."""
    n = sum(6 if gtsam.Symbol(key).chr() == ord("x") else 3 for key in optimum.keys())
    return 2.0 * (graph.error(_values_of(est)) - graph.error(optimum)) / n


@pytest.mark.parametrize("seed", OPTIMUM_SEEDS)
def test_default_config_is_within_the_batch_optimums_uncertainty(optima, seed):
    """The default iSAM2 (relinearisation threshold 0.1, skip 10, two final forced updates, a lag of 100
    frames, so the small drive's first 20 poses are marginalised) against the batch optimum of the
    whole drive's graph: ``2 (F - F*) <= 0.21 n`` (above)."""
    d, graph, optimum = optima[seed]
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d).result()
    assert est.stats["marginalized_poses"] > 0
    assert 0.0 <= _excess_cost(graph, optimum, est) <= EXCESS_COST_MAX


def test_a_lag_too_short_for_the_drive_fails_the_optimum_check(optima):
    """The test of the test: a lag of 10 frames marginalises landmarks still seen for many frames, at
    stale linearisation points; its cost is far beyond the optimum's uncertainty (measured: 2 (F - F*) / n
    of 10-49 on seeds 0-6)."""
    d, graph, optimum = optima[0]
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config(fixed_lag=10, marginalize_every=5)),
               d).result()
    assert _excess_cost(graph, optimum, est) > EXCESS_COST_MAX


def test_online_is_each_pose_right_after_its_frame_and_smoothed_is_the_end(tiny_drive):
    d, k = tiny_drive, 20
    est = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config()), d).result()
    upto = ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(), ISAM2Config())
    for frame in list(frames(d))[: k + 1]:
        upto.process(frame)
    np.testing.assert_allclose(est.world_T_imu[k], upto.isam.calculateEstimatePose3(factors.X(k)).matrix(), atol=1e-12)
    assert np.abs(est.smoothed_world_T_imu[k] - est.world_T_imu[k]).max() > 1e-4  # later frames moved it
    np.testing.assert_allclose(est.smoothed_world_T_imu[-1], est.world_T_imu[-1], atol=0.05)


@pytest.mark.slow
def test_relinearising_the_landmarks_that_jumped_pays():
    """``ISAM2Config.relinearize_landmark_angle``: a landmark seen in the frame that moved more than
    0.1 times its distance from the camera is relinearised in the next update instead of waiting for the
    skip. It must buy its cost (03.npz: 11.3 s against 8.2 s without, alternating runs): the online
    estimate between relinearisations is otherwise built on stale linearisations of far landmarks. Over
    the small drive's seeds 0-4, without it the mean online ATE is at least 20% larger (measured: 1.40x,
    0.120 m against 0.086 m)."""
    ates = {0.1: [], None: []}
    for seed in range(5):
        d = synthetic.generate(synthetic.preset("small", seed=seed))
        for angle in ates:
            sm = _run(ISAM2Smoother(d.camera, d.initial_world_T_imu, NoiseModel(),
                                    ISAM2Config(relinearize_landmark_angle=angle)), d)
            ates[angle].append(_ate(sm.result().world_T_imu, d.gt_world_T_imu))
    assert np.mean(ates[None]) >= 1.2 * np.mean(ates[0.1]), ates
