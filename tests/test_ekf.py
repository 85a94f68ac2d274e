"""The SE(3) EKF (`vislam.filters.ekf`): the marginalised filter against the dense joint EKF, gates, modes,
retirement and accuracy on synthetic drives."""

from __future__ import annotations

import dataclasses
from unittest import mock

import numpy as np
import pytest
from helpers import DenseJointEKF, ate, make_frame, run, with_jumps
from vislam.bench import metrics
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import NoiseModel, frames
from vislam.filters.ekf import EKF, EKFConfig
from vislam.filters.prediction import DeadReckoning

camera = synthetic.kitti_camera()


# --- the filter ---------------------------------------------------------------------------------


def test_marginalised_filter_equals_dense_joint_ekf(small_drive):
    data = small_drive.select(max_frames=50)
    config = EKFConfig(retire_after=2)
    ekf = run(data, config=config)
    assert ekf.stats["landmarks_retired"] > 50  # marginalisation happened ...
    assert ekf.stats["landmarks_reinitialised"] == 0  # ... and no retired landmark came back
    assert ekf.per_frame["state_dim"][-1] == 6 + 3 * (len(ekf.landmark_ids) - ekf.stats["landmarks_retired"])
    reference = DenseJointEKF(data.camera, data.initial_world_T_imu, NoiseModel(), config)
    for frame in frames(data):
        reference.process(frame)
    assert np.abs(ekf.world_T_imu - np.array(reference.poses)).max() < 1e-9
    # the filter's own no-retirement mode is the same dense filter
    kept = run(data, retire_after=None, chi2_probability=config.chi2_probability)
    assert kept.stats["landmarks_retired"] == kept.stats["tracks_ended"]  # only a track that failed the gates left
    assert np.abs(kept.world_T_imu - ekf.world_T_imu).max() < 1e-9
    # active landmarks at the end are the joint EKF's too (an ended track's landmark is marginalised by
    # the filter but still corrected through its correlations in the dense one)
    final = [i for i in ekf.landmark_ids if i in data.observations.frame(data.num_frames - 1)[0] and i not in reference.ended]
    ref_m = reference.m[[reference.slot[i] for i in final]]
    assert np.abs(ekf.landmarks[np.searchsorted(ekf.landmark_ids, final)] - ref_m).max() < 1e-9


def test_landmarks_seen_again_stay_one_variable_and_equal_the_dense_joint_ekf(small_drive):
    """With the dataset's last sightings, a landmark seen again after a gap is never re-initialised
    (as in the smoother); marginalising each one after its last sighting is exact, so the filter is
    the joint EKF that keeps every landmark, at the cost of the landmarks between first and last sighting
    (``max_landmarks = None``; the default holds at most 500, tested below)."""
    data = small_drive
    retired = run(data, retire_after=3)
    assert retired.stats["landmarks_reinitialised"] > 10  # the drive has landmarks seen again after gaps
    config = EKFConfig(max_landmarks=None)
    ekf = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), config, data.last_sightings())
    reference = DenseJointEKF(data.camera, data.initial_world_T_imu, NoiseModel(), config)
    for frame in frames(data):
        ekf.process(frame)
        reference.process(frame)
    est = ekf.result()
    assert est.stats["landmarks_reinitialised"] == 0 and est.stats["landmarks_retired"] > 50
    assert np.abs(est.world_T_imu - np.array(reference.poses)).max() < 1e-9
    last, first = data.last_sightings(), np.full(data.num_landmarks, data.num_frames)
    open_ids = est.landmark_ids[last[est.landmark_ids] == data.num_frames - 1]  # a retired one keeps its last mean
    open_ids = open_ids[~np.isin(open_ids, list(reference.ended))]  # so does one whose track ended
    np.testing.assert_allclose(est.landmarks[np.searchsorted(est.landmark_ids, open_ids)],
                               reference.m[[reference.slot[i] for i in open_ids]], atol=1e-8)
    ids = data.observations.landmark_ids
    np.minimum.at(first, ids, data.observations.frames_of_rows())
    open_at = [np.count_nonzero((first <= k) & (last > k)) for k in range(data.num_frames)]
    assert np.all(est.per_frame["state_dim"] <= 6 + 3 * np.array(open_at))




