"""The SE(3) EKF: update maths against numeric Jacobians and the textbook formulas, the marginalised
filter against a dense joint EKF, gates, modes and accuracy on synthetic drives."""

from __future__ import annotations

from dataclasses import replace
from unittest import mock

import numpy as np
import pytest
from conftest import expm

from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import Frame, NoiseModel, frames
from vislam.filters import ekf_update as upd
from vislam.filters import invariant
from vislam.filters.ekf import EKF, EKFConfig
from vislam.filters.prediction import DeadReckoning, motion

camera = synthetic.kitti_camera()


def run(dataset, noise=NoiseModel(), config=None, **fields):
    ekf = EKF(dataset.camera, dataset.initial_world_T_imu, noise, config or EKFConfig(**fields))
    for frame in frames(dataset):
        ekf.process(frame)
    return ekf.result()


def ate(estimate, dataset) -> float:
    """Translation RMSE; estimates and truth share the world frame (the first pose is the truth's)."""
    err = estimate.world_T_imu[:, :3, 3] - dataset.gt_world_T_imu[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def dense_h(H_pose, H_landmark, rows, D):
    H = np.zeros((4 * len(H_pose), D))
    for i in range(len(H_pose)):
        H[4 * i : 4 * i + 4, :6] = H_pose[i]
        H[4 * i : 4 * i + 4, rows[i]] = H_landmark[i]
    return H


def random_covariance(rng, D):
    A = rng.normal(size=(D, D))
    return A @ A.T / D + 0.05 * np.eye(D)


@pytest.fixture(scope="module")
def view(noise_free_drive):
    """A pose of the drive, the landmarks it sees, and a state of 9 landmarks in shuffled slots."""
    k = 30
    ids, z = noise_free_drive.observations.frame(k)
    ids, z = ids[:6], z[:6]
    slots = np.random.default_rng(0).permutation(9)[:6]  # 3 state landmarks are not observed
    m_state = np.random.default_rng(1).normal(size=(9, 3)) * 5
    m_state[slots] = noise_free_drive.gt_landmarks[ids]
    return noise_free_drive.gt_world_T_imu[k], m_state, slots, z


# --- update maths -------------------------------------------------------------------------------


def test_stacked_jacobian_matches_finite_differences(view):
    """``H = [H_pose, H_landmarks]`` as the update applies it (``H I``) against central differences
    of the stacked prediction ``z(x)`` over the right pose perturbation and every state landmark."""
    mu, m_state, slots, _ = view
    D = 6 + 3 * len(m_state)
    _, H_pose, H_landmark = camera.jacobians(mu, m_state[slots])
    H = upd.jacobian_product(np.eye(D), H_pose, H_landmark, upd.landmark_rows(slots))

    def z_of(dx):
        m = m_state + dx[6:].reshape(-1, 3)
        return camera.project(mu @ se3.exp(dx[:6]), m[slots]).ravel()

    eps = 1e-6
    numeric = np.column_stack([(z_of(eps * e) - z_of(-eps * e)) / (2 * eps) for e in np.eye(D)])
    assert np.abs(numeric).max() > 10  # the pixels do depend on the state
    assert np.allclose(H, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    assert np.all(H[:, 6:].reshape(-1, 9, 3)[:, np.setdiff1d(np.arange(9), slots)] == 0)


@pytest.mark.parametrize("joseph", [False, True])
def test_joint_update_equals_textbook_ekf(view, joseph):
    """``K = P H^T S^-1``, ``dx = K r``, ``P+ = P - K S K^T``, NIS ``r^T S^-1 r`` with the dense 4-row ``H``."""
    mu, m_state, slots, z = view
    rng = np.random.default_rng(2)
    D = 6 + 3 * len(m_state)
    P = random_covariance(rng, D) * 1e-2
    z_hat, H_pose, H_landmark = camera.jacobians(mu, m_state[slots])
    r = rng.normal(size=z_hat.shape) * 2.0
    rows = upd.landmark_rows(slots)
    pixel_var = 1.7
    dx, P_new, nis = upd.joint_update(P, H_pose, H_landmark, rows, r, pixel_var, joseph)

    H = dense_h(H_pose, H_landmark, rows, D)
    S = H @ P @ H.T + pixel_var * np.eye(len(H))
    K = np.linalg.solve(S, H @ P).T
    assert np.allclose(dx, K @ r.ravel(), rtol=1e-9, atol=1e-12)
    assert np.allclose(P_new, P - K @ S @ K.T, rtol=1e-9, atol=1e-12)
    assert nis == pytest.approx(r.ravel() @ np.linalg.solve(S, r.ravel()), rel=1e-9)
    assert np.array_equal(P_new, P_new.T)
    assert np.linalg.eigvalsh(P_new).min() > 0
    # per-observation innovation covariances are the 4x4 diagonal blocks of S
    S_i = upd.observation_covariances(P, H_pose, H_landmark, rows, pixel_var)
    assert np.allclose(S_i, [S[4 * i : 4 * i + 4, 4 * i : 4 * i + 4] for i in range(len(slots))], rtol=1e-10)


@pytest.mark.parametrize("joseph", [False, True])
def test_independent_updates_equal_textbook(view, joseph):
    mu, m_state, slots, _ = view
    rng = np.random.default_rng(3)
    P = np.array([random_covariance(rng, 3) for _ in slots]) * 0.1
    _, _, H_landmark = camera.jacobians(mu, m_state[slots])
    r = rng.normal(size=(len(slots), 4))
    dm, P_new, d2 = upd.independent_updates(P, H_landmark, r, 2.0, joseph)
    for i, (Pi, Hi, ri) in enumerate(zip(P, H_landmark, r)):
        S = Hi @ Pi @ Hi.T + 2.0 * np.eye(4)
        K = np.linalg.solve(S, Hi @ Pi).T
        assert np.allclose(dm[i], K @ ri, rtol=1e-9, atol=1e-12)
        assert np.allclose(P_new[i], Pi - K @ S @ K.T, rtol=1e-9, atol=1e-14)
        assert d2[i] == pytest.approx(ri @ np.linalg.solve(S, ri), rel=1e-9)


def test_augment_is_the_linearised_joint_covariance():
    """``[x; g(x, z)]`` with ``dg/dx = [Hx, 0]``, ``dg/dz = G``: ``J_x P J_x^T + blockdiag(G R G^T)``."""
    rng = np.random.default_rng(4)
    D, n = 12, 3
    P = random_covariance(rng, D)
    Hx = rng.normal(size=(n, 3, 6))
    pixel_cov = np.array([random_covariance(rng, 3) for _ in range(n)])
    J = np.vstack([np.eye(D), np.hstack([Hx.reshape(3 * n, 6), np.zeros((3 * n, D - 6))])])
    expected = J @ P @ J.T
    for j in range(n):
        expected[D + 3 * j : D + 3 * j + 3, D + 3 * j : D + 3 * j + 3] += pixel_cov[j]
    assert np.allclose(upd.augment(P, Hx, pixel_cov), expected, rtol=1e-12, atol=1e-12)


def test_lower_triangular_solve():
    rng = np.random.default_rng(5)
    L = np.linalg.cholesky(random_covariance(rng, 150))
    B = rng.normal(size=(150, 7))
    assert np.allclose(L @ upd.solve_lower(L, B), B, atol=1e-12)


def test_chi2_gate():
    assert EKFConfig(chi2_probability=0.95).chi2_gate == pytest.approx(9.487729036781154, rel=1e-12)
    assert EKFConfig(chi2_probability=None).chi2_gate == np.inf
    with pytest.raises(ValueError):
        EKFConfig(chi2_probability=1.0)


# --- the filter ---------------------------------------------------------------------------------


class DenseJointEKF:
    """Reference: the textbook joint EKF that keeps every landmark, dense ``H`` over the whole state,
    ``K = P H^T S^-1`` by a dense solve; the same gates and triangulation as the filter under test."""

    def __init__(self, camera, world_T_imu0, noise: NoiseModel, config: EKFConfig):
        self.camera, self.noise, self.config = camera, noise, config
        self.mu, self.P = world_T_imu0.copy(), noise.prior_covariance
        self.m = np.zeros((0, 3))
        self.slot: dict[int, int] = {}
        self.poses = []

    def process(self, frame: Frame):
        D = len(self.P)
        if frame.k > 0:
            self.mu, A = motion(self.mu, frame.u, frame.tau)
            F = np.eye(D)
            F[:6, :6] = A
            self.P = F @ self.P @ F.T
            self.P[:6, :6] += self.noise.W(frame.tau)
        var = self.noise.pixel_sigma**2
        ok = self.camera.valid(frame.pixels, self.noise.min_disparity, self.noise.max_depth)
        known = np.array([i in self.slot for i in frame.landmark_ids], dtype=bool)
        ids, z = frame.landmark_ids[ok & known], frame.pixels[ok & known]
        slots = np.array([self.slot[i] for i in ids], dtype=np.int64)
        front = self.camera.world_to_camera(self.mu, self.m[slots])[:, 2] > self.config.min_predicted_depth
        slots, z = slots[front], z[front]
        if len(slots):
            z_hat, H_pose, H_landmark = self.camera.jacobians(self.mu, self.m[slots])
            H, r = dense_h(H_pose, H_landmark, upd.landmark_rows(slots), D), (z - z_hat)
            keep = np.array([r[i] @ np.linalg.solve(Hi @ self.P @ Hi.T + var * np.eye(4), r[i]) <= self.config.chi2_gate
                             for i, Hi in enumerate(H.reshape(len(slots), 4, D))])
            H, r = H[np.repeat(keep, 4)], r[keep].ravel()
        if len(slots) and keep.any():
            S = H @ self.P @ H.T + var * np.eye(len(H))
            K = np.linalg.solve(S, H @ self.P).T
            dx = K @ r
            self.mu = self.mu @ se3.exp(dx[:6])
            self.m = self.m + dx[6:].reshape(-1, 3)
            self.P = self.P - K @ S @ K.T
            self.P = 0.5 * (self.P + self.P.T)
        new = ok & ~known
        for i, zi in zip(frame.landmark_ids[new], frame.pixels[new]):
            m, cov, Hx = self.camera.triangulate(self.mu, zi[None], var)
            D = len(self.P)
            cross = Hx[0] @ self.P[:6]
            P = np.zeros((D + 3, D + 3))
            P[:D, :D], P[D:, :D], P[:D, D:] = self.P, cross, cross.T
            P[D:, D:] = Hx[0] @ self.P[:6, :6] @ Hx[0].T + cov[0]
            self.P, self.m, self.slot[int(i)] = P, np.vstack([self.m, m]), len(self.m)
        self.poses.append(self.mu.copy())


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
    assert kept.stats["landmarks_retired"] == 0
    assert np.abs(kept.world_T_imu - ekf.world_T_imu).max() < 1e-9
    # active landmarks at the end are the joint EKF's too
    final = [i for i in ekf.landmark_ids if i in data.observations.frame(data.num_frames - 1)[0]]
    ref_m = reference.m[[reference.slot[i] for i in final]]
    assert np.abs(ekf.landmarks[np.searchsorted(ekf.landmark_ids, final)] - ref_m).max() < 1e-9


def test_landmarks_seen_again_stay_one_variable_and_equal_the_dense_joint_ekf(small_drive):
    """With the dataset's last sightings, a landmark seen again after a gap is never re-initialised
    (as in the smoother); marginalising each one after its last sighting is exact, so the filter is
    the joint EKF that keeps every landmark, at the cost of the landmarks between first and last sighting."""
    data = small_drive
    retired = run(data, retire_after=3)
    assert retired.stats["landmarks_reinitialised"] > 10  # the drive has landmarks seen again after gaps
    config = EKFConfig()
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
    np.testing.assert_allclose(est.landmarks[np.searchsorted(est.landmark_ids, open_ids)],
                               reference.m[[reference.slot[i] for i in open_ids]], atol=1e-8)
    ids = data.observations.landmark_ids
    np.minimum.at(first, ids, data.observations.frames_of_rows())
    open_at = [np.count_nonzero((first <= k) & (last > k)) for k in range(data.num_frames)]
    assert np.all(est.per_frame["state_dim"] <= 6 + 3 * np.array(open_at))


@pytest.fixture(scope="module")
def rigid_noise_free_drive():
    """The noise-free drive with the KITTI extrinsic's rotation made orthonormal (as given it is off by
    1.4e-7, so projection and triangulation disagree by ~3e-5 px and the truth is not a fixed point)."""
    cam = synthetic.kitti_camera()
    U, _, Vt = np.linalg.svd(cam.cam_T_imu[:3, :3])
    cam_T_imu = cam.cam_T_imu.copy()
    cam_T_imu[:3, :3] = U @ Vt
    cfg = synthetic.preset("small", pixel_sigma=0.0, velocity_noise_density=(0.0,) * 6, velocity_bias=(0.0,) * 6)
    with mock.patch.object(synthetic, "kitti_camera", lambda: replace(cam, cam_T_imu=cam_T_imu)):
        return synthetic.generate(cfg, name="noise-free-rigid")


def test_noise_free_drive_stays_on_the_truth(rigid_noise_free_drive):
    data = rigid_noise_free_drive
    noise = NoiseModel(process_noise=(1e-10,) * 6, pixel_sigma=1e-3, prior_sigma=(1e-9,) * 6)
    est = run(data, noise)
    gt = data.gt_world_T_imu
    assert np.abs(est.world_T_imu[:, :3, 3] - gt[:, :3, 3]).max() < 1e-9
    assert np.abs(est.world_T_imu[:, :3, :3] - gt[:, :3, :3]).max() < 1e-9
    assert np.abs(est.landmarks - data.gt_landmarks[est.landmark_ids]).max() < 1e-9
    s = est.stats
    assert s["observations_used"] == data.observations.count - s["landmarks_initialised"] - s["landmarks_reinitialised"]
    assert s["numerical_failures"] == 0


def frame(k, ids, pixels, u=np.zeros(6), tau=0.1):
    return Frame(k, 0.1 * k, tau if k else 0.0, np.asarray(u, float), np.asarray(ids), np.asarray(pixels, float))


def test_invalid_first_sightings_never_enter_the_state():
    """Negative disparity (a point behind the camera), zero disparity: not initialised, retried later."""
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-2.0, 0.3, 15.0], [0.5, -0.2, 8.0]]))
    behind, zero = z[0].copy(), z[1].copy()
    behind[2] = behind[0] + 20.0  # uR right of uL
    zero[2] = zero[0]
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig())
    ekf.process(frame(0, [0, 1, 2], [behind, zero, z[2]]))
    assert ekf.result().landmark_ids.tolist() == [2]
    assert len(ekf.P) == 6 + 3
    ekf.process(frame(1, [0, 1, 2], [z[0], zero, z[2]]))  # landmark 0 now valid: initialised
    est = ekf.result()
    assert est.landmark_ids.tolist() == [0, 2]
    assert est.per_frame["state_dim"].tolist() == [9, 12]
    assert est.stats["gated_disparity_depth"] == 3
    assert est.stats["landmarks_initialised"] == 2


