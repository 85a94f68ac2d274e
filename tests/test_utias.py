"""The upstream layout (`vislam.core.datasets.utias`, CRV 2015 ``*_sync_KLT.mat``): the small synthetic
drive written in it independently of the loader (scipy's ``savemat``), bad input, the real drives."""

import dataclasses

import numpy as np
import pytest
from helpers import dense, real_file
from scipy import io
from vislam.bench import config, metrics, runner
from vislam.bench.cli import main
from vislam.core import datasets
from vislam.core.datasets import DatasetError
from vislam.core.estimation import NoiseModel
from vislam.core.se3 import so3_log
from vislam.smoothers import calibration

EXTRA = 7  # the upstream velocities and truth run past the tracked frames


def upstream_arrays(ds, truth=True):
    """The upstream layout of a dataset with truth: frames first, velocities and truth longer than ``t``."""
    T = ds.num_frames
    pad = lambda a: np.hstack([a, np.repeat(a[:, -1:], EXTRA, axis=1)])  # noqa: E731
    cam = ds.camera
    world_T_imu = np.linalg.inv(ds.gt_world_T_imu[0]) @ ds.gt_world_T_imu  # relative to the first frame
    arrays = {
        "y_k_j": np.transpose(dense(ds), (0, 2, 1)), "t": ds.timestamps[None, :].copy(),
        "v_vk_vk_i": pad(ds.velocities[:, :3].T), "w_vk_vk_i": pad(ds.velocities[:, 3:].T),
        "fu": np.array([[cam.fsu]]), "fv": np.array([[cam.fsv]]), "cu": np.array([[cam.cu]]), "cv": np.array([[cam.cv]]),
        "b": np.array([[cam.baseline]]), "C_c_v": cam.cam_T_imu[:3, :3],
        "rho_v_c_v": cam.imu_T_cam[:3, 3:],  # the camera's position in the vehicle frame
    }
    if truth:
        arrays["r_i_vk_i"] = pad(world_T_imu[:, :3, 3].T)
        arrays["theta_vk_i"] = pad(np.array([so3_log(R) for R in world_T_imu[:, :3, :3]]).T)
    assert T == arrays["y_k_j"].shape[1]
    return arrays


def test_the_small_drive_round_trips_through_the_upstream_layout(tmp_path, small_drive):
    path = tmp_path / "drive_sync_KLT.mat"
    io.savemat(path, upstream_arrays(small_drive))
    ds = datasets.load(path)
    assert ds.release == datasets.utias.RELEASE and ds.num_frames == small_drive.num_frames
    assert np.array_equal(ds.observations.landmark_ids, small_drive.observations.landmark_ids)
    np.testing.assert_allclose(ds.observations.pixels, small_drive.observations.pixels)
    np.testing.assert_allclose(ds.velocities, small_drive.velocities)
    np.testing.assert_allclose(ds.camera.cam_T_imu, small_drive.camera.cam_T_imu, atol=1e-6)
    relative = np.linalg.inv(small_drive.gt_world_T_imu[0]) @ small_drive.gt_world_T_imu
    np.testing.assert_allclose(ds.gt_world_T_imu, relative, atol=1e-9)
    assert "in the data file" in ds.truth
    io.savemat(path, upstream_arrays(small_drive, truth=False))  # a file without the truth loads too
    assert datasets.load(path).gt_world_T_imu is None


@pytest.mark.parametrize("change, message", [
    ("nan velocity", "NaN"),
    ("short velocity", "fewer than the"),
    ("frames last", "expected .4, T, M."),
    ("repeated time", "strictly increasing"),
    ("no baseline", r"lacks key\(s\) b"),
    ("bent extrinsic", "not a rigid transform"),
])
def test_bad_upstream_files_are_one_line_errors(tmp_path, small_drive, change, message):
    arrays = upstream_arrays(small_drive)
    if change == "nan velocity":
        arrays["v_vk_vk_i"][1, 3] = np.nan
    elif change == "short velocity":
        arrays["w_vk_vk_i"] = arrays["w_vk_vk_i"][:, :10]
    elif change == "frames last":
        arrays["y_k_j"] = arrays["y_k_j"][:3]
    elif change == "repeated time":
        arrays["t"][0, 5] = arrays["t"][0, 4]
    elif change == "no baseline":
        del arrays["b"]
    elif change == "bent extrinsic":
        arrays["C_c_v"] = 1.1 * arrays["C_c_v"]
    path = tmp_path / "bad.mat"
    io.savemat(path, arrays)
    with pytest.raises(DatasetError, match=message) as info:
        datasets.load(path)
    assert "\n" not in str(info.value)