def test_beyond_max_landmarks_the_longest_unseen_leave_the_state_and_come_back_new(small_drive):
    """With the dataset's last sightings, a state over ``max_landmarks`` loses the landmarks accepted
    longest ago, although they will be seen again, and they are re-initialised when they are: after
    every frame the state holds at most ``max_landmarks``, and none it holds was accepted before one
    that left it for the budget."""
    data, cap = small_drive, 12
    whole = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), EKFConfig(max_landmarks=None), data.last_sightings())
    for frame in frames(data):
        whole.process(frame)
    assert whole.result().per_frame["state_dim"].max() > 6 + 3 * cap  # the budget binds on this drive
    ekf = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), EKFConfig(max_landmarks=cap), data.last_sightings())
    last = data.last_sightings()
    for frame in frames(data):
        before = {int(i): int(ekf._last_seen[i]) for i in ekf._active}
        ekf.process(frame)
        assert ekf._active.size <= cap
        evicted = [i for i in before if i not in set(ekf._active.tolist()) and last[i] > frame.k]
        if evicted:
            assert min(int(ekf._last_seen[i]) for i in ekf._active) >= max(before[i] for i in evicted)
    est = ekf.result()
    assert est.stats["landmarks_reinitialised"] > 0


def test_noise_free_drive_stays_on_the_truth(rigid_noise_free_drive):
    """The truth is the fixed point of the linearised triangulation (the unscented one starts landmarks at
    the mean their pixel noise admits, a second-order term away: ~2e-9 m here)."""
    data = rigid_noise_free_drive
    noise = NoiseModel(process_noise=(1e-10,) * 6, pixel_sigma=1e-3, prior_sigma=(1e-9,) * 6)
    est = run(data, noise, landmark_init="triangulation")
    gt = data.gt_world_T_imu
    assert np.abs(est.world_T_imu[:, :3, 3] - gt[:, :3, 3]).max() < 1e-9
    assert np.abs(est.world_T_imu[:, :3, :3] - gt[:, :3, :3]).max() < 1e-9
    assert np.abs(est.landmarks - data.gt_landmarks[est.landmark_ids]).max() < 1e-9
    s = est.stats
    assert s["observations_used"] == data.observations.count - s["landmarks_initialised"] - s["landmarks_reinitialised"]
    assert s["numerical_failures"] == 0




def test_invalid_first_sightings_never_enter_the_state():
    """Negative disparity (a point behind the camera), zero disparity: not initialised, retried later."""
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-2.0, 0.3, 15.0], [0.5, -0.2, 8.0]]))
    behind, zero = z[0].copy(), z[1].copy()
    behind[2] = behind[0] + 20.0  # uR right of uL
    zero[2] = zero[0]
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig())
    ekf.process(make_frame(0, [0, 1, 2], [behind, zero, z[2]]))
    assert ekf.result().landmark_ids.tolist() == [2]
    assert len(ekf.P) == 6 + 3
    ekf.process(make_frame(1, [0, 1, 2], [z[0], zero, z[2]]))  # landmark 0 now valid: initialised
    est = ekf.result()
    assert est.landmark_ids.tolist() == [0, 2]
    assert est.per_frame["state_dim"].tolist() == [9, 12]
    assert est.stats["gated_disparity_depth"] == 3
    assert est.stats["landmarks_initialised"] == 2


def test_landmark_predicted_behind_the_camera_is_not_used():
    q = np.array([[0.0, 0.0, 6.0], [3.0, 0.0, 30.0]])
    z = camera.project_camera(q)
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig(chi2_probability=None))
    ekf.process(make_frame(0, [0, 1], z))
    ekf.process(make_frame(1, [0, 1], z, u=[100.0, 0, 0, 0, 0, 0]))  # 10 m forward: landmark 0 is behind
    est = ekf.result()
    assert est.stats["behind_camera"] == 1
    assert est.stats["observations_used"] == 1  # landmark 1 only
    assert est.per_frame["nis_dof"].tolist() == [0, 4]
    assert np.all(np.isfinite(ekf.P)) and np.linalg.eigvalsh(ekf.P).min() > 0