def test_landmark_predicted_behind_the_camera_is_not_used():
    q = np.array([[0.0, 0.0, 6.0], [3.0, 0.0, 30.0]])
    z = camera.project_camera(q)
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig(chi2_probability=None))
    ekf.process(frame(0, [0, 1], z))
    ekf.process(frame(1, [0, 1], z, u=[100.0, 0, 0, 0, 0, 0]))  # 10 m forward: landmark 0 is behind
    est = ekf.result()
    assert est.stats["behind_camera"] == 1
    assert est.stats["observations_used"] == 1  # landmark 1 only
    assert est.per_frame["nis_dof"].tolist() == [0, 4]
    assert np.all(np.isfinite(ekf.P)) and np.linalg.eigvalsh(ekf.P).min() > 0


def test_retired_landmark_seen_again_is_reinitialised():
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 12.0]]))
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig(retire_after=2))
    ekf.process(frame(0, [0, 1], z))
    for k in (1, 2, 3):
        ekf.process(frame(k, [1], z[1:]))
    assert len(ekf.P) == 6 + 3  # landmark 0 marginalised
    ekf.process(frame(4, [0, 1], z))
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
    anis = slam.per_frame["nis"].sum() / slam.per_frame["nis_dof"].sum()
    assert 0.8 < anis < 1.25  # consistent with the synthetic noise
    s = slam.stats
    assert all(isinstance(v, int) for v in s.values())
    assert s["observations"] == (s["observations_used"] + s["gated_disparity_depth"] + s["gated_chi2"]
                                 + s["behind_camera"] + s["landmarks_initialised"] + s["landmarks_reinitialised"])
    assert len(slam.landmark_ids) == s["landmarks_initialised"]
    assert slam.pose_cov.shape == (small_drive.num_frames, 6, 6)
    assert all(len(v) == small_drive.num_frames for v in slam.per_frame.values())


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


