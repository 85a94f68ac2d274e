"""A user's own estimator (`vislam.Estimator`) in the command line and in `vislam.testing`.

The filter lives in a file written outside the repository, as a user's would: a small wrapper of
vislam's invariant EKF in the check's matched settings, and the same wrapper with its noise model 2x
too tight (process noise / 2, pixel sigma / sqrt 2), the overconfidence fault of test_consistency.
"""

import json
import textwrap

import numpy as np
import pytest
import vislam
from vislam.bench import consistency, metrics
from vislam.bench.cli import main
from vislam.testing import Limits, assert_consistent, check_consistency

FILTER = textwrap.dedent('''
    import dataclasses

    import vislam


    class WrappedEKF:
        """vislam's invariant EKF in the settings of the consistency check's matched configuration."""

        def __init__(self, camera, world_T_imu0, noise):
            config = vislam.EKFConfig(mode="slam", linearisation="invariant", posterior_gate=False,
                                      end_failed_tracks=False, max_landmarks=None)
            self.ekf = vislam.EKF(camera, world_T_imu0, noise, config)

        def process(self, frame):
            self.ekf.process(frame)

        def result(self):
            return self.ekf.result()


    class TightEKF(WrappedEKF):
        def __init__(self, camera, world_T_imu0, noise):
            tight = dataclasses.replace(noise, process_noise=tuple(q / 2 for q in noise.process_noise),
                                        pixel_sigma=noise.pixel_sigma / 2 ** 0.5)
            super().__init__(camera, world_T_imu0, tight)


    class Crashes(WrappedEKF):
        def process(self, frame):
            if frame.k == 7:
                raise ValueError("boom")
            super().process(frame)


    class NoCovariance(WrappedEKF):
        def result(self):
            est = super().result()
            return vislam.Estimate(est.world_T_imu, est.landmark_ids, est.landmarks)


    class NotAnEstimator:
        def __init__(self, camera, world_T_imu0, noise):
            pass
''')


@pytest.fixture(scope="module")
def user_filter(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "my_filter.py"
    path.write_text(FILTER)
    return path


@pytest.fixture(scope="module")
def classes(user_filter):
    from vislam.bench import plugin

    return {name: plugin.load(f"{user_filter}:{name}") for name in ("WrappedEKF", "TightEKF", "Crashes", "NoCovariance")}


def test_vislams_own_backends_follow_the_protocol():
    from vislam.bench import plugin

    for cls in (vislam.EKF, vislam.ISAM2Smoother):
        assert plugin.check(cls) is cls


def test_a_minimal_estimator_runs_in_vislam_and_is_scored(tmp_path):
    """Dead reckoning in twelve lines: vislam builds it, feeds it and scores what it returns."""
    from vislam.bench import runner
    from vislam.core.estimation import motion_increment

    class Minimal:
        def __init__(self, camera, world_T_imu0, noise):
            self.poses = [np.asarray(world_T_imu0)]

        def process(self, frame):
            if frame.k:
                self.poses.append(self.poses[-1] @ motion_increment(frame.u, frame.tau))

        def result(self):
            return vislam.Estimate(np.array(self.poses), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))

    ds = vislam.load("synthetic-small")
    mine = runner.run(ds, "plugin", vislam.bench.config.resolve(), estimator=Minimal, progress=False)
    theirs = runner.run(ds, "deadreckon", vislam.bench.config.resolve(), progress=False)
    assert np.allclose(mine.estimate.world_T_imu, theirs.estimate.world_T_imu, atol=1e-9)
    assert mine.label == "Minimal" and mine.runtime_s > 0


def test_the_wrapped_ekf_passes_and_the_tight_one_fails_assert_consistent(classes):
    noise = vislam.NoiseModel()
    report = assert_consistent(classes["WrappedEKF"], "synthetic-small", noise=noise)
    assert report.passed and report.landmarks_compared > 0
    with pytest.raises(AssertionError, match=r"consistency check\(s\) failed") as failed:
        assert_consistent(classes["TightEKF"], "synthetic-small", noise=noise)
    assert "overconfident" in str(failed.value) and "TightEKF's" in str(failed.value)  # named, not "the EKF"


def test_a_finished_estimate_is_checked_as_its_class_is(classes):
    from vislam.bench import runner

    ds = vislam.load("synthetic-small")
    cfg = consistency.matched(vislam.bench.config.resolve(), ds.num_frames)
    est = runner.run(ds, "plugin", cfg, estimator=classes["WrappedEKF"], progress=False).estimate
    a, b = check_consistency(est, ds), check_consistency(classes["WrappedEKF"], ds)
    assert a.d2_median == pytest.approx(b.d2_median) and a.covariance_ratio == pytest.approx(b.covariance_ratio)