def test_posterior_test_drops_an_outlier_the_innovation_gate_lets_through():
    """The camera stands still; at frame 1 the pose is uncertain (0.3 m, 1.8 degrees), so landmark 0's
    10 px shift passes the innovation gate (its S holds ~20 px of pose uncertainty). The other seven
    landmarks fix the pose, and at the posterior its residual fails the test: the update is redone
    without it, exactly the update of a frame that never had that row."""
    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-3, 3, 8), rng.uniform(-1, 1, 8), rng.uniform(8, 15, 8)])
    z = camera.project_camera(q)
    shifted = z.copy()
    shifted[0, [0, 2]] += 10.0  # uL and uR: a lateral shift, the disparity unchanged
    noise = NoiseModel(process_noise=(1.0, 1.0, 1.0, 0.01, 0.01, 0.01))
    ids = np.arange(8)

    def run_frames(second, config=EKFConfig(end_failed_tracks=False)):
        ekf = EKF(camera, np.eye(4), noise, config)
        ekf.process(make_frame(0, ids, z))
        ekf.process(second)
        return ekf

    tested = run_frames(make_frame(1, ids, shifted))
    assert tested.stats["gated_posterior"] == 1 and tested.stats["gated_chi2"] == 0
    assert tested.stats["observations_used"] == 7
    without_row = run_frames(make_frame(1, ids[1:], z[1:]))
    np.testing.assert_allclose(tested.mu, without_row.mu, atol=1e-12)
    np.testing.assert_allclose(tested.P, without_row.P, atol=1e-12)
    untested = run_frames(make_frame(1, ids, shifted), EKFConfig(posterior_gate=False, end_failed_tracks=False))
    assert untested.stats["gated_posterior"] == 0 and untested.stats["observations_used"] == 8
    shift = [np.linalg.norm(se3.log(se3.inverse(without_row.mu) @ e.mu)) for e in (tested, untested)]
    assert shift[0] < 1e-9 < 1e-3 < shift[1]  # the outlier moved the untested filter's pose


def test_a_sighting_that_fails_the_gates_ends_its_track():
    """`EKFConfig.end_failed_tracks`: the setting of the test above. Landmark 0's sighting fails the
    posterior test at frame 1, so its landmark leaves the state there (the rest of the state is that
    of the filter that never had the row) and its sighting at frame 2, back at its own point, is
    ignored. Without the rule that sighting is used."""
    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-3, 3, 8), rng.uniform(-1, 1, 8), rng.uniform(8, 15, 8)])
    z = camera.project_camera(q)
    shifted = z.copy()
    shifted[0, [0, 2]] += 10.0
    noise = NoiseModel(process_noise=(1.0, 1.0, 1.0, 0.01, 0.01, 0.01))
    ids = np.arange(8)

    def run_frames(config, *later):
        ekf = EKF(camera, np.eye(4), noise, config)
        for frame in (make_frame(0, ids, z), make_frame(1, ids, shifted)) + later:
            ekf.process(frame)
        return ekf

    ended = run_frames(EKFConfig())
    assert ended.stats["tracks_ended"] == 1 and ended.stats["landmarks_retired"] == 1
    kept = run_frames(EKFConfig(end_failed_tracks=False))
    rows = np.r_[0:6, 9:30]  # all but landmark 0's rows
    np.testing.assert_allclose(ended.P, kept.P[np.ix_(rows, rows)], atol=1e-12)
    np.testing.assert_allclose(ended.mu, kept.mu, atol=1e-12)
    again = make_frame(2, ids, z)
    ended, kept = run_frames(EKFConfig(), again), run_frames(EKFConfig(end_failed_tracks=False), again)
    assert ended.stats["ignored_ended_tracks"] == 1 and ended.stats["observations_used"] == 7 + 7
    assert kept.stats["ignored_ended_tracks"] == 0 and kept.stats["observations_used"] == 7 + 8
    assert 0 in ended.result().landmark_ids  # the map keeps what the filter learnt of it


@pytest.mark.slow
def test_ending_failed_tracks_pays_when_the_tracker_jumps():
    """A tracker that jumps to another point on the same ray (`helpers.with_jumps`, 30% of the tracks
    of the small drive, halfway along each) leaves tracks that drift from their landmark with the
    parallax; gated one sighting at a time, those that pass pull the pose. Run as the bench runs it
    (each landmark kept to its last sighting, 4-DoF ATE), ending a track at its first failure must
    give a smaller ATE on every seed of 0-4: were the rule no better than chance, all five would come
    out smaller with probability 2^-5 = 3% (a sign test). Measured: 0.052 against 0.060 m on average;
    on the drive without jumps 0.036 against 0.037 m, where seeds 0 and 3 come out larger, so the
    assertion fails without the fault it is about. (With ``retire_after`` instead of the last
    sightings, and the unaligned error, seed 0 goes the other way: 0.113 against 0.097 m; the mean is
    0.087 against 0.096 m.)"""
    ates = {True: [], False: []}
    for seed in range(5):
        d = synthetic.generate(synthetic.preset("small", seed=seed))
        d = dataclasses.replace(d, observations=with_jumps(d, 0.3, np.random.default_rng(seed)))
        for end in ates:
            est = run(d, config=EKFConfig(end_failed_tracks=end), last_sightings=d.last_sightings())
            ates[end].append(metrics.ate(est.world_T_imu, d.gt_world_T_imu, "4dof"))
    assert all(a < b for a, b in zip(ates[True], ates[False])), ates


