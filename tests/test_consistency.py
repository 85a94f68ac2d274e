"""Regression: the EKF stays consistent with the iSAM2 smoother; the checks can fail; Monte Carlo NEES.

Both backends run the check's configuration (`consistency.matched`): the same noise models, priors,
disparity/depth gates and chi-square outlier test (the EKF's on the innovation with its joint
covariance, the smoother's on the reprojection at the predicted pose), no Huber kernel, and a
smoother that relinearises every update, so that its online estimate is the reference the EKF should match. The fixed drive keeps its landmarks within 20 m, where a stereo triangulation is
close to Gaussian (at 60 m, 1 px of disparity noise is ~16% of depth; the Monte Carlo measures that).

The EKF linearisations that keep the global transform unobservable (first-estimates Jacobians and the
invariant error) must pass every check on both drives. The course's standard EKF gains information
along the unobservable directions (the known EKF-SLAM inconsistency): its covariance falls below the
smoother's, and the covariance checks are what catch it.
"""

import dataclasses
import json
import tomllib
from unittest import mock

import numpy as np
import pytest
from vislam.bench import config, consistency, runner
from vislam.bench.cli import main
from vislam.core import datasets
from vislam.core.camera import StereoCamera
from vislam.core.datasets import synthetic
from vislam.filters import invariant
from vislam.filters.ekf import LINEARISATIONS

CONSISTENT = ("fej", "invariant")


def matched_config(max_depth=120.0):
    """The check's own configuration (`consistency.matched`) for the drives below (120-135 frames)."""
    cfg = config.load()
    return consistency.matched(dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, max_depth=max_depth)), 120)


CFG = matched_config()


def with_linearisation(cfg, linearisation):
    return dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, linearisation=linearisation))


def all_runs(dataset, cfg):
    """The smoother and the EKF under every linearisation."""
    runs = {lin: runner.run(dataset, "ekf", with_linearisation(cfg, lin)).estimate for lin in LINEARISATIONS}
    runs["isam2"] = runner.run(dataset, "isam2", cfg, marginal_ids=consistency.final_landmarks(dataset)).estimate
    return runs


@pytest.fixture(scope="module")
def fixed_drive():
    n = CFG.noise
    return synthetic.generate(synthetic.preset(
        "small", seed=0, max_depth=20.0, landmarks_per_m=2.0, pixel_sigma=n.pixel_sigma,
        velocity_noise_density=tuple(np.sqrt(n.process_noise)), velocity_bias=(0.0,) * 6), name="fixed")


@pytest.fixture(scope="module")
def fixed_runs(fixed_drive):
    return all_runs(fixed_drive, CFG)


@pytest.fixture(scope="module")
def kitti_runs():
    return all_runs(datasets.load("kitti00-vo", feature_stride=3), matched_config(max_depth=25.0))


@pytest.mark.parametrize("linearisation", CONSISTENT)
@pytest.mark.parametrize("runs", ["fixed_runs", "kitti_runs"])
def test_consistent_ekf_agrees_with_the_smoother(runs, linearisation, request):
    runs = request.getfixturevalue(runs)
    report = consistency.compare(runs[linearisation], runs["isam2"])
    assert report.passed, str(report)


@pytest.mark.parametrize("linearisation", CONSISTENT)
@pytest.mark.parametrize("runs", ["fixed_runs", "kitti_runs"])
def test_a_2x_overconfident_ekf_fails_the_covariance_check(runs, linearisation, request):
    """Halving a consistent EKF's covariance (a realistic fault: a process or pixel noise model 2x too
    tight) must trip the covariance check on every drive, where the unshrunk filter passes it."""
    runs = request.getfixturevalue(runs)
    ekf = runs[linearisation]
    baseline = consistency.compare(ekf, runs["isam2"])
    shrunk = consistency.compare(dataclasses.replace(ekf, pose_cov=ekf.pose_cov / 2.0), runs["isam2"])
    assert baseline.covariance_ratio >= consistency.COVARIANCE_RATIO_MIN
    assert any("covariance is below the smoother's" in f for f in shrunk.failures), str(shrunk)
    shrunk = consistency.compare(dataclasses.replace(ekf, landmark_cov=ekf.landmark_cov / 2.0), runs["isam2"])
    assert baseline.landmark_covariance_ratio >= consistency.COVARIANCE_RATIO_MIN
    assert any("landmark covariances are below" in f for f in shrunk.failures), str(shrunk)


