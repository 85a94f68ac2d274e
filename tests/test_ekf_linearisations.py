"""The EKF's consistent linearisations: first-estimates Jacobians and the invariant error keep the
global transform unobservable."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from helpers import run
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import NoiseModel, frames
from vislam.filters import ekf_update as upd
from vislam.filters.ekf import EKF, EKFConfig

camera = synthetic.kitti_camera()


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
    ``N <- [N; Hx N_pose]`` at every augmentation (no retirement and no ended tracks, so no rows are dropped)."""
    ekf = EKF(data.camera, data.initial_world_T_imu, NoiseModel(),
              EKFConfig(linearisation=linearisation, retire_after=None, end_failed_tracks=False))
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
    # every frame after the first updates (a frame whose posterior test drops a sighting updates twice)
    assert min(len(consistent), len(standard)) >= data.num_frames - 1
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
    """The truth is the fixed point of the linearised triangulation; the unscented one (the default) starts
    a landmark at the mean its pixel noise admits, a second-order term (~1e-8 relative here) away."""
    data = rigid_noise_free_drive
    noise = NoiseModel(process_noise=(1e-10,) * 6, pixel_sigma=1e-3, prior_sigma=(1e-9,) * 6)
    est = run(data, noise, linearisation=linearisation, landmark_init="triangulation")
    standard = run(data, noise, landmark_init="triangulation")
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