def test_limits_are_arguments_with_the_derived_defaults(classes):
    assert Limits().d2_median_max == consistency.D2_MEDIAN_MAX and Limits().traj_sigma_max == consistency.TRAJ_SIGMA_MAX
    report = check_consistency(classes["WrappedEKF"], "synthetic-small")
    strict = check_consistency(classes["WrappedEKF"], "synthetic-small", limits=Limits(d2_median_max=report.d2_median / 2))
    assert report.passed and not strict.passed and any("d2 median" in f for f in strict.failures)


def test_an_estimate_without_covariances_fails_every_check_it_cannot_feed(classes):
    report = check_consistency(classes["NoCovariance"], "synthetic-small")
    assert not report.passed
    text = "\n".join(report.failures)
    assert "no pose covariances" in text and "did not run" in text


def test_consistency_with_an_estimator_exits_0_then_1(user_filter, tmp_path, capsys):
    assert main(["consistency", "synthetic-small", "--estimator", f"{user_filter}:WrappedEKF", "--out", str(tmp_path / "ok")]) == 0
    assert main(["consistency", "synthetic-small", "--estimator", f"{user_filter}:TightEKF", "--out", str(tmp_path / "tight")]) == 1
    out = capsys.readouterr().out
    assert "WrappedEKF vs iSAM2" in out and "TightEKF vs iSAM2" in out
    assert json.loads((tmp_path / "tight" / "consistency.json").read_text())["passed"] is False


def test_the_monte_carlo_of_an_estimator_exits_0_then_1(user_filter, tmp_path, capsys):
    """`--runs` with `--estimator`: seeds 0..9 of the small drive, landmarks to 20 m (the settings of
    test_consistency's Monte Carlo). Measured: mean ANEES 6.78 in [4.07, 7.93], the tight one 13.9."""
    args = ["consistency", "synthetic-small", "--runs", "10", "--jobs", "2", "--landmark-range", "20"]
    assert main(args + ["--estimator", f"{user_filter}:WrappedEKF", "--out", str(tmp_path / "ok")]) == 0
    assert main(args + ["--estimator", f"{user_filter}:TightEKF", "--out", str(tmp_path / "tight")]) == 1
    summary = json.loads((tmp_path / "tight" / "consistency.json").read_text())
    assert summary["estimator"] == "TightEKF" and not summary["summary"]["TightEKF"]["passed"]
    assert "TightEKF" in capsys.readouterr().out


def test_the_bench_puts_the_users_estimator_beside_vislams_backends(user_filter, tmp_path):
    out = tmp_path / "bench"
    assert main(["bench", "synthetic-small", "--max-frames", "40", "--estimator", f"{user_filter}:WrappedEKF",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "metrics.json").read_text())["datasets"]["synthetic-small"]
    assert {"deadreckon", "ekf", "ekf_invariant", "isam2", "WrappedEKF"} <= set(summary["backends"])
    mine = summary["backends"]["WrappedEKF"]
    assert mine["ate_m"] is not None and mine["runtime_s"] > 0
    assert summary["comparison"]["estimator"] == "WrappedEKF"  # compared with iSAM2 in place of vislam's EKF
    assert "WrappedEKF" in (out / "report.md").read_text()
    truth = vislam.load("synthetic-small", max_frames=40).gt_world_T_imu
    from vislam.bench import files

    _, poses = files.read_tum(out / "synthetic-small" / "WrappedEKF_trajectory.tum")
    assert np.isclose(metrics.ate(poses, truth, "4dof"), mine["ate_m"], rtol=1e-6)


