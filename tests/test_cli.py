"""The `vislam` command line: listing, synth, config, dead reckoning and one-line user errors."""

import subprocess
import sys
import tomllib

import gtsam
import numpy as np
import pytest
from helpers import course_arrays, real_file
from vislam.bench import files
from vislam.bench.cli import main
from vislam.core import datasets


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_datasets_lists_builtins_and_layouts(capsys):
    code, out, _ = run_cli(capsys, "datasets")
    assert code == 0
    for name in ("synthetic", "kitti00-vo", "2019/2020", "2021-24", "2025"):
        assert name in out


def test_datasets_check_reports_the_extrinsic(capsys):
    code, out, _ = run_cli(capsys, "datasets", "--check", real_file("03.npz"))
    assert code == 0 and "2021-24" in out and "extrinsic agrees" in out


def test_synth_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "s.npz"
    code, text, _ = run_cli(capsys, "synth", out, "--size", "small", "--seed", "3", "--outliers", "0.03")
    assert code == 0 and "wrote" in text
    ds = datasets.load(out)
    assert ds.gt_world_T_imu is not None and ds.num_frames == 120


def test_false_turns_an_optional_setting_off_and_a_dump_reads_back_the_same_config(tmp_path, capsys):
    """TOML has no null: ``false`` sets an optional field to None, and the dump writes None as ``false``,
    so a run's config.toml reproduces a config with a default turned off (e.g. `vislam consistency`'s
    ``max_landmarks = None``)."""
    from vislam.bench import config, consistency

    cfg = tmp_path / "c.toml"
    cfg.write_text("[ekf]\nmax_landmarks = false\n[isam2]\nlandmark_prior_scale = false\n")
    loaded = config.resolve(cfg)
    assert loaded.ekf.max_landmarks is None and loaded.isam2.landmark_prior_scale is None
    matched = consistency.matched(config.resolve(), 100)
    dumped = tmp_path / "dumped.toml"
    dumped.write_text(config.to_toml(matched))
    assert config.resolve(dumped) == matched and matched != config.resolve()
    cfg.write_text("[isam2]\nmax_track_sightings = 11.0\n")  # off by default: read as the whole number it takes
    assert config.resolve(cfg).isam2.max_track_sightings == 11 and type(config.resolve(cfg).isam2.max_track_sightings) is int
    cfg.write_text("[ekf]\nmode = false\n")  # not optional: still a type error
    code, _, err = run_cli(capsys, "dump-config", "--config", cfg)
    assert code == 2 and "must be a string" in err


def test_dump_config_roundtrips_and_file_overrides(tmp_path, capsys):
    code, out, _ = run_cli(capsys, "dump-config")
    assert code == 0
    parsed = tomllib.loads(out)
    assert {"noise", "ekf", "isam2"} <= set(parsed)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[noise]\npixel_sigma = 2.5\n")
    code, out, _ = run_cli(capsys, "dump-config", "--config", cfg)
    assert tomllib.loads(out)["noise"]["pixel_sigma"] == 2.5
    code, out, _ = run_cli(capsys, "dump-config", "--preset", "course")
    assert np.isclose(tomllib.loads(out)["noise"]["pixel_sigma"], 10.0)
    assert tomllib.loads(out)["ekf"]["linearisation"] == "standard"
    cfg.write_text("[ekf]\nlinearisation = 'fej'\n")
    code, out, _ = run_cli(capsys, "dump-config", "--config", cfg)
    assert tomllib.loads(out)["ekf"]["linearisation"] == "fej"
    code, out, _ = run_cli(capsys, "dump-config", "--config", cfg, "--linearisation", "invariant")  # the flag wins
    assert tomllib.loads(out)["ekf"]["linearisation"] == "invariant"
    cfg.write_text("[noise]\npixel_sigmaa = 2.5\n")
    code, _, err = run_cli(capsys, "dump-config", "--config", cfg)
    assert code == 2 and "unknown config key 'noise.pixel_sigmaa'" in err


def test_run_deadreckon_equals_independent_integration(tmp_path, capsys):
    out = tmp_path / "dr"
    code, _, _ = run_cli(capsys, "run", "synthetic-small", "--backend", "deadreckon", "--out", out)
    assert code == 0
    t, poses = files.read_tum(out / "deadreckon_trajectory.tum")
    ds = datasets.load("synthetic-small")
    assert np.allclose(t, ds.timestamps)
    # GTSAM's own Expmap and compose, in its own tangent order
    pose = gtsam.Pose3(ds.initial_world_T_imu)
    expected = [pose.matrix()]
    for k in range(1, ds.num_frames):
        tau = ds.timestamps[k] - ds.timestamps[k - 1]
        pose = pose.compose(gtsam.Pose3.Expmap(np.r_[ds.velocities[k - 1, 3:], ds.velocities[k - 1, :3]] * tau))
        expected.append(pose.matrix())
    assert np.allclose(poses, np.array(expected), atol=1e-6)  # TUM keeps 9 decimals
    assert (out / "deadreckon_run.json").is_file() and (out / "config.toml").is_file()