def test_landmark_initial_covariance():
    """Triangulation: ``G R G^T + Hx Sigma Hx^T`` and cross-covariance ``Hx Sigma``; constant: ``var I``, uncorrelated."""
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 12.0]]))
    noise = NoiseModel()
    tri = EKF(camera, np.eye(4), noise, EKFConfig())
    tri.process(frame(0, [0, 1], z))
    _, pixel_cov, Hx = camera.triangulate(np.eye(4), z, noise.pixel_sigma**2)
    Sigma = noise.prior_covariance
    assert np.allclose(tri.P[6:9, :6], Hx[0] @ Sigma, rtol=1e-12, atol=1e-15)
    assert np.allclose(tri.P[6:9, 6:9], pixel_cov[0] + Hx[0] @ Sigma @ Hx[0].T, rtol=1e-12)
    assert np.allclose(tri.P[6:9, 9:12], Hx[0] @ Sigma @ Hx[1].T, rtol=1e-12, atol=1e-15)

    const = EKF(camera, np.eye(4), noise, EKFConfig(landmark_init="constant", landmark_init_var=5e-3))
    const.process(frame(0, [0, 1], z))
    assert np.array_equal(const.P[6:, 6:], 5e-3 * np.eye(6)) and not const.P[6:, :6].any()
    with pytest.raises(ValueError):
        EKFConfig(landmark_init="prior")


