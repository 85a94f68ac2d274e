"""`vislam bench` end to end on a small drive: the DESIGN.md keys, figures, and metrics that match the files."""

import json
import re

import numpy as np
import pytest
from vislam.bench import files, metrics
from vislam.bench.cli import main
from vislam.core import datasets

KEYS_BACKEND = {"runtime_s", "frame_ms", "peak_rss_mb", "ate_m", "rpe_m", "landmarks"}
KEYS_COMPARISON = {"traj_rmse_m", "traj_max_m", "landmark_median_m", "landmark_within_3sigma", "d2_median"}


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "run"
    assert main(["bench", "synthetic-small", "--max-frames", "80", "--out", str(out), "--jobs", "2", "--calibrate"]) == 0
    return out


def test_metrics_json_has_the_contract_keys(bench_dir):
    summary = json.loads((bench_dir / "metrics.json").read_text())
    d = summary["datasets"]["synthetic-small"]
    assert d["frames"] == 80 and d["landmarks"] > 0 and d["observations"] > 0 and d["duration_s"] > 0
    assert set(d["backends"]) == {"deadreckon", "ekf", "ekf_invariant", "isam2"}
    assert d["backends"]["ekf"]["nis_per_dof"] > 0 and d["backends"]["isam2"]["ate_smoothed_m"] is not None
    for m in d["backends"].values():
        assert KEYS_BACKEND <= set(m) and {"median", "p95", "max"} == set(m["frame_ms"])
        assert m["ate_m"] is not None and m["peak_rss_mb"] > 0
        g = m["scaling"]  # first against last tenth of the 80 frames
        assert g["frame_ms_first_tenth"] > 0 and np.isclose(g["time_growth"], g["frame_ms_last_tenth"] / g["frame_ms_first_tenth"])
        assert 0 < g["rss_mb_first_tenth"] <= g["rss_mb_last_tenth"] + 50
    assert KEYS_COMPARISON <= set(d["comparison"])
    assert 0.0 <= d["comparison"]["landmark_within_3sigma"] <= 1.0


def test_calibrated_bench_records_and_uses_the_fitted_noise(bench_dir):
    summary = json.loads((bench_dir / "metrics.json").read_text())
    fit = summary["datasets"]["synthetic-small"]["calibration"]
    assert summary["calibrated"] and len(fit["process_noise"]) == 6 and fit["pixel_sigma"] > 0
    run = json.loads((bench_dir / "synthetic-small" / "isam2_run.json").read_text())
    assert run["config"]["noise"]["pixel_sigma"] == fit["pixel_sigma"]
    other = json.loads((bench_dir / "synthetic-small" / "ekf_invariant_run.json").read_text())["config"]["ekf"]
    assert other["linearisation"] == "invariant" and other["mode"] == "slam"  # each run records its own settings
    assert "Noise fitted from the data" in (bench_dir / "report.md").read_text()
    assert (bench_dir / "synthetic-small" / "noise.toml").is_file()


def test_metrics_are_what_the_written_files_give(bench_dir):
    summary = json.loads((bench_dir / "metrics.json").read_text())["datasets"]["synthetic-small"]
    truth = datasets.load("synthetic-small", max_frames=80).gt_world_T_imu
    poses = {}
    for backend in ("deadreckon", "ekf", "ekf_invariant", "isam2"):
        t, poses[backend] = files.read_tum(bench_dir / "synthetic-small" / f"{backend}_trajectory.tum")
        m = summary["backends"][backend]
        assert np.isclose(metrics.ate(poses[backend], truth, "4dof"), m["ate_m"], rtol=1e-6, atol=1e-8)
        assert np.isclose(metrics.ate(poses[backend], truth, "se3"), m["ate_se3_m"], rtol=1e-6, atol=1e-8)
    diff = np.linalg.norm(poses["ekf"][:, :3, 3] - poses["isam2"][:, :3, 3], axis=1)
    assert np.isclose(np.sqrt(np.mean(diff**2)), summary["comparison"]["traj_rmse_m"], rtol=1e-6, atol=1e-8)
    ids, _ = files.read_landmarks(bench_dir / "synthetic-small" / "ekf_landmarks.csv")
    assert len(ids) == summary["backends"]["ekf"]["landmarks"]


