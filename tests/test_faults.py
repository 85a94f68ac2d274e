"""Fault tolerance: each faulty drive runs to the end on both backends (the EKF under every linearisation),
its error bounded by the same backend on the drive without the fault, and the fault is counted."""

import functools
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


def drive(seed=0, **overrides):
    return synthetic.generate(synthetic.preset("small", seed=seed, **overrides), name="fault")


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


def rows_replaced(ds, fraction, seed=0):
    """The mask of the rows `outliers` and `bad_disparity` draw (the same generator, the same draws)."""
    return np.random.default_rng(seed).random(ds.observations.count) < fraction


def long_tracks_cut(ds, frames=20):
    """The drive's sightings with every track cut into pieces of ``frames`` frames, each a new landmark:
    the same rows with less information (what a tracker that loses its tracks every 2 s gives)."""
    obs = ds.observations
    rows, ids = obs.frames_of_rows(), obs.landmark_ids
    first = np.full(ids.max() + 1, np.iinfo(np.int64).max)
    np.minimum.at(first, ids, rows)
    _, pieces = np.unique(np.stack([ids, (rows - first[ids]) // frames]), axis=1, return_inverse=True)
    return replace(ds, observations=Observations.from_triplets(ds.num_frames, rows, pieces.ravel(), obs.pixels))


def blind_stretch_error(ds, first, last) -> float:
    """The ATE of a trajectory that is the truth except over frames ``first..last``, where it follows
    dead reckoning from the truth at ``first - 1``, and the truth's relative motion after: the error
    that losing vision over that stretch costs a backend that is otherwise perfect (truth scores it)."""
    dead = runner.run(ds, "deadreckon", CFG, progress=False).estimate.world_T_imu
    truth = ds.gt_world_T_imu
    out = truth.copy()
    for k in range(first, len(truth)):
        j = min(k, last)
        out[k] = truth[first - 1] @ np.linalg.inv(dead[first - 1]) @ dead[j] @ np.linalg.inv(truth[j]) @ truth[k]
    return metrics.ate(out, truth, "none")


# Seed 0 in the fast tier, seeds 0..2 in the full one (each assertion holds per seed).
SEEDS = [0] + [pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2)]


def run_all(ds, runs=RUNS):
    """Each backend on ``ds``: {label: estimate}, every run to the end with finite poses and no failed frame."""
    out = {}
    for backend, cfg in runs:
        result = runner.run(ds, backend, cfg, progress=False)
        label = f"{backend} ({cfg.ekf.linearisation})" if backend == "ekf" else backend
        assert result.frame_failures == 0, label
        est = result.estimate
        assert est.world_T_imu.shape == (ds.num_frames, 4, 4) and np.all(np.isfinite(est.world_T_imu)), label
        out[label] = est
    return out


def ates(ds, runs=RUNS) -> dict[str, float]:
    return {label: metrics.ate(est.world_T_imu, ds.gt_world_T_imu, "none") for label, est in run_all(ds, runs).items()}


@functools.cache
def clean_ates(seed) -> dict[str, float]:
    return ates(drive(seed))


# Faults that add rows the gates must reject. What a gate lets through lies inside it, where it pulls
# like an inlier: the fault may cost a backend at most the error it makes without those rows, so
# ATE(fault) <= 2 ATE(the drive without them) (measured on seeds 0-2: at most 1.86x, the invariant
# EKF on seed 2 with 3% outliers; the landmark ids that reappear at most 1.07x). Without the gates
# the outliers cost 9-640x on seed 0: the test of the test below.
ADDED_ROWS_FACTOR = 2.0


@pytest.mark.parametrize("seed", SEEDS)
def test_outliers_cost_at_most_the_error_without_them_and_beat_dead_reckoning(seed):
    clean = drive(seed)
    ds, reference = outliers(clean), keep_rows(clean, ~rows_replaced(clean, 0.03))
    dead = metrics.ate(runner.run(ds, "deadreckon", CFG).estimate.world_T_imu, ds.gt_world_T_imu, "none")
    ref = ates(reference)
    for label, estimate in run_all(ds).items():
        err = metrics.ate(estimate.world_T_imu, ds.gt_world_T_imu, "none")
        assert err <= ADDED_ROWS_FACTOR * ref[label] and err < dead, (label, err, ref[label], dead)


def test_outliers_without_the_gates_fail_the_outlier_test():
    """The test of the test: every backend with its outlier gates off (the EKF's innovation and
    posterior tests, iSAM2's reprojection test) on seed 0 costs more than the limit above."""
    ungated = [(backend, replace(cfg, ekf=replace(cfg.ekf, chi2_probability=None, posterior_gate=False),
                                 isam2=replace(cfg.isam2, reprojection_probability=None))) for backend, cfg in RUNS]
    clean = drive(0)
    ref = ates(keep_rows(clean, ~rows_replaced(clean, 0.03)))
    for label, err in ates(outliers(clean), ungated).items():
        assert err > ADDED_ROWS_FACTOR * ref[label], (label, err, ref[label])


@pytest.mark.parametrize("seed", SEEDS)
def test_observations_with_zero_or_negative_disparity_are_as_if_absent(seed):
    """They are gated before anything uses them: every backend gives the poses of the drive without
    those rows (to rounding), and counts them."""
    clean = drive(seed)
    ds, injected = bad_disparity(clean)
    without = run_all(keep_rows(clean, ~rows_replaced(clean, 0.02)))
    for label, est in run_all(ds).items():
        np.testing.assert_allclose(est.world_T_imu, without[label].world_T_imu, atol=1e-6, err_msg=label)
        assert est.stats["gated_disparity_depth"] >= injected, label


@pytest.mark.parametrize("seed", SEEDS)
def test_a_landmark_id_that_reappears_costs_at_most_the_error_without_it(seed):
    """One id is one variable in both backends (the dataset knows its last sighting), while it is in
    their state (EKFConfig.max_landmarks, ISAM2Config.fixed_lag: 100 frames since its last accepted
    sighting): the impostor's sightings meet the old landmark's estimate and the outlier gates reject
    them; an id that has left the state comes back new. Against the clean drive, where the impostors
    are landmarks of their own (limit above)."""
    ds, injected = reused_id(drive(seed))
    ref = clean_ates(seed)
    for label, est in run_all(ds).items():
        err = metrics.ate(est.world_T_imu, ds.gt_world_T_imu, "none")
        assert err <= ADDED_ROWS_FACTOR * ref[label], (label, err, ref[label])
        gated = sum(est.stats.get(key, 0) for key in ("gated_chi2", "gated_posterior", "gated_reprojection"))
        assert gated + est.stats.get("landmarks_reinitialised", 0) >= injected, label


# Faults that remove what vision sees. Over a blind stretch a backend can do no better than dead
# reckoning, and after it vision cannot undo the offset it left: by the triangle inequality of the RMS,
# ATE(fault) <= ATE(clean) + the ATE of the truth with dead reckoning over the stretch
# (`blind_stretch_error`). A backend that diverges over the stretch, or is thrown by the frames after
# it, exceeds that.
BLIND = {
    "20 frames without features": (no_features, 40, 59),  # frames 40-59 have no observation
    "1 s time gap": (time_gap, 60, 60),  # the step into frame 60 integrates 1.1 s
}


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("fault", list(BLIND))
def test_a_blind_stretch_costs_at_most_dead_reckoning_over_it(fault, seed):
    make, first, last = BLIND[fault]
    ds = make(drive(seed))
    allowance = blind_stretch_error(ds, first, last)
    ref = clean_ates(seed)
    for label, err in ates(ds).items():
        assert err <= ref[label] + allowance, (fault, label, err, ref[label], allowance)


def test_a_gap_integrated_as_one_frame_fails_the_blind_stretch_test():
    """The test of the test: a backend that steps by the nominal frame interval instead of the
    timestamps (the gapped drive's times made uniform) is metres off, far beyond the limit above
    (measured on seeds 0-2: 2.5-6.9 m against limits of 0.15-0.68 m)."""
    ds = time_gap(drive(0))
    allowance = blind_stretch_error(ds, 60, 60)
    ref = clean_ates(0)
    nominal = replace(ds, timestamps=ds.timestamps[0] + 0.1 * np.arange(ds.num_frames))
    for label, err in ates(nominal).items():
        assert err > ref[label] + allowance, (label, err, ref[label], allowance)


@pytest.mark.parametrize("seed", SEEDS)
def test_very_long_tracks_are_no_worse_than_the_same_tracks_cut_short(seed):
    """A slow drive whose tracks span most of it: the same sightings cut into 20-frame tracks carry less
    information (each piece a landmark of its own), so the long tracks must do at least as well
    (measured: 0.25-0.55x the cut tracks' ATE)."""
    ds = drive(seed, speed_range=(0.3, 0.6), landmarks_per_m=20.0)
    assert np.bincount(ds.observations.landmark_ids).max() >= 0.8 * ds.num_frames  # a track over most of the drive
    cut = ates(long_tracks_cut(ds))
    for label, err in ates(ds).items():
        assert err <= cut[label], (label, err, cut[label])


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
