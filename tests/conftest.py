"""Shared fixtures: small synthetic drives with ground truth (the shared oracles are in helpers.py)."""

from __future__ import annotations

from dataclasses import replace
from unittest import mock

import numpy as np
import pytest
from vislam.core.datasets import synthetic


@pytest.fixture(scope="session")
def small_drive():
    """120 frames, ~50 observations per frame, 1 px noise, biased noisy velocities, ground truth."""
    return synthetic.generate(synthetic.preset("small"), name="small")


@pytest.fixture(scope="session")
def noise_free_drive():
    """The small drive without pixel noise, velocity noise or bias: the truth is a fixed point."""
    cfg = synthetic.preset("small", pixel_sigma=0.0, velocity_noise_density=(0.0,) * 6, velocity_bias=(0.0,) * 6)
    return synthetic.generate(cfg, name="noise-free")


@pytest.fixture(scope="session")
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