def test_constant_landmark_prior_is_cartesian_under_the_invariant_error():
    """Far from the origin, ``var I`` on ``rho_j`` would be ``var I + m^ Sigma_phi m^T`` in Cartesian terms."""
    T0 = se3.exp(np.array([400.0, -300.0, 5.0, 0.01, 0.02, 1.2]))
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [-1.0, 0.2, 12.0]]))
    ekf = EKF(camera, T0, NoiseModel(), EKFConfig(landmark_init="constant", landmark_init_var=5e-3, linearisation="invariant"))
    ekf.process(frame(0, [0, 1], z))
    assert np.allclose(ekf.result().landmark_cov, 5e-3 * np.eye(3), rtol=0, atol=1e-12)
    # uncorrelated with the pose: dm = rho_j - m^ phi has zero cross-covariance with xi_pose
    J = np.hstack([np.zeros((3, 3)), -se3.skew(ekf._mean[0]), np.eye(3)])
    assert np.abs(J @ ekf.P[np.r_[0:6, 6:9]][:, :6]).max() < 1e-12


# --- consistent linearisations: first-estimates Jacobians and the invariant error ----------------

CONSISTENT = ("fej", "invariant")


def initial_nullspace(linearisation: str, world_T_imu0: np.ndarray) -> np.ndarray:
    """The global-transform directions in the filter's pose coordinates: ``Ad(mu_0^-1)`` for the right
    error, ``I`` for the left (invariant) error."""
    return np.eye(6) if linearisation == "invariant" else se3.adjoint(se3.inverse(world_T_imu0))


