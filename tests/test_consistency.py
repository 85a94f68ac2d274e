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
import itertools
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


def too_tight(noise, factor=0.5):
    """A noise model ``factor`` times too tight: every process noise density and the pixel variance
    scaled by it (a realistic fault: a noise model copied from a cleaner sensor)."""
    return dataclasses.replace(noise, process_noise=tuple(factor * q for q in noise.process_noise),
                               pixel_sigma=noise.pixel_sigma * factor**0.5)


@pytest.fixture(scope="module")
def tight_runs(fixed_drive):
    """The consistent EKFs on the fixed drive and on kitti00-vo, run with a noise model 2x too tight."""
    kitti = datasets.load("kitti00-vo", feature_stride=3), matched_config(max_depth=25.0)
    out = {}
    for drive, (dataset, cfg) in {"fixed_runs": (fixed_drive, CFG), "kitti_runs": kitti}.items():
        for lin in CONSISTENT:
            cfg_lin = with_linearisation(cfg, lin)
            out[drive, lin] = runner.run(dataset, "ekf", dataclasses.replace(cfg_lin, noise=too_tight(cfg.noise))).estimate
    return out


@pytest.mark.parametrize("linearisation", CONSISTENT)
@pytest.mark.parametrize("runs", ["fixed_runs", "kitti_runs"])
def test_an_ekf_run_with_its_noise_model_2x_too_tight_fails_the_covariance_checks(runs, linearisation, request, tight_runs):
    """The consistent EKFs run with the process noise halved and the pixel sigma over sqrt(2), the
    smoother with the noise model the data have: the pose and the landmark covariance checks trip on
    both drives, where the same EKF with the right noise model passes them (above)."""
    report = consistency.compare(tight_runs[runs, linearisation], request.getfixturevalue(runs)["isam2"])
    assert any("pose covariance is below the smoother's" in f for f in report.failures), str(report)
    assert any("landmark covariances are below" in f for f in report.failures), str(report)


def test_overconfidence_late_in_the_run_fails_the_covariance_check(fixed_runs):
    """Every sampled frame is checked, not a typical one: an EKF 2x overconfident over the last third of
    the drive only fails (the median frame is untouched)."""
    ekf, sm = fixed_runs["invariant"], fixed_runs["isam2"]
    late = ekf.pose_cov.copy()
    late[2 * len(late) // 3:] /= 2.0
    assert consistency.compare(ekf, sm).passed
    report = consistency.compare(dataclasses.replace(ekf, pose_cov=late), sm)
    assert [f for f in report.failures if "pose covariance is below" in f] == report.failures, str(report)


def test_a_check_that_cannot_run_is_a_failure(fixed_runs):
    """Without the smoother's marginals (or the EKF's covariances) the covariance checks fail and say
    they did not run."""
    ekf, sm = fixed_runs["invariant"], fixed_runs["isam2"]
    report = consistency.compare(ekf, dataclasses.replace(sm, landmark_cov=None))
    assert report.failures == [f for f in report.failures if "landmark covariance check did not run" in f] != [], report
    report = consistency.compare(ekf, dataclasses.replace(sm, pose_cov=None))
    assert any("pose covariance check did not run" in f for f in report.failures), report


def test_the_landmark_fraction_limit_is_the_binomial_quantile_of_chi2_3():
    """``P(chi2_3 <= 9) = 0.9707``; of n landmarks at least the 1% binomial quantile, by direct summation."""
    from math import comb

    p = 0.9707091134651118
    for n in (20, 204, 1000):
        cdf = itertools.accumulate(comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(n + 1))
        k = next(k for k, c in enumerate(cdf) if c >= 0.01)
        assert consistency.landmark_fraction_min(n) == pytest.approx(k / n, abs=1e-12)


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
    for check in ("pose d2 median", "95th percentile", "common landmarks", "covariance is below", "trajectory difference"):
        assert any(check in f for f in report.failures), report


# The Monte Carlo runs seeds 0..N-1. Its statistic is the mean over time of the ANEES; each run's own
# time mean X_i has mean 6 for a consistent filter, and the runs are independent, so the mean is
# tested with Student's t over the X_i (`consistency.time_mean_bounds`, 95% two-sided: a consistent
# EKF fails it 1 time in 20). N = 10 seeds: the X_i of the 120-frame drive with landmarks to 20 m
# spread by s ~ 2.8 (the NEES of a run wanders slowly), so the bounds are about 6 +- 2; an EKF 2x
# overconfident doubles the NEES to ~12, outside them. Measured: fej 6.84 and invariant 6.76, with
# the noise model 2x too tight 13.8 and 13.7.
MC_RUNS = 10


def test_monte_carlo_cli(tmp_path, capsys):
    """Every linearisation's ANEES; exit 1, as the standard EKF's mean lies outside its bounds (below)."""
    out = tmp_path / "mc"
    args = ["consistency", "synthetic-small", "--runs", str(MC_RUNS), "--jobs", "2", "--landmark-range", "20",
            "--out", str(out)]
    assert main(args) == 1
    text = capsys.readouterr().out
    assert "mean ANEES" in text and all(name in text for name in LINEARISATIONS)
    assert (out / "anees.png").is_file() and "data:image/png;base64," in (out / "report.html").read_text()
    lo, hi = consistency.chi2.mean_bounds(6, MC_RUNS)
    report = (out / "report.md").read_text()
    assert f"[{lo:.2f}, {hi:.2f}]" in report and "up to 20 m" in report
    assert "ekf" in tomllib.loads((out / "config.toml").read_text())
    written = json.loads((out / "consistency.json").read_text())
    summary, anees = written["summary"], written["anees"]
    for name in CONSISTENT:  # the configuration that ships, on drives matched to its noise model
        assert summary[name]["passed"], (name, summary[name])
        assert summary[name]["anees_mean"] == pytest.approx(np.mean(anees[name]), rel=1e-12)
    assert not summary["standard"]["passed"]  # even over 12 s its overconfidence shows (8.7)
    only = ["consistency", "synthetic-small", "--runs", str(MC_RUNS), "--jobs", "2", "--landmark-range", "20",
            "--linearisation", CONSISTENT[0], "--out", str(tmp_path / "one")]
    assert main(only) == 0  # one linearisation, inside its bounds: the exit code a CI can gate on
    assert set(json.loads((tmp_path / "one" / "consistency.json").read_text())["summary"]) == {CONSISTENT[0]}


def test_the_monte_carlo_catches_an_ekf_whose_noise_model_is_2x_too_tight():
    """The drives simulated with the configured noise, the EKF run with every process noise density
    halved and the pixel sigma over sqrt(2): the mean ANEES leaves its bounds (seeds 0..9, above)."""
    cfg = config.resolve()
    tight = dataclasses.replace(cfg, noise=too_tight(cfg.noise))
    mc = consistency.monte_carlo(tight, MC_RUNS, jobs=2, frames=120, variants=CONSISTENT, landmark_range=20.0,
                                 drive_noise=cfg.noise)
    for name in CONSISTENT:
        s = mc["summary"][name]
        assert not s["passed"] and s["anees_mean"] > s["mean_bounds"][1], (name, s)
    assert "other than the EKF's noise model" in consistency.setup_text(mc)


def test_the_time_mean_bounds_are_students_t():
    """``6 +- t_(N-1)(0.975) s / sqrt(N)``: against the t quantile of a tabulated case (N = 10: 2.2622)."""
    x = np.array([11.89, 8.05, 2.41, 6.04, 8.53, 3.07, 5.49, 6.02, 7.7, 9.18])
    lo, hi = consistency.time_mean_bounds(x)
    half = 2.262157 * np.std(x, ddof=1) / np.sqrt(10)
    assert (lo, hi) == pytest.approx((6 - half, 6 + half), rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("landmark_init, sightings, passes", [("unscented", 1, True), ("triangulation", 1, False),
                                                              ("triangulation", 2, True)])
def test_the_invariant_ekf_is_consistent_at_60_m_with_the_unscented_initialisation(landmark_init, sightings, passes):
    """The default 400-frame drive, landmarks to 60 m, seeds 0..24, the configuration that ships (the
    unscented moments of the first triangulation): the invariant EKF's mean ANEES is inside its bounds.
    The linearised triangulation of one sighting (1 px of disparity noise is 16% of depth at 60 m) starts
    far landmarks too near and too certain and is above them: the test fails on the fault it is about.
    Two sightings at their Gauss-Newton point also pass (linearised at a point two sightings fix)."""
    cfg = config.resolve()
    cfg = dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, init_sightings=sightings),
                              ekf=dataclasses.replace(cfg.ekf, landmark_init=landmark_init))
    s = consistency.monte_carlo(cfg, 25, jobs=2, variants=("invariant",))["summary"]["invariant"]
    assert s["passed"] == passes, s