def test_run_with_an_estimator_writes_its_files_and_scores_it(user_filter, tmp_path, capsys):
    assert main(["run", "synthetic-small", "--estimator", f"{user_filter}:WrappedEKF", "--max-frames", "30",
                 "--out", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "WrappedEKF_trajectory.tum").is_file()
    assert "WrappedEKF on synthetic-small" in capsys.readouterr().out


@pytest.mark.parametrize("name, message", [
    ("NotAnEstimator", "no process() or result() method"),
    ("Missing", "has no 'Missing'"),
])
def test_a_class_that_is_not_an_estimator_is_one_line_and_exit_2(user_filter, tmp_path, capsys, name, message):
    assert main(["run", "synthetic-small", "--estimator", f"{user_filter}:{name}", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x").exists()


@pytest.mark.parametrize("spec, message", [
    ("no_such_module_anywhere:Thing", "no module named 'no_such_module_anywhere'"),
    ("missing_file.py:Thing", "no such file"),
    ("justaname", "expected MODULE:CLASS"),
])
def test_a_name_that_leads_nowhere_is_one_line_and_exit_2(tmp_path, capsys, spec, message):
    assert main(["consistency", "synthetic-small", "--estimator", spec, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err


def test_an_exception_inside_the_estimator_names_the_frame_keeps_what_was_written_and_exits_1(user_filter, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "synthetic-small", "--estimator", f"{user_filter}:Crashes", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "estimator Crashes raised ValueError at frame 7: boom" in err
    record = json.loads((out / "Crashes_run.json").read_text())
    assert record["failed"]["frame"] == 7 and "boom" in record["failed"]["error"]
    t, poses = __import__("vislam.bench.files", fromlist=["read_tum"]).read_tum(out / "Crashes_trajectory.tum")
    assert len(t) == 7  # frames 0-6, the ones it processed
    bench = tmp_path / "bench"
    assert main(["bench", "synthetic-small", "--max-frames", "20", "--estimator", f"{user_filter}:Crashes",
                 "--out", str(bench)]) == 1
    summary = json.loads((bench / "metrics.json").read_text())["datasets"]["synthetic-small"]
    assert summary["backends"]["Crashes"]["failed"]["frame"] == 7 and summary["backends"]["isam2"]["ate_m"] is not None


def test_compare_scores_a_tum_trajectory_as_a_backend(tmp_path):
    """A TUM file of another program (here: the truth drifting along x by 1 cm a frame, every other
    frame, written in a world of its own) gets a row scored as the backends' are: it starts at the
    estimates' first pose (a constant offset would align away), so its scores are those of the
    drifting poses against the truth on the frames it covers."""
    from vislam.bench import files
    from vislam.core import se3

    ds = vislam.load("synthetic-small", max_frames=40)
    gt = ds.gt_world_T_imu
    other = gt.copy()
    other[:, 0, 3] += 0.01 * np.arange(40)
    keep = np.arange(0, 40, 2)
    elsewhere = se3.exp(np.array([5.0, -3.0, 1.0, 0.1, -0.2, 0.7]))  # the other program's world
    files.write_tum(tmp_path / "other.tum", ds.timestamps[keep], elsewhere @ other[keep])
    out = tmp_path / "bench"
    assert main(["bench", "synthetic-small", "--max-frames", "40", "--compare", f"theirs={tmp_path / 'other.tum'}",
                 "--out", str(out)]) == 0
    row = json.loads((out / "metrics.json").read_text())["datasets"]["synthetic-small"]["backends"]["theirs"]
    assert row["armse_frames"] == 20 and row["runtime_s"] is None and row["frame_ms"] is None
    assert row["armse_m"] == pytest.approx(metrics.armse(other[keep], gt[keep]), rel=1e-6)
    assert row["armse_m"] > 0.05  # the drift is not aligned away
    assert row["ate_m"] == pytest.approx(metrics.ate(other[keep], gt[keep], "4dof"), rel=1e-6)
    assert row["ate_se3_m"] == pytest.approx(metrics.ate(other[keep], gt[keep], "se3"), rel=1e-6)
    assert "theirs" in (out / "report.md").read_text()


def test_the_bench_refuses_labels_it_uses_and_compare_files_it_cannot_use(tmp_path, capsys):
    """One line and exit 2, nothing written: a class named as one of vislam's runs, a --compare label
    that is one or the truth's curve, a file that is not a TUM trajectory, --compare with two datasets."""
    named = tmp_path / "named.py"
    named.write_text("class isam2:\n    def __init__(self, camera, world_T_imu0, noise): pass\n"
                     "    def process(self, frame): pass\n    def result(self): pass\n")
    kitti = tmp_path / "poses.txt"
    kitti.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    cases = [(["--estimator", f"{named}:isam2"], "rename the class"),
             (["--compare", f"ekf={kitti}"], "'ekf' names a run or a curve"),
             (["--compare", f"theirs={kitti}"], "a TUM trajectory has 8"),
             (["--compare", f"theirs={tmp_path / 'none.tum'}"], "trajectory file not found"),
             (["kitti00-vo", "--compare", f"theirs={kitti}"], "exactly one DATA")]
    for flags, message in cases:
        assert main(["bench", "synthetic-small", *flags, "--out", str(tmp_path / "x")]) == 2, flags
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (flags, err)
    # kitti00-vo's poses are a "reference": its curve in the figures has that label
    assert main(["bench", "kitti00-vo", "--compare", f"reference={kitti}", "--out", str(tmp_path / "x")]) == 2
    assert "'reference' names a run or a curve" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_run_refuses_the_flags_of_vislams_backends_beside_an_estimator(user_filter, tmp_path, capsys):
    for flags in (["--mode", "mapping"], ["--marginals"], ["--linearisation", "fej"]):
        assert main(["run", "synthetic-small", "--estimator", f"{user_filter}:WrappedEKF", *flags,
                     "--out", str(tmp_path / "x")]) == 2
        assert f"{flags[0]}: settings of vislam's backends" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