def test_report_is_self_contained_with_every_figure(bench_dir):
    html = (bench_dir / "report.html").read_text()
    pngs = sorted(p.name for p in bench_dir.glob("*.png"))
    assert len(pngs) == 6  # trajectories, error, envelope, runtime, landmarks, d2
    assert html.count("data:image/png;base64,") == len(pngs)
    assert not re.search(r"""(src|href)=['"](?!data:)""", html), "the HTML must not reference external files"
    md = (bench_dir / "report.md").read_text()
    assert all(name in md for name in pngs)
    assert (bench_dir / "config.toml").is_file()
    assert "Huber kernel (k = 2.8" in md and "χ²(4) 0.999 quantile" in md  # where the backends differ
    assert not any(p.name.startswith(".") for p in bench_dir.parent.iterdir()), "staging folder left behind"


def test_bench_is_a_library_call(tmp_path):
    from vislam.bench import config, harness, runner

    dataset = runner.load_selected("synthetic-small", runner.Selection(feature_stride=2, max_frames=30))
    summary = harness.bench([dataset], config.resolve(), tmp_path / "lib", jobs=2)
    assert json.loads((tmp_path / "lib" / "metrics.json").read_text()) == json.loads(json.dumps(summary))
    assert summary["datasets"]["synthetic-small"]["feature_stride"] == 2 and summary["datasets"]["synthetic-small"]["frames"] == 30
    with pytest.raises(datasets.DatasetError, match="distinct names"):
        harness.bench([dataset, dataset], config.resolve(), tmp_path / "twice")
    assert not (tmp_path / "twice").exists()


def test_the_reports_outlier_note_says_whether_the_ekf_tests_its_posterior_residuals_and_ends_tracks():
    from vislam.bench import report

    base = {"ekf": {"chi2_probability": 0.999}, "isam2": {"robust_k": 2.8, "reprojection_probability": 0.999,
                                                          "reprojection_floor_px": 10.0}, "noise": {}}
    on = report.robust_note({**base, "ekf": {**base["ekf"], "posterior_gate": True}})
    off = report.robust_note({**base, "ekf": {**base["ekf"], "posterior_gate": False}})
    assert "residual at the updated estimate" in on and "residual at the updated estimate" not in off
    ends = report.robust_note({**base, "ekf": {**base["ekf"], "posterior_gate": True, "end_failed_tracks": True}})
    assert "ends that landmark's track" in ends and "ends that landmark's track" not in on
    assert "pixel noise, and ends" in ends and "quantile, while iSAM2" in off