def bad_inputs(tmp_path, drive):
    def npz(name, **changes):
        path = tmp_path / name
        np.savez(path, **course_arrays(drive, **changes))
        return path

    arrays = course_arrays(drive)
    nan_v = arrays["linear_velocity"].copy()
    nan_v[1, 3] = np.inf
    t = arrays["time_stamps"].copy()
    t[0, 10] = t[0, 9]
    text = tmp_path / "text.npz"
    text.write_text("not a zip")
    return {
        "missing file": (tmp_path / "nope.npz", "no such file"),
        "not an npz": (text, "not a readable .npz"),
        "missing key": (npz("nokey.npz", K=None), "lacks key"),
        "inf": (npz("inf.npz", linear_velocity=nan_v), "NaN or inf"),
        "non-increasing time": (npz("time.npz", time_stamps=t), "strictly increasing"),
        "shape mismatch": (npz("shape.npz", linear_velocity=arrays["linear_velocity"][:, :-2]), "shape"),
    }


def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, small_drive):
    for label, (path, message) in bad_inputs(tmp_path, small_drive).items():
        out = tmp_path / f"out-{label.replace(' ', '-')}"
        code, stdout, err = run_cli(capsys, "run", path, "--backend", "deadreckon", "--out", out)
        assert code == 2, label
        assert message in err and err.count("\n") == 1 and "Traceback" not in err, (label, err)
        assert not out.exists(), label
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_console_entry_point_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "vislam.bench.cli", "run", str(tmp_path / "missing.npz"),
                           "--backend", "ekf", "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("vislam: error:") and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("toml, message", [
    ("[noise]\nprocess_noise = [1, 2]\n", "list of 6 numbers"),
    ("[noise]\nprocess_noise = ['a', 2, 3, 4, 5, 6]\n", "list of 6 numbers"),
    ("[ekf]\nretire_after = 2.5\n", "whole number"),
    ("[ekf]\nmode = 'fly'\n", "mode"),
    ("[ekf]\nlinearisation = 'iterated'\n", "linearisation"),
    ("[ekf]\nfej = true\n", "renamed: linearisation = \"fej\""),
    ("[noise]\ninit_max_depth = -1\n", "init_max_depth"),
    ("[noise]\ninit_max_depth = 'far'\n", "init_max_depth"),
    ("[noise]\ninit_sightings = 0\n", "init_sightings must be an integer >= 1"),
    ("[noise]\ninit_sightings = 2.5\n", "whole number"),
    ("[isam2]\nmax_track_sightings = 2.5\n", "whole number"),
    ("[isam2]\nmax_track_sightings = 'ten'\n", "must be a number"),
    ("[noise]\ninit_sightings = 2\ninit_max_depth = 20\n", "set one"),
    ("[noise\n", "not valid TOML"),
    ("[noise]\npixel_sigma = 0\n", "pixel_sigma"),
    ("[isam2]\nfixed_lag = 1\n", "fixed_lag"),
    ("[isam2]\nfactorization = 'LU'\n", "factorization"),
    ("[isam2]\nmin_depth = -1\n", "min_depth must be >= 0"),
    ("[isam2]\nmarginalize_every = 0\n", "marginalize_every must be >= 1"),
    ("[isam2]\nbatch_method = 'lm'\n", "moved: [batch] method"),
    ("[batch]\nmethod = 'gn'\n", "method"),
])
def test_bad_config_is_one_line_exit_2(tmp_path, capsys, toml, message):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    code, _, err = run_cli(capsys, "dump-config", "--config", cfg)
    assert code == 2 and message in err and err.count("\n") == 1


def test_synth_rejects_a_drive_without_frames(tmp_path, capsys):
    code, _, err = run_cli(capsys, "synth", tmp_path / "s.npz", "--frames", "0")
    assert code == 2 and "at least 2 frames" in err and not (tmp_path / "s.npz").exists()
    assert not list(tmp_path.iterdir())


def test_run_json_is_strict_and_records_the_mode(tmp_path, capsys):
    import json

    out = tmp_path / "m"
    assert run_cli(capsys, "run", "synthetic-small", "--backend", "ekf", "--mode", "mapping", "--max-frames", "30",
                   "--out", out)[0] == 0
    text = (out / "ekf_run.json").read_text()
    summary = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert summary["mode"] == "mapping" and summary["config"]["ekf"]["mode"] == "mapping"
    assert tomllib.loads((out / "config.toml").read_text())["ekf"]["mode"] == "mapping"


def test_backend_choices_are_the_runners():
    from vislam.bench import cli, runner

    assert set(cli.BACKENDS) == set(runner.BACKENDS)
