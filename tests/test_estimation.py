"""Shared estimation rules (`vislam.core.estimation`): delayed initialisation of far landmarks."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import make_frame
from vislam.core import se3
from vislam.core.datasets import synthetic
from vislam.core.estimation import DelayedInitialisation, NoiseModel
from vislam.filters.ekf import EKF, EKFConfig

camera = synthetic.kitti_camera()


# --- delayed initialisation (NoiseModel.init_max_depth) ---------------------------------------------


def test_delayed_initialisation_waits_for_the_sighting_after_a_near_one():

    rule = DelayedInitialisation(camera, NoiseModel(init_max_depth=20.0))
    at = lambda depth: camera.project_camera(np.array([[1.0, 0.5, depth]]))  # noqa: E731
    assert not rule.ready([7], at(50.0))[0] and not rule.ready([7], at(25.0))[0]
    assert not rule.ready([7], at(18.0))[0]  # eligible from now on, but this sighting was picked by the test
    assert rule.ready([7], at(21.0))[0]  # the next one initialises, whatever its depth
    assert rule.ready([3], at(80.0)).tolist() == [False] and rule.ready([3, 7], np.vstack([at(80.0), at(5.0)])).tolist() == [False, True]
    assert DelayedInitialisation(camera, NoiseModel()).ready([1, 2], np.vstack([at(90.0), at(90.0)])).all()
    with pytest.raises(ValueError):
        NoiseModel(init_max_depth=0.0)


def test_delayed_initialisation_removes_the_selection_bias():
    """Sightings of a point at 20 m, 1 px noise: the first to triangulate within 20 m is biased near; the next is not."""

    rng = np.random.default_rng(0)
    truth = camera.project_camera(np.array([0.5, 0.2, 20.0]))
    picked, used = [], []
    for lid in range(3000):
        rule = DelayedInitialisation(camera, NoiseModel(init_max_depth=20.0))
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
    ekf.process(make_frame(0, [5, 5, 5, 6], np.vstack([bad, z[0], z[1], z[2]])))
    assert ekf._active.tolist() == [5, 6] and len(ekf.P) == 12  # initialised once
    assert np.allclose(ekf._mean[5], camera.triangulate(np.eye(4), z[:1], 1.0, unscented=True)[0][0])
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
        ekf.process(make_frame(k, ids, z))
        if k == 1:
            assert ekf._status[3] == 1  # initialised from the sighting after the near one
    s = ekf.stats
    assert s["landmarks_initialised"] == 2 and s["landmarks_retired"] == 1 and s["landmarks_reinitialised"] == 1
    assert s["sightings_before_initialisation"] == 4  # frame 0 of both; 3 at frames 5 (far) and 6 (near)
    assert np.isclose(camera.world_to_camera(ekf.mu, ekf._mean[3])[2], 40.0, rtol=0.05)  # re-initialised at frame 7


# --- delayed initialisation (NoiseModel.init_sightings) ---------------------------------------------


def test_init_sightings_holds_a_landmark_and_starts_it_at_the_point_of_all_its_sightings():
    """Landmark 4 seen from two poses 1 m apart: held at its first sighting; at its second, the pixels
    to triangulate are those of the Gauss-Newton point of both (the true point when they are noise-free,
    and closer to it than the second sighting alone when they are not)."""
    rule = DelayedInitialisation(camera, NoiseModel(init_sightings=2))
    poses = [np.eye(4), se3.exp(np.r_[1.0, 0.0, 0.0, 0.0, 0.0, 0.01])]
    point = np.array([[40.0, 3.0, 1.0]])  # ahead of the IMU (x forward), 40 m out
    clean = [camera.project(T, point)[0] for T in poses]
    assert rule.ready([4], clean[0][None], k=0).tolist() == [False]
    assert rule.ready([4], clean[1][None], k=1).tolist() == [True]
    at, inconsistent = rule.initial_pixels([4], clean[1][None], poses[1], poses.__getitem__)
    np.testing.assert_allclose(at, clean[1][None], atol=1e-9)
    assert inconsistent == 0
    assert rule.ready([4], clean[1][None], k=2).tolist() == [False]  # the sightings were released: it starts again
    rule.forget([4])
    rng = np.random.default_rng(0)
    errors = []
    for lid in range(200):
        z = [c + rng.normal(scale=1.0, size=4) for c in clean]
        rule.ready([lid], z[0][None], k=0)
        assert rule.ready([lid], z[1][None], k=1)[0]
        at = rule.initial_pixels([lid], z[1][None], poses[1], poses.__getitem__)[0]
        both = camera.triangulate(poses[1], at, 1.0)[0][0]
        alone = camera.triangulate(poses[1], z[1][None], 1.0)[0][0]
        errors.append([np.linalg.norm(both - point[0]), np.linalg.norm(alone - point[0])])
    both_rms, alone_rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert both_rms < 0.85 * alone_rms  # two sightings carry ~2x the depth information: rms ~ 1/sqrt(2)
    with pytest.raises(ValueError):
        rule.ready([9], clean[0][None])  # the frame is needed to find the pose later
    # a first sighting 8 px off along the row (a mismatched track) does not fit: the second alone starts it
    rule.ready([300], (clean[0] + [8.0, 0.0, 8.0, 0.0])[None], k=0)
    rule.ready([300], clean[1][None], k=1)
    at, inconsistent = rule.initial_pixels([300], clean[1][None], poses[1], poses.__getitem__)
    assert inconsistent == 1 and np.array_equal(at, clean[1][None])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_init_sightings_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError):
        NoiseModel(init_sightings=bad)


def test_init_sightings_and_init_max_depth_do_not_combine():
    with pytest.raises(ValueError, match="set one"):
        NoiseModel(init_sightings=2, init_max_depth=20.0)
    assert NoiseModel(init_sightings=1, init_max_depth=20.0).init_sightings == 1