def test_a_file_that_is_not_matlab_is_one_line_exit_2(tmp_path, capsys):
    path = tmp_path / "notes.mat"
    path.write_text("hello")
    assert main(["datasets", "--check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "not a readable MATLAB v5 file" in err and err.count("\n") == 1


def test_armse_is_the_mean_of_per_frame_rms_without_alignment():
    """``mean_k sqrt(mean_xyz e_k^2)`` on a handmade error: unlike the ATE, a rotation of the whole
    trajectory counts."""
    ref = np.tile(np.eye(4), (3, 1, 1))
    est = ref.copy()
    est[:, :3, 3] = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [1.0, 2.0, 2.0]]
    assert metrics.armse(est, ref) == pytest.approx((0.0 + np.sqrt(3.0) + np.sqrt(3.0)) / 3)


UPSTREAM = {  # file: (frames, landmarks, frames the paper scores, its IMU-only ARMSE) from ../shared/data/README.md
    "2011_09_26_drive_0001_sync_KLT.mat": (108, 707, 98, 0.689),
    "2011_09_26_drive_0036_sync_KLT.mat": (250, 1183, 240, 0.527),
    "2011_09_26_drive_0095_sync_KLT.mat": (150, 902, 140, 1.050),
}


@pytest.mark.parametrize("name", sorted(UPSTREAM))
def test_the_upstream_drives_load_with_their_truth(name, capsys):
    path = real_file(f"utias/{name}")
    ds = datasets.load(path)
    frames, landmarks, scored, imu_only = UPSTREAM[name]
    assert (ds.num_frames, ds.num_landmarks) == (frames, landmarks) and ds.gt_world_T_imu is not None
    np.testing.assert_allclose(ds.gt_world_T_imu[0], np.eye(4), atol=1e-12)  # the truth starts at the first frame
    assert np.median(np.abs(ds.observations.pixels[:, 1] - ds.observations.pixels[:, 3])) < 1.0  # rectified
    # The truth's rotation is world_R_vehicle (../shared/data/README.md): its rate in the body, log(R_k^T R_k+1) / dt,
    # follows the gyro at least twice as closely as the inverse reading's (measured: 2.4-3.7x).
    def gyro_misfit(R):
        rate = np.array([so3_log(a.T @ b) for a, b in zip(R[:-1], R[1:])]) / np.diff(ds.timestamps)[:, None]
        return np.median(np.abs(rate - ds.velocities[:-1, 3:]))

    R = ds.gt_world_T_imu[:, :3, :3]
    assert 2 * gyro_misfit(R) < gyro_misfit(np.swapaxes(R, 1, 2))
    # Velocities in their units, frame and columns: dead reckoning over the frames the paper scores is
    # within 10% of its IMU-only ARMSE (its own integration differs a little from ours).
    dead = runner.run(ds, "deadreckon", config.resolve(), progress=False).estimate.world_T_imu
    assert metrics.armse(dead[:scored], ds.gt_world_T_imu[:scored]) == pytest.approx(imu_only, rel=0.1)
    assert main(["datasets", "--check", str(path)]) == 0
    assert "extrinsic agrees with the gyro" in capsys.readouterr().out
    # The left camera sits where KITTI's own calibration (calib_imu_to_velo, calib_velo_to_cam of
    # 2011_09_26) puts it: 1.08 m ahead of the GPS/INS unit, 0.32 m right of it and 0.72 m above it.
    np.testing.assert_allclose(ds.camera.imu_T_cam[:3, 3], [1.08, -0.32, 0.72], atol=0.03)


def test_the_upstream_lever_arm_is_the_one_the_vision_agrees_with():
    """``rho_v_c_v`` read as the camera's position in the vehicle frame against the course files' reading
    (the same numbers as ``cam_T_imu``'s translation; utias.py's docstring). A lever arm ``d`` off moves the
    camera by ``w x d`` more than the velocities say, so only turns tell the readings apart: on 0036
    (84 degrees of net yaw; the other two drives turn by under 20) each step's vision-only translation
    (the windows of `select_right_sigma_ratio`, default noise, uR's sigma x10 in tracked sightings) is
    compared with the velocities', and the mean squared error, paired over the same 244 steps, must be
    smaller with the loader's reading by more than 2 standard errors of the paired difference (measured:
    39.4 against 44.6 cm^2, 2.2 standard errors)."""
    ds = datasets.load(real_file("utias/2011_09_26_drive_0036_sync_KLT.mat"))
    cam_T_imu = ds.camera.cam_T_imu.copy()
    cam_T_imu[:3, 3] = ds.camera.imu_T_cam[:3, 3]
    other = dataclasses.replace(ds, camera=dataclasses.replace(ds.camera, cam_T_imu=cam_T_imu))
    noise, cfg = NoiseModel(), calibration.CalibrationConfig()

    def squared_errors(dataset):
        return calibration.step_squared_errors(calibration._windows(dataset, noise, cfg.window), noise, cfg, (10.0,))[0]

    diff = squared_errors(other) - squared_errors(ds)
    assert diff.size > 200
    assert diff.mean() > 2 * diff.std(ddof=1) / np.sqrt(diff.size)
