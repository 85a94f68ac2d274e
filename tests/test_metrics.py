"""Our ATE/RPE against evo's on the same input, and alignment invariances."""

import numpy as np
import pytest

from bench import metrics
from core import se3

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

