"""Fault tolerance: each faulty drive runs to the end on both backends (the EKF under every linearisation)
with bounded error, and is counted."""

from dataclasses import replace

import numpy as np
import pytest
from vislam.bench import config, metrics, runner
from vislam.core.datasets import Observations, synthetic
from vislam.filters.ekf import LINEARISATIONS
from vislam.filters.prediction import DeadReckoning

CFG = config.load()
# the EKF under every linearisation, and the smoother
RUNS = [("ekf", replace(CFG, ekf=replace(CFG.ekf, linearisation=lin))) for lin in LINEARISATIONS] + [("isam2", CFG)]


def drive(**overrides):
    return synthetic.generate(synthetic.preset("small", seed=4, **overrides), name="fault")


def keep_rows(ds, mask, pixels=None, landmark_ids=None):
    obs = ds.observations
    frames = obs.frames_of_rows()
    ids = obs.landmark_ids if landmark_ids is None else landmark_ids
    px = obs.pixels if pixels is None else pixels
    return replace(ds, observations=Observations.from_triplets(ds.num_frames, frames[mask], ids[mask], px[mask]))


def outliers(ds, fraction=0.03, seed=0):
    """``fraction`` of the observations replaced by random stereo pixels (as the generator draws them),
    the drive otherwise unchanged (its velocities, so dead reckoning, are the clean drive's)."""
    rng = np.random.default_rng(seed)
    px = ds.observations.pixels.copy()
    bad = rng.random(len(px)) < fraction
    n = int(bad.sum())
    uL, v = rng.uniform(0, 1241, n), rng.uniform(0, 376, n)
    px[bad] = np.stack([uL, v, uL - rng.uniform(1.0, 60.0, n), v + rng.normal(0, 1.0, n)], 1)
    return keep_rows(ds, np.ones(len(px), bool), pixels=px)


def no_features(ds):
    """20 frames without a single observation."""
    frames = ds.observations.frames_of_rows()
    return keep_rows(ds, (frames < 40) | (frames >= 60))


def time_gap(ds):
    """1 s of frames missing: the next step integrates the velocity over 1.1 s."""
    keep = np.r_[0:60, 70:ds.num_frames]
    obs = ds.observations
    frames = obs.frames_of_rows()
    rows = np.isin(frames, keep)
    new_index = np.full(ds.num_frames, -1)
    new_index[keep] = np.arange(keep.size)
    gapped = Observations.from_triplets(keep.size, new_index[frames[rows]], obs.landmark_ids[rows], obs.pixels[rows])
    return replace(ds, timestamps=ds.timestamps[keep], velocities=ds.velocities[keep], observations=gapped,
                   gt_world_T_imu=ds.gt_world_T_imu[keep], gt_frames=np.arange(keep.size))


def bad_disparity(ds):
    """2% of the observations with zero or negative disparity (uR >= uL)."""
    px = ds.observations.pixels.copy()
    rng = np.random.default_rng(0)
    bad = rng.random(len(px)) < 0.02
    px[bad, 2] = px[bad, 0] + rng.choice([0.0, 3.0], size=bad.sum())
    return keep_rows(ds, np.ones(len(px), bool), pixels=px), int(bad.sum())


def reused_id(ds):
    """A landmark id that reappears after leaving view: landmarks first seen late take the ids of early ones."""
    obs = ds.observations
    frames = obs.frames_of_rows()
    last = {i: frames[obs.landmark_ids == i].max() for i in np.unique(obs.landmark_ids)}
    first = {i: frames[obs.landmark_ids == i].min() for i in np.unique(obs.landmark_ids)}
    early = [i for i in last if last[i] < 40][:5]
    late = [i for i in first if first[i] > last[early[-1]] + 20][:5]
    ids = obs.landmark_ids.copy()
    for old, new in zip(early, late):
        ids[obs.landmark_ids == new] = old
    return keep_rows(ds, np.ones(len(ids), bool), landmark_ids=ids), len(late)


FAULTS = {
    "3% outliers": lambda: (outliers(drive()), None),
    "20 frames without features": lambda: (no_features(drive()), None),
    "1 s time gap": lambda: (time_gap(drive()), None),
    "zero/negative disparity": lambda: bad_disparity(drive()),
    "landmark id reappears": lambda: reused_id(drive()),
    "very long tracks (slow drive)": lambda: (drive(speed_range=(0.3, 0.6), landmarks_per_m=20.0), None),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_backends_run_to_the_end_with_bounded_error(fault):
    ds, injected = FAULTS[fault]()
    dead = runner.run(ds, "deadreckon", CFG)
    # Vision must not make things worse than no vision by more than 2x under a fault that removes
    # information, and must beat dead reckoning where it only adds outliers (the gates' job).
    dead_ate = metrics.ate(dead.estimate.world_T_imu, ds.gt_world_T_imu, "none")
    bound = dead_ate if fault == "3% outliers" else 2.0 * dead_ate
    for backend, cfg in RUNS:
        result = runner.run(ds, backend, cfg)
        est = result.estimate
        backend = f"{backend} ({cfg.ekf.linearisation})" if backend == "ekf" else backend
        assert result.frame_failures == 0, (fault, backend)
        assert est.world_T_imu.shape == (ds.num_frames, 4, 4) and np.all(np.isfinite(est.world_T_imu))
        err = metrics.ate(est.world_T_imu, ds.gt_world_T_imu, "none")
        assert err < bound, f"{fault}: {backend} ATE {err:.3f} m exceeds {bound:.3f} m"
        if fault == "zero/negative disparity":
            assert est.stats["gated_disparity_depth"] >= injected, backend
        if fault == "landmark id reappears":
            # One id is one variable in both backends (the dataset knows its last sighting), while it is
            # in their state (EKFConfig.max_landmarks, ISAM2Config.fixed_lag: 100 frames since its last
            # accepted sighting): the impostor's sightings meet the old landmark's estimate and the outlier
            # gates reject them. An id that has left the state comes back new.
            gated = sum(est.stats.get(key, 0) for key in ("gated_chi2", "gated_posterior", "gated_reprojection"))
            assert gated + est.stats.get("landmarks_reinitialised", 0) >= injected, backend
    if fault == "very long tracks (slow drive)":
        obs = ds.observations
        lengths = np.bincount(obs.landmark_ids)
        assert lengths.max() >= 0.8 * ds.num_frames  # a track over most of the drive


def test_a_too_tight_noise_model_is_reported(caplog):
    ds = drive()
    tight = replace(CFG, noise=replace(CFG.noise, pixel_sigma=0.05))  # the drive has 1 px of noise
    with caplog.at_level("WARNING", logger="vislam"):
        runner.run(ds, "ekf", tight)
    assert "noise model looks too tight" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="vislam"):
        runner.run(ds, "ekf", CFG)
    assert "too tight" not in caplog.text


def test_a_frame_that_fails_without_a_pose_stops_the_run_clearly(monkeypatch):
    """The runner's last line of defence goes on after a frame that raised; if that frame left no pose,
    every later pose would be scored against the wrong frame, so the run stops with what happened."""
    class FailsAtFrame3(DeadReckoning):
        def process(self, frame):
            if frame.k == 3:
                raise np.linalg.LinAlgError("singular")
            super().process(frame)

    ds = drive(frames=10)
    monkeypatch.setitem(runner.BACKENDS, "deadreckon", lambda d, cfg: FailsAtFrame3(d.initial_world_T_imu, cfg.noise))
    with pytest.raises(RuntimeError, match="1 frame\\(s\\) failed and 9 poses came back for 10 frames"):
        runner.run(ds, "deadreckon", CFG)