def final_nullspace(ekf: EKF) -> np.ndarray:
    """``N`` at the end of a run: FEJ ``[Ad(mu^-1); [I, -m_first^]]``, invariant ``[I_6; [I, 0]]``, per active landmark."""
    n = len(ekf._active)
    if ekf.config.linearisation == "invariant":
        return np.vstack([np.eye(6), *np.broadcast_to(np.eye(3, 6), (n, 3, 6))])
    return np.vstack([se3.adjoint(se3.inverse(ekf.mu)), *se3.odot(ekf._first[ekf._active])[:, :3]])


def nullspace_violations(data, linearisation: str) -> np.ndarray:
    """``max |H N| / (max |H_pose| max |N|)`` per update, ``N`` the unobservable global-transform directions
    carried through the filter's own linear maps: ``N <- diag(A, I) N`` at every pose transform,
    ``N <- [N; Hx N_pose]`` at every augmentation (no retirement, so no rows are dropped)."""
    ekf = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), EKFConfig(linearisation=linearisation, retire_after=None))
    N, out = [initial_nullspace(linearisation, data.initial_world_T_imu)], []
    transform_pose, augment, joint_update = upd.transform_pose, upd.augment, upd.joint_update

    def spy_transform(P, A):
        N[0][:6] = A @ N[0][:6]
        return transform_pose(P, A)

    def spy_augment(P, Hx, pixel_cov):
        N[0] = np.vstack([N[0], Hx.reshape(-1, 6) @ N[0][:6]])
        return augment(P, Hx, pixel_cov)

    def spy_update(P, H_pose, H_landmark, rows, *args):
        HN = upd.jacobian_product(N[0], H_pose, H_landmark, rows)
        out.append(np.abs(HN).max() / (np.abs(H_pose).max() * np.abs(N[0]).max()))
        return joint_update(P, H_pose, H_landmark, rows, *args)

    with mock.patch.multiple(upd, transform_pose=spy_transform, augment=spy_augment, joint_update=spy_update):
        for f in frames(data):
            ekf.process(f)
    return np.array(out)


@pytest.mark.parametrize("linearisation", CONSISTENT)
def test_consistent_linearisations_keep_the_global_transform_in_the_nullspace(small_drive, linearisation):
    """FEJ (Huang et al. 2010) and the invariant error: the stacked Jacobians of every frame annihilate the
    propagated nullspace; the standard EKF's do not, which is how it gains information on the
    unobservable global transform."""
    data = small_drive.select(max_frames=12)
    consistent, standard = nullspace_violations(data, linearisation), nullspace_violations(data, "standard")
    assert len(consistent) == len(standard) == data.num_frames - 1  # every frame after the first updates
    assert consistent.max() < 1e-12
    assert standard[1:].min() > 1e-4  # frame 1 still linearises at the first estimates