def test_the_scoreboard_has_a_row_per_dataset_with_each_backends_armse_and_ate(tmp_path, capsys):
    """Two datasets, one without truth: the scoreboard ends the console output and the report, with
    the figures metrics.json holds."""
    out = tmp_path / "two"
    no_truth = tmp_path / "no_truth.npz"
    assert main(["synth", str(no_truth), "--size", "small"]) == 0
    with np.load(no_truth) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("gt_")}
    np.savez(no_truth, **arrays)
    capsys.readouterr()
    assert main(["bench", "synthetic-small", str(no_truth), "--max-frames", "30", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    summary = json.loads((out / "metrics.json").read_text())
    board = text.split("Scoreboard")[1].splitlines()[1:]
    header, rows = board[0].split(), {line.split()[0]: line for line in board[1:] if line.strip()}
    assert header[:2] == ["dataset", "truth"] and set(rows) == {"synthetic-small", "no_truth"}
    m = summary["datasets"]["synthetic-small"]["backends"]
    for backend in ("deadreckon", "ekf", "ekf_invariant", "isam2"):
        assert f"{m[backend]['armse_m']:.3g} / {m[backend]['ate_m']:.3g}" in rows["synthetic-small"], backend
        assert m[backend]["armse_frames"] == 30
    assert rows["no_truth"].split()[1] == "none" and "—" in rows["no_truth"]
    assert "Scoreboard" in (out / "report.md").read_text()


def test_metrics_json_names_the_version_and_the_command_that_made_it(bench_dir):
    import subprocess

    made = json.loads((bench_dir / "metrics.json").read_text())["provenance"]
    assert made["command"] == f"vislam bench synthetic-small --max-frames 80 --out {bench_dir} --jobs 2 --calibrate"
    assert made["version"] == __import__("importlib.metadata").metadata.version("vislam")
    head = subprocess.run(["git", "rev-parse", "--short=7", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout: the commit, marked when tracked files differ from it
        assert made["commit"].split("+")[0] == head.stdout.strip()
    assert made["command"] in (bench_dir / "report.md").read_text()


def _scoreboard_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "scripts" / "scoreboard.py"
    spec = importlib.util.spec_from_file_location("scoreboard", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_scoreboard_script_writes_the_bench_figures_between_its_markers(bench_dir, tmp_path):
    script = _scoreboard_script()
    doc = tmp_path / "experiments.md"
    doc.write_text("# Experiments\n\nbefore\n<!-- scoreboard:calibrated -->\nstale\n<!-- /scoreboard:calibrated -->\nafter\n")
    assert script.main([str(bench_dir), "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert "stale" not in text and text.startswith("# Experiments\n\nbefore\n") and text.endswith("after\n")
    summary = json.loads((bench_dir / "metrics.json").read_text())
    assert summary["provenance"]["command"] in text and summary["provenance"]["version"] in text
    row = next(line for line in text.splitlines() if line.startswith("| synthetic-small |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    m = summary["datasets"]["synthetic-small"]["backends"]
    assert cells[1] == "80" and "paper SWF" not in text  # no published figures for this drive
    assert cells[2:] == [f"{script._f(m[b]['armse_m'])} / {script._f(m[b]['ate_m'])}" for b in ("deadreckon", "ekf", "ekf_invariant", "isam2")]
    assert script.main([str(bench_dir), "--doc", str(doc)]) == 0 and doc.read_text() == text  # regenerated, the same
    doc.write_text(text + "<!-- scoreboard:mine -->\n<!-- /scoreboard:mine -->\n")
    assert script.main([f"mine={bench_dir}", "--doc", str(doc)]) == 0 and doc.read_text().count(row) == 2


def test_the_scoreboard_script_refuses_a_document_without_its_markers(bench_dir, tmp_path, capsys):
    doc = tmp_path / "experiments.md"
    doc.write_text("# Experiments\n")
    assert _scoreboard_script().main([str(bench_dir), "--doc", str(doc)]) == 2
    assert "no '<!-- scoreboard:calibrated -->'" in capsys.readouterr().err and doc.read_text() == "# Experiments\n"



def test_the_fits_of_several_datasets_run_in_parallel_as_they_run_here():
    """`bench --calibrate --jobs N` fits the datasets in N processes: each fit is the one made here (to the
    last digits a process's floating-point reductions may change)."""
    import dataclasses

    from vislam.bench import config, harness

    small = datasets.load("synthetic-small")
    loaded = {"first": dataclasses.replace(small.select(max_frames=60), name="first"),
              "later": dataclasses.replace(small.select(frame_range=(40, 110)), name="later")}
    cfg = config.resolve()
    parallel, here = harness.fit_all(loaded, cfg, jobs=2), harness.fit_all(loaded, cfg, jobs=1)
    assert list(parallel) == list(loaded)
    for name in loaded:
        a, b = parallel[name], here[name]
        assert (a.iterations, a.right_sigma_ratio, a.robust_kernel) == (b.iterations, b.right_sigma_ratio, b.robust_kernel)
        for field in ("process_noise", "pixel_sigma", "velocity_bias"):
            np.testing.assert_allclose(getattr(a.noise, field), getattr(b.noise, field), rtol=1e-9, atol=1e-15)
    assert parallel["first"].noise != parallel["later"].noise  # each from its own data
