"""Our ATE/RPE against evo's on the same input, and alignment invariances."""

import numpy as np
import pytest
from vislam.bench import metrics
from vislam.core import se3

rng = np.random.default_rng(11)


def trajectories(n=200):
    xi = np.column_stack([np.full(n, 1.0), 0.05 * rng.normal(size=(n, 2)), 0.01 * rng.normal(size=(n, 2)),
                          0.05 + 0.02 * rng.normal(size=n)])
    ref = np.empty((n, 4, 4))
    ref[0] = np.eye(4)
    for k in range(1, n):
        ref[k] = ref[k - 1] @ se3.exp(xi[k])
    est = ref @ se3.exp(rng.normal(size=(n, 6)) * [0.3, 0.3, 0.1, 0.01, 0.01, 0.02])
    return est, ref


def test_alignment_undoes_a_rigid_motion():
    est, ref = trajectories()
    G = se3.exp(np.array([5.0, -3.0, 1.0, 0.0, 0.0, 0.7]))  # a yaw-only motion: both alignments recover it
    assert np.isclose(metrics.ate(G @ est, ref, "se3"), metrics.ate(est, ref, "se3"))
    assert np.isclose(metrics.ate(G @ est, ref, "4dof"), metrics.ate(est, ref, "4dof"))
    assert metrics.ate(ref, ref, "se3") < 1e-12
    # SE(3) alignment can only do better than the 4-DoF one
    assert metrics.ate(est, ref, "se3") <= metrics.ate(est, ref, "4dof") + 1e-12


def test_ate_and_rpe_equal_evo():
    evo_traj = pytest.importorskip("evo.core.trajectory")
    evo_metrics = pytest.importorskip("evo.core.metrics")
    est, ref = trajectories()
    t = np.arange(len(est)) * 0.1
    traj_ref = evo_traj.PoseTrajectory3D(poses_se3=list(ref), timestamps=t)
    traj_est = evo_traj.PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    traj_est.align(traj_ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert abs(metrics.ate(est, ref, "se3") - ape.get_statistic(evo_metrics.StatisticsType.rmse)) < 1e-9

    delta = 10.0
    traj_est = evo_traj.PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=delta,
                          delta_unit=evo_metrics.Unit.meters, all_pairs=False, pairs_from_reference=True)
    rpe.process_data((traj_ref, traj_est))
    assert abs(metrics.rpe(est, ref, delta) - rpe.get_statistic(evo_metrics.StatisticsType.rmse)) < 1e-9


def test_rotation_errors_vectorised():
    R = se3.so3_exp(rng.normal(size=(5, 3)))
    d = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    R2 = R @ se3.so3_exp(d[:, None] * np.array([0, 0, 1.0]))
    assert np.allclose(metrics.rotation_errors(R, R2), d)


def test_d2_is_chi_square():
    n = 4000
    P = np.diag([0.04, 0.01, 0.01, 1e-4, 1e-4, 4e-4])
    ref = np.tile(se3.exp(np.array([1.0, 2, 3, 0.1, 0.2, 0.3])), (n, 1, 1))
    est = ref @ se3.exp(rng.multivariate_normal(np.zeros(6), P, size=n))
    d2 = metrics.pose_d2(est, np.tile(P, (n, 1, 1)), ref)
    assert abs(d2.mean() - 6.0) < 0.3



def test_4dof_ate_is_the_best_yaw_and_translation():
    """The closed-form position + yaw alignment against a brute-force search over yaw (for each yaw the
    best translation is the mean difference), on a trajectory with pitch and roll the alignment must
    not use."""
    rng = np.random.default_rng(0)
    ref = np.tile(np.eye(4), (60, 1, 1))
    ref[:, :3, 3] = np.cumsum(rng.normal(size=(60, 3)) * [1.0, 0.6, 0.2], axis=0)
    G = se3.exp(np.array([3.0, -1.0, 0.5, 0.02, -0.03, 0.7]))  # a yaw of ~0.7 rad plus some tilt
    est = G @ ref
    est[:, :3, 3] += rng.normal(scale=0.3, size=(60, 3))

    def rmse_at(yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        p = est[:, :3, 3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        d = ref[:, :3, 3] - p
        return np.sqrt(np.mean(np.sum((d - d.mean(0)) ** 2, axis=1)))

    grid = np.linspace(-np.pi, np.pi, 20001)
    best = grid[np.argmin([rmse_at(y) for y in grid])]
    fine = np.linspace(best - 1e-3, best + 1e-3, 2001)
    assert abs(metrics.ate(est, ref, "4dof") - min(rmse_at(y) for y in fine)) < 1e-7
    assert metrics.ate(est, ref, "se3") < metrics.ate(est, ref, "4dof")  # the tilt is left for 4-DoF


def test_scaling_compares_the_first_and_last_tenth():
    from vislam.bench.runner import scaling

    seconds = np.r_[np.full(10, 0.01), np.full(80, 0.02), np.full(10, 0.03)]
    rss = np.linspace(100.0, 199.0, 100)
    g = scaling(seconds, rss)
    assert np.isclose(g["frame_ms_first_tenth"], 10.0) and np.isclose(g["frame_ms_last_tenth"], 30.0)
    assert np.isclose(g["time_growth"], 3.0)
    assert np.isclose(g["rss_growth_mb"], np.mean(rss[-10:]) - np.mean(rss[:10]))
    assert "rss_mb_first_tenth" not in scaling(seconds, None)