@pytest.mark.parametrize("linearisation", CONSISTENT)
def test_estimates_do_not_depend_on_the_prior_along_the_nullspace(small_drive, linearisation):
    """Adding ``c N_0 N_0^T`` to the prior leaves the estimates unchanged and adds ``c N N^T`` to the
    posterior: the data carry no information on the global transform. The standard EKF's estimates
    move (it takes information from the data where there is none)."""
    data = small_drive.select(max_frames=20)
    c = 1e-4

    def pair(lin):
        base = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), EKFConfig(linearisation=lin))
        wide = EKF(data.camera, data.initial_world_T_imu, NoiseModel(), EKFConfig(linearisation=lin))
        N0 = initial_nullspace(lin, data.initial_world_T_imu)
        wide.P = wide.P + c * N0 @ N0.T
        for f in frames(data):
            base.process(f)
            wide.process(f)
        return base, wide

    base, wide = pair(linearisation)
    assert np.abs(wide.mu - base.mu).max() < 1e-9 and np.abs(wide._mean - base._mean).max() < 1e-9
    N = final_nullspace(base)
    assert np.abs(wide.P - base.P - c * N @ N.T).max() < 1e-5 * c
    base, wide = pair("standard")
    assert np.abs(wide.mu[:3, 3] - base.mu[:3, 3]).max() > 1e-4


@pytest.mark.parametrize("linearisation", CONSISTENT)
def test_consistent_linearisations_on_the_noise_free_drive_stay_on_the_truth(rigid_noise_free_drive, linearisation):
    data = rigid_noise_free_drive
    noise = NoiseModel(process_noise=(1e-10,) * 6, pixel_sigma=1e-3, prior_sigma=(1e-9,) * 6)
    est, standard = run(data, noise, linearisation=linearisation), run(data, noise)
    assert np.abs(est.world_T_imu - data.gt_world_T_imu).max() < 1e-9
    assert np.abs(est.landmarks - data.gt_landmarks[est.landmark_ids]).max() < 1e-9
    assert np.abs(est.world_T_imu - standard.world_T_imu).max() < 1e-9
    assert est.stats == standard.stats


@pytest.mark.parametrize("linearisation", CONSISTENT)
def test_linearisation_applies_to_slam_only(small_drive, linearisation):
    data = small_drive.select(max_frames=30)
    for mode in ("mapping", "deadreckon"):
        a, b = run(data, mode=mode), run(data, mode=mode, linearisation=linearisation)
        assert np.array_equal(a.world_T_imu, b.world_T_imu) and np.array_equal(a.landmarks, b.landmarks)
    with pytest.raises(ValueError):
        EKFConfig(linearisation="iterated")


# --- the invariant error on SE_{K+1}(3), against a matrix-exponential series -----------------------


def group_element(T, m):
    """``X = [[R, p, m_1 .. m_K], [0, I]]`` in SE_{K+1}(3)."""
    X = np.eye(4 + len(m))
    X[:3, :3], X[:3, 3], X[:3, 4:] = T[:3, :3], T[:3, 3], np.asarray(m).T
    return X


def split(X):
    T = np.eye(4)
    T[:3, :4] = X[:3, :4]
    return T, X[:3, 4:].T


def algebra(xi, K):
    """``xi^`` for ``xi = [rho_p; phi; rho_1 .. rho_K]``."""
    A = np.zeros((4 + K, 4 + K))
    A[:3, :3], A[:3, 3] = se3.skew(xi[3:6]), xi[:3]
    A[:3, 4:] = xi[6:].reshape(K, 3).T
    return A


def left_perturbed(T, m, xi):
    return split(expm(algebra(xi, len(m))) @ group_element(T, m))


def random_state(rng, K=3):
    T = se3.exp(np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 0.3, 3)]))
    s = np.column_stack([rng.uniform(-4, 4, K), rng.uniform(-2, 2, K), rng.uniform(6, 25, K)])  # ahead, optical frame
    m = se3.transform_points(T @ camera.imu_T_cam, s)
    return T, m