@pytest.mark.parametrize("runs", ["fixed_runs", "kitti_runs"])
def test_the_standard_ekf_fails_the_covariance_checks(runs, request):
    """Its information along the unobservable global transform shrinks its map's covariance below the
    smoother's by 2-3x in some direction on both drives (and its poses' on the fixed drive)."""
    runs = request.getfixturevalue(runs)
    report = consistency.compare(runs["standard"], runs["isam2"])
    assert any("landmark covariances are below" in f for f in report.failures), str(report)


def test_covariance_ratios_are_the_generalised_eigenvalues(fixed_runs):
    ekf, sm = fixed_runs["invariant"], fixed_runs["isam2"]
    frames, ratios = consistency.covariance_ratios(ekf, sm)
    assert frames.size >= 15 and 0 not in frames
    k = frames[3]
    lam = np.sort(np.real(np.linalg.eigvals(np.linalg.solve(sm.pose_cov[k], ekf.pose_cov[k]))))
    np.testing.assert_allclose(ratios[3], lam, rtol=1e-8)


# A 10x shrunk covariance trips the covariance checks of every linearisation, and the d2 tail and
# map checks of the standard EKF, which sits nearer their limits.
SHRUNK_TRIPS = {"standard": ("pose d2 median", "common landmarks"), "fej": ("covariance is below", "landmark covariances"),
                "invariant": ("covariance is below", "landmark covariances")}


@pytest.mark.parametrize("linearisation", LINEARISATIONS)
def test_check_fails_for_an_overconfident_ekf(fixed_runs, linearisation):
    ekf = fixed_runs[linearisation]
    baseline = consistency.compare(ekf, fixed_runs["isam2"])
    shrunk = dataclasses.replace(ekf, pose_cov=ekf.pose_cov / 10.0, landmark_cov=ekf.landmark_cov / 10.0)
    report = consistency.compare(shrunk, fixed_runs["isam2"])
    for check in SHRUNK_TRIPS[linearisation]:
        assert not any(check in f for f in baseline.failures), baseline
        assert any(check in f for f in report.failures), report


@pytest.mark.parametrize("linearisation", CONSISTENT)
def test_check_fails_for_a_sign_flipped_jacobian(fixed_drive, fixed_runs, linearisation):
    camera_jacobians, invariant_jacobians = StereoCamera.jacobians, invariant.jacobians

    def flipped_camera(self, world_T_imu, m):
        z, H_pose, H_landmark = camera_jacobians(self, world_T_imu, m)
        return z, -H_pose, H_landmark

    def flipped_invariant(camera, world_T_imu, m):
        z, H_pose, H_landmark = invariant_jacobians(camera, world_T_imu, m)
        return z, -H_pose, H_landmark

    with mock.patch.object(StereoCamera, "jacobians", flipped_camera), \
            mock.patch.object(invariant, "jacobians", flipped_invariant):
        corrupted = runner.run(fixed_drive, "ekf", with_linearisation(CFG, linearisation)).estimate
    report = consistency.compare(corrupted, fixed_runs["isam2"])
    # (The shared outlier test rejects what the flipped Jacobian corrupts most: the FEJ trajectory stays
    # within 1% of the distance, 0.71 m of 87 m, so the trajectory check need not trip.)
    for check in ("pose d2 median", "95th percentile", "common landmarks", "covariance is below"):
        assert any(check in f for f in report.failures), report


# Seeds of the Monte Carlo tests. The mean over time of the ANEES of N runs lies within the two-sided
# 95% bounds of one instant's ANEES, chi2(6N)/N (the time average only narrows it), so a consistent EKF
# passes. A covariance shrunk by a factor c multiplies the ANEES by c: from 6, c = 1.7 gives 10.2, above
# N = 10's upper bound 8.33 but within N = 3's 10.5 (three runs could miss it). Measured on seeds 0-9:
# fej 6.84 and invariant 6.78, shrunk 11.6 and 11.5.
MC_RUNS = 10