def test_monte_carlo_cli_rejects_a_bad_range(tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["consistency", "synthetic-small", "--runs", "3", "--landmark-range", "0.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--landmark-range" in err and err.count("\n") == 1 and not out.exists()


def test_consistency_cli_checks_any_dataset(tmp_path, capsys):
    """`vislam consistency DATA`: the checks with their limits and figures; exit 1 when one fails (the
    standard EKF's overconfidence on 60 frames of the small drive), 0 when all pass (the invariant
    EKF's), 2 for a Monte Carlo on a file, a Monte Carlo flag without --runs or a single check's with it."""
    out = tmp_path / "c"
    code = main(["consistency", "synthetic-small", "--max-frames", "60", "--out", str(out)])
    text = capsys.readouterr().out
    summary = json.loads((out / "consistency.json").read_text())
    assert code == 1 and not summary["passed"] and "standard EKF vs iSAM2" in text
    assert main(["consistency", "synthetic-small", "--max-frames", "60", "--linearisation", "invariant",
                 "--out", str(tmp_path / "inv")]) == 0
    report, _, _ = consistency.check(datasets.load("synthetic-small").select(max_frames=60), config.resolve())
    for key in ("d2_median", "d2_p95", "landmark_fraction", "traj_rmse_m", "covariance_ratio", "landmark_covariance_ratio"):
        assert summary[key] == pytest.approx(getattr(report, key), rel=1e-9), key  # what the check computed here
    assert summary["failures"] == report.failures
    for png in ("pose_d2.png", "covariance_ratio.png"):
        assert (out / png).is_file()
    assert "1/√2" in (out / "report.md").read_text() and "data:image/png;base64," in (out / "report.html").read_text()
    assert tomllib.loads((out / "config.toml").read_text())["isam2"]["online_covariance_every"] == 3
    assert main(["consistency", str(out / "config.toml"), "--runs", "3", "--out", str(tmp_path / "x")]) == 2
    assert main(["consistency", "synthetic-small", "--landmark-range", "20", "--out", str(tmp_path / "y")]) == 2
    assert main(["consistency", "synthetic-small", "--runs", "3", "--max-frames", "60", "--out", str(tmp_path / "z")]) == 2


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