def test_invariant_measurement_jacobians_match_numeric_left_perturbations():
    rng = np.random.default_rng(3)
    T, m = random_state(rng)
    z, H_pose, H_landmark = invariant.jacobians(camera, T, m)
    assert np.allclose(z, camera.project(T, m), atol=1e-9)
    K, eps = len(m), 1e-6
    for j in range(K):
        numeric = np.zeros((4, 6 + 3 * K))
        for i in range(6 + 3 * K):
            d = np.zeros(6 + 3 * K)
            d[i] = eps
            numeric[:, i] = (camera.project(*left_perturbed(T, m, d))[j] - camera.project(*left_perturbed(T, m, -d))[j]) / (2 * eps)
        expected = np.zeros_like(numeric)
        expected[:, :6], expected[:, 6 + 3 * j : 9 + 3 * j] = H_pose[j], H_landmark[j]
        assert np.allclose(numeric, expected, atol=1e-4 * np.abs(expected).max())
    assert not H_pose[:, :, 3:].any()  # no rotation column: why N is constant


def test_invariant_noise_jacobian_and_correction_match_the_group():
    rng = np.random.default_rng(4)
    T, m = random_state(rng)
    K, X_hat, eps = len(m), group_element(T, m), 1e-6
    G = invariant.noise_jacobian(T, m)
    for i in range(6):  # body-frame pose noise T exp(w^), landmarks fixed: error E = X X_hat^-1 - I ~ (G w)^
        w = np.zeros(6)
        w[i] = eps
        E = [group_element(T @ se3.exp(s * w), m) @ np.linalg.inv(X_hat) - np.eye(4 + K) for s in (1, -1)]
        dE = (E[0] - E[1]) / (2 * eps)
        numeric = np.concatenate([dE[:3, 3], se3.unskew(dE[:3, :3]), dE[:3, 4:].T.ravel()])
        assert np.allclose(numeric, G[:, i], atol=1e-6)
    dx = np.concatenate([rng.normal(0, 0.1, 6), rng.normal(0, 0.2, 3 * K)])
    T_new, m_new = invariant.correct(T, m, dx)
    T_ref, m_ref = left_perturbed(T, m, dx)
    assert np.allclose(T_new, T_ref, atol=1e-12) and np.allclose(m_new, m_ref, atol=1e-12)


def test_invariant_landmark_covariances_are_the_cartesian_ones():
    """``Cov(m_j)`` from the joint covariance of ``(xi_pose, rho_j)`` by the numeric Jacobian of ``m(xi)``."""
    rng = np.random.default_rng(5)
    T, m = random_state(rng)
    K = len(m)
    B = rng.normal(size=(6 + 3 * K, 6 + 3 * K))
    P = B @ B.T
    rows = upd.landmark_rows(np.arange(K))
    out = invariant.landmark_covariances(P, rows, m)
    eps = 1e-6
    J = np.zeros((K, 3, 6 + 3 * K))
    for i in range(6 + 3 * K):
        d = np.zeros(6 + 3 * K)
        d[i] = eps
        J[:, :, i] = (left_perturbed(T, m, d)[1] - left_perturbed(T, m, -d)[1]) / (2 * eps)
    assert np.allclose(out, J @ P @ J.transpose(0, 2, 1), rtol=1e-6)


def test_invariant_outputs_equal_the_standard_filter_where_both_are_exact():
    """Prediction only, then a first sighting: both are exact linear maps of one Gaussian, so the right-
    perturbation pose covariance and the landmarks' Cartesian covariances must agree."""
    rng = np.random.default_rng(6)
    noise = NoiseModel()
    T0 = se3.exp(np.array([1.0, -2.0, 0.3, 0.05, -0.02, 0.8]))
    filters_ = {lin: EKF(camera, T0, noise, EKFConfig(linearisation=lin)) for lin in ("standard", "invariant")}
    for k in range(25):
        f = frame(k, [], np.zeros((0, 4)), u=np.concatenate([rng.normal(8, 1, 1), rng.normal(0, 0.3, 5)]))
        for ekf in filters_.values():
            ekf.process(f)
    mu = filters_["standard"].mu
    z = camera.project(mu, se3.transform_points(mu @ camera.imu_T_cam, np.array([[1.0, 0.5, 10.0], [-2.0, 0.2, 14.0]])))
    for ekf in filters_.values():
        ekf.process(frame(25, [0, 1], z))
    std, inv = (filters_[lin].result() for lin in ("standard", "invariant"))
    assert np.allclose(inv.world_T_imu, std.world_T_imu, atol=1e-12)
    assert np.allclose(inv.pose_cov, std.pose_cov, rtol=1e-9, atol=1e-15)
    assert np.allclose(inv.landmarks, std.landmarks, atol=1e-12)
    assert np.allclose(inv.landmark_cov, std.landmark_cov, rtol=1e-9, atol=1e-15)