def test_retired_landmark_seen_again_is_reinitialised():
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 12.0]]))
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig(retire_after=2))
    ekf.process(make_frame(0, [0, 1], z))
    for k in (1, 2, 3):
        ekf.process(make_frame(k, [1], z[1:]))
    assert len(ekf.P) == 6 + 3  # landmark 0 marginalised
    ekf.process(make_frame(4, [0, 1], z))
    est = ekf.result()
    assert est.stats["landmarks_retired"] == 1 and est.stats["landmarks_reinitialised"] == 1
    assert est.stats["landmarks_initialised"] == 2
    assert est.landmark_ids.tolist() == [0, 1] and len(ekf.P) == 6 + 6


def test_numerical_failure_skips_the_update_without_nan(small_drive):
    """A Cholesky factorisation that fails on every frame: each update is skipped and counted, nothing is NaN."""
    data = small_drive.select(max_frames=8)
    with mock.patch("numpy.linalg.cholesky", side_effect=np.linalg.LinAlgError("not positive definite")):
        est = run(data)
    assert est.stats["numerical_failures"] == data.num_frames - 1
    assert est.stats["observations_used"] == 0
    assert np.all(np.isfinite(est.world_T_imu)) and np.all(np.isfinite(est.landmarks))


def test_modes(small_drive):
    dr = DeadReckoning(small_drive.initial_world_T_imu)
    for f in frames(small_drive):
        dr.process(f)
    dead = dr.result()
    est = run(small_drive, mode="deadreckon")
    assert np.allclose(est.world_T_imu, dead.world_T_imu, atol=1e-12) and np.allclose(est.pose_cov, dead.pose_cov)
    assert len(est.landmark_ids) == 0 and est.stats["observations"] == 0

    mapping = run(small_drive, mode="mapping")
    assert np.allclose(mapping.world_T_imu, dead.world_T_imu, atol=1e-12)
    assert len(mapping.landmark_ids) > 100 and mapping.per_frame["state_dim"].max() == 6
    assert np.linalg.eigvalsh(mapping.landmark_cov).min() > 0
    err = np.linalg.norm(mapping.landmarks - small_drive.gt_landmarks[mapping.landmark_ids], axis=1)
    assert np.median(err) < 1.0

    slam = run(small_drive)
    assert ate(slam, small_drive) < 0.5 * ate(dead, small_drive)
    assert np.linalg.eigvalsh(slam.pose_cov).min() > 0 and np.linalg.eigvalsh(slam.landmark_cov).min() > 0
    s = slam.stats
    assert all(isinstance(v, int) for v in s.values())
    assert s["observations"] == (s["observations_used"] + s["gated_disparity_depth"] + s["gated_chi2"] + s["gated_posterior"]
                                 + s["behind_camera"] + s["ignored_ended_tracks"] + s["landmarks_initialised"]
                                 + s["landmarks_reinitialised"])
    assert len(slam.landmark_ids) == s["landmarks_initialised"]
    assert slam.pose_cov.shape == (small_drive.num_frames, 6, 6)
    assert all(len(v) == small_drive.num_frames for v in slam.per_frame.values())


def anis(est) -> tuple[float, int]:
    """The run's average NIS per degree of freedom and its degrees of freedom."""
    dof = int(est.per_frame["nis_dof"].sum())
    return float(est.per_frame["nis"].sum()) / dof, dof


@pytest.mark.parametrize("linearisation", ["standard", "fej", "invariant"])
def test_the_average_nis_is_chi_square_on_drives_matched_to_the_noise_model(linearisation):
    """Bar-Shalom's NIS test. The innovations of a consistent filter are white with covariance S, so
    the sum over a run of ``nu^T S^-1 nu`` is chi2 with the run's total dof n (~2,000 here), and the
    ANIS lies within ``chi2_n^-1(0.005, 0.995) / n`` (about 1 +- 0.08; two-sided 99%, so seeds 0..2
    give a false alarm at most 3% of the time). The drives are matched to the noise model (no bias)
    with landmarks to 20 m, where triangulation is near-Gaussian; the shipped gates truncate chi2(4)
    at its 0.999 quantile, which lowers the mean by under 0.5%, far inside the bounds. The same filter
    with its noise model 2x too tight (process noise / 2, pixel sigma / sqrt 2) doubles the NIS
    where no gate cuts it and must fall outside (measured ANIS 0.97-1.02; 1.72-1.81 too tight)."""
    from vislam.bench import config, consistency, runner
    from vislam.core import chi2

    cfg = config.resolve(linearisation=linearisation)
    noise = cfg.noise
    tight = dataclasses.replace(cfg, noise=dataclasses.replace(
        noise, process_noise=tuple(q / 2 for q in noise.process_noise), pixel_sigma=noise.pixel_sigma / np.sqrt(2)))
    for seed in range(3):
        drive = consistency.matched_drive(noise, seed, frames=120, landmark_range=20.0)
        value, dof = anis(runner.run(drive, "ekf", cfg, progress=False).estimate)
        lo, hi = chi2.quantile(0.005, dof) / dof, chi2.quantile(0.995, dof) / dof
        assert lo <= value <= hi, (seed, value, (lo, hi))
        value, dof = anis(runner.run(drive, "ekf", tight, progress=False).estimate)
        assert value > chi2.quantile(0.995, dof) / dof, (seed, value)