def test_monte_carlo_cli(tmp_path, capsys):
    out = tmp_path / "mc"
    args = ["consistency", "synthetic-small", "--runs", str(MC_RUNS), "--jobs", "2", "--landmark-range", "20",
            "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "mean ANEES" in text and all(name in text for name in LINEARISATIONS)
    assert (out / "anees.png").is_file() and "data:image/png;base64," in (out / "report.html").read_text()
    lo, hi = consistency.chi2.mean_bounds(6, MC_RUNS)
    report = (out / "report.md").read_text()
    assert f"[{lo:.2f}, {hi:.2f}]" in report and "up to 20 m" in report
    assert "ekf" in tomllib.loads((out / "config.toml").read_text())
    summary = json.loads((out / "consistency.json").read_text())["summary"]
    for name in CONSISTENT:  # even over 12 s the standard EKF's overconfidence shows
        assert summary[name]["anees_mean"] < summary["standard"]["anees_mean"]
        assert lo <= summary[name]["anees_mean"] <= hi


def test_the_monte_carlo_bounds_catch_a_1_7x_overconfident_ekf(monkeypatch):
    """The test above, with every pose covariance of the EKF divided by 1.7 (runs here, in order)."""
    run = runner.run

    def overconfident(*args, **kwargs):
        result = run(*args, **kwargs)
        result.estimate.pose_cov = result.estimate.pose_cov / 1.7
        return result

    monkeypatch.setattr(runner, "run", overconfident)
    mc = consistency.monte_carlo(config.resolve(), MC_RUNS, frames=120, variants=CONSISTENT, landmark_range=20.0)
    lo, hi = mc["bounds"]
    for name in CONSISTENT:
        assert mc["summary"][name]["anees_mean"] > hi, (name, mc["summary"][name])


@pytest.mark.parametrize("sightings", [2, 1])
def test_two_sightings_make_the_invariant_ekf_consistent_at_60_m(sightings):
    """The default 400-frame drive, landmarks to 60 m, seeds 0..9 (N = 10, bounds as above): started at
    the Gauss-Newton point of its first two sightings, the invariant EKF's ANEES is inside (measured:
    5.53). Started from one triangulation (``init_sightings = 1``, the default) it is outside (8.92):
    the test can fail, on the fault it is about. Both with ``end_failed_tracks`` off: ending the
    tracks whose one-triangulation start later fails the gates hides part of that fault (8.05, inside
    by a hair; 5.26 from two sightings)."""
    cfg = config.resolve()
    cfg = dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, init_sightings=sightings),
                              ekf=dataclasses.replace(cfg.ekf, end_failed_tracks=False))
    mc = consistency.monte_carlo(cfg, MC_RUNS, jobs=2, variants=("invariant",))
    lo, hi = mc["bounds"]
    inside = lo <= mc["summary"]["invariant"]["anees_mean"] <= hi
    assert inside == (sightings == 2), mc["summary"]


def test_monte_carlo_cli_rejects_a_bad_range(tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["consistency", "synthetic-small", "--runs", "3", "--landmark-range", "0.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--landmark-range" in err and err.count("\n") == 1 and not out.exists()


def test_consistency_cli_checks_any_dataset(tmp_path, capsys):
    """`vislam consistency DATA`: the checks with their limits and figures; exit 1 when one fails (the
    standard EKF's overconfidence on 60 frames of the small drive), 0 when all pass (the invariant
    EKF's), 2 for a Monte Carlo on a file or a Monte Carlo flag without --runs."""
    out = tmp_path / "c"
    code = main(["consistency", "synthetic-small", "--max-frames", "60", "--out", str(out)])
    text = capsys.readouterr().out
    summary = json.loads((out / "consistency.json").read_text())
    assert code == 1 and not summary["passed"] and "standard EKF vs iSAM2" in text
    assert main(["consistency", "synthetic-small", "--max-frames", "60", "--linearisation", "invariant",
                 "--out", str(tmp_path / "inv")]) == 0
    assert summary["limits"]["covariance_ratio_min"] == consistency.COVARIANCE_RATIO_MIN
    assert summary["covariance_ratio"] is not None
    for png in ("pose_d2.png", "covariance_ratio.png"):
        assert (out / png).is_file()
    assert "1/√2" in (out / "report.md").read_text() and "data:image/png;base64," in (out / "report.html").read_text()
    assert tomllib.loads((out / "config.toml").read_text())["isam2"]["online_covariance_every"] == 3
    assert main(["consistency", str(out / "config.toml"), "--runs", "3", "--out", str(tmp_path / "x")]) == 2
    assert main(["consistency", "synthetic-small", "--landmark-range", "20", "--out", str(tmp_path / "y")]) == 2
    assert main(["consistency", "synthetic-small", "--runs", "3", "--linearisation", "fej", "--out", str(tmp_path / "z")]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_on_drives_with_landmarks_to_60_m_the_invariant_ekf_passes_and_the_standard_fails(seed):
    """`vislam consistency` on the generator's small drive (landmarks to 60 m, a velocity bias), the
    default noise model, its shared outlier test. Without that test the invariant EKF diverges on
    seeds 2 and 4 of 0-4 (trajectory differences of 6.0 and 16.5 m); with it, it passes on all five
    and the standard EKF fails on all five (pose covariance ratios 0.40-0.73)."""
    dataset = datasets.load("synthetic-small", seed=seed)
    assert consistency.check(dataset, config.resolve(linearisation="invariant"))[0].passed
    assert not consistency.check(dataset, config.resolve(linearisation="standard"))[0].passed