# --- delayed initialisation (NoiseModel.init_max_depth) ---------------------------------------------


def test_delayed_initialisation_waits_for_the_sighting_after_a_near_one():
    from vislam.core.estimation import DelayedInitialisation

    rule = DelayedInitialisation(camera, init_max_depth=20.0)
    at = lambda depth: camera.project_camera(np.array([[1.0, 0.5, depth]]))  # noqa: E731
    assert not rule.ready([7], at(50.0))[0] and not rule.ready([7], at(25.0))[0]
    assert not rule.ready([7], at(18.0))[0]  # eligible from now on, but this sighting was picked by the test
    assert rule.ready([7], at(21.0))[0]  # the next one initialises, whatever its depth
    assert rule.ready([3], at(80.0)).tolist() == [False] and rule.ready([3, 7], np.vstack([at(80.0), at(5.0)])).tolist() == [False, True]
    assert DelayedInitialisation(camera, None).ready([1, 2], np.vstack([at(90.0), at(90.0)])).all()
    with pytest.raises(ValueError):
        NoiseModel(init_max_depth=0.0)


def test_delayed_initialisation_removes_the_selection_bias():
    """Sightings of a point at 20 m, 1 px noise: the first to triangulate within 20 m is biased near; the next is not."""
    from vislam.core.estimation import DelayedInitialisation

    rng = np.random.default_rng(0)
    truth = camera.project_camera(np.array([0.5, 0.2, 20.0]))
    picked, used = [], []
    for lid in range(3000):
        rule = DelayedInitialisation(camera, init_max_depth=20.0)
        chosen = None
        for _ in range(50):
            z = truth + rng.normal(size=4)
            if chosen is None and camera.depth(z) <= 20.0:
                chosen = camera.depth(z)
            if rule.ready([lid], z[None])[0]:
                used.append(camera.depth(z))
                break
        picked.append(chosen)
    picked, used = np.array(picked), np.array(used)
    se = 20.0 * np.sqrt(2.0) / (camera.fsu * camera.baseline / 20.0)  # depth sigma of one sighting
    assert np.mean(picked) < 20.0 - 0.5 * se  # the first passing sighting is biased near
    assert abs(np.median(used) - 20.0) < 0.1 * se  # the next one is not (median: depth = fb/d is skewed)


def test_a_landmark_seen_twice_in_a_frame_uses_its_first_valid_row():
    z = camera.project_camera(np.array([[1.0, 0.5, 10.0], [1.0, 0.5, 12.0], [-1.0, 0.2, 8.0]]))
    bad = z[0].copy()
    bad[2] = bad[0] + 3.0  # negative disparity
    ekf = EKF(camera, np.eye(4), NoiseModel(), EKFConfig())
    ekf.process(frame(0, [5, 5, 5, 6], np.vstack([bad, z[0], z[1], z[2]])))
    assert ekf._active.tolist() == [5, 6] and len(ekf.P) == 12  # initialised once
    assert np.allclose(ekf._mean[5], camera.triangulate(np.eye(4), z[:1], 1.0)[0][0])
    assert ekf.stats["duplicate_observations"] == 1 and ekf.stats["gated_disparity_depth"] == 1


def test_a_retired_landmark_waits_for_a_near_sighting_again():
    """Landmark 3 is retired after frame 1 and seen again far, then near, then at 40 m: it re-enters then.
    Landmark 9, seen at 10 m in every frame, keeps the frames observed (retirement runs with updates)."""
    noise = NoiseModel(init_max_depth=20.0)
    ekf = EKF(camera, np.eye(4), noise, EKFConfig(retire_after=2))
    at = lambda depth, x=0.5: camera.project_camera(np.array([[x, 0.2, depth]]))  # noqa: E731
    sightings = [15.0, 15.0, None, None, None, 50.0, 15.0, 40.0]
    for k, depth in enumerate(sightings):
        ids, z = ([9], at(10.0, -1.0)) if depth is None else ([3, 9], np.vstack([at(depth), at(10.0, -1.0)]))
        ekf.process(frame(k, ids, z))
        if k == 1:
            assert ekf._status[3] == 1  # initialised from the sighting after the near one
    s = ekf.stats
    assert s["landmarks_initialised"] == 2 and s["landmarks_retired"] == 1 and s["landmarks_reinitialised"] == 1
    assert s["sightings_before_initialisation"] == 4  # frame 0 of both; 3 at frames 5 (far) and 6 (near)
    assert np.isclose(camera.world_to_camera(ekf.mu, ekf._mean[3])[2], 40.0, rtol=0.05)  # re-initialised at frame 7