def test_slam_with_outliers_beats_dead_reckoning():
    """Seeds 0-7 of a 200-frame drive with 3% outliers: on every seed SLAM beats dead reckoning (the
    gate keeps the outliers from making vision worse than none), and on the median seed by 2x. A single
    seed's ratio is noisy: dead reckoning's own error ranges 0.2-0.7 m over these seeds."""
    ratios = []
    for seed in range(8):
        data = synthetic.generate(synthetic.preset("small", seed=seed, frames=200, outlier_fraction=0.03))
        slam = run(data)
        assert slam.stats["gated_chi2"] > 0.01 * data.observations.count
        assert np.all(np.isfinite(slam.world_T_imu)) and slam.stats["numerical_failures"] == 0
        ratios.append(ate(slam, data) / ate(run(data, mode="deadreckon"), data))
    assert max(ratios) < 1.0 and np.median(ratios) < 0.5, ratios


@pytest.mark.parametrize("init", ["unscented", "triangulation"])
def test_landmark_initial_covariance(init):
    """Triangulation (unscented or linearised moments): ``C + Hx Sigma Hx^T`` and cross-covariance
    ``Hx Sigma`` at the moments' mean; constant: ``var I``, uncorrelated."""
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 50.0]]))
    noise = NoiseModel()
    tri = EKF(camera, np.eye(4), noise, EKFConfig(landmark_init=init))
    tri.process(make_frame(0, [0, 1], z))
    m, pixel_cov, Hx = camera.triangulate(np.eye(4), z, noise.pixel_sigma**2, unscented=init == "unscented")
    Sigma = noise.prior_covariance
    assert np.allclose(tri.result().landmarks, m, rtol=1e-12)
    assert np.allclose(tri.P[6:9, :6], Hx[0] @ Sigma, rtol=1e-12, atol=1e-15)
    assert np.allclose(tri.P[6:9, 6:9], pixel_cov[0] + Hx[0] @ Sigma @ Hx[0].T, rtol=1e-12)
    assert np.allclose(tri.P[6:9, 9:12], Hx[0] @ Sigma @ Hx[1].T, rtol=1e-12, atol=1e-15)

    const = EKF(camera, np.eye(4), noise, EKFConfig(landmark_init="constant", landmark_init_var=5e-3))
    const.process(make_frame(0, [0, 1], z))
    assert np.array_equal(const.P[6:, 6:], 5e-3 * np.eye(6)) and not const.P[6:, :6].any()
    with pytest.raises(ValueError):
        EKFConfig(landmark_init="prior")


def test_constant_landmark_prior_is_cartesian_under_the_invariant_error():
    """Far from the origin, ``var I`` on ``rho_j`` would be ``var I + m^ Sigma_phi m^T`` in Cartesian terms."""
    T0 = se3.exp(np.array([400.0, -300.0, 5.0, 0.01, 0.02, 1.2]))
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 12.0]]))
    ekf = EKF(camera, T0, NoiseModel(), EKFConfig(landmark_init="constant", landmark_init_var=5e-3, linearisation="invariant"))
    ekf.process(make_frame(0, [0, 1], z))
    assert np.allclose(ekf.result().landmark_cov, 5e-3 * np.eye(3), rtol=0, atol=1e-12)
    # uncorrelated with the pose: dm = rho_j - m^ phi has zero cross-covariance with xi_pose
    J = np.hstack([np.zeros((3, 3)), -se3.skew(ekf._mean[0]), np.eye(3)])
    assert np.abs(J @ ekf.P[np.r_[0:6, 6:9]][:, :6]).max() < 1e-12
