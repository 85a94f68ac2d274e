"""Sweeps: the SPEC checked before anything runs, the task grid, a real Dask `LocalCluster` giving the
same metrics as a run in this process, a worker killed mid-sweep, resume after a killed sweep, and
the statistics over runs."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import real_file
from vislam.bench import parallel, sweep
from vislam.bench.cli import main
from vislam.core.errors import ClusterError, ConfigError

try:
    import distributed
except ImportError:  # the dask extra is optional: only the tests that start a cluster need it
    distributed = None
needs_dask = pytest.mark.skipif(distributed is None, reason="the dask extra (distributed) is not installed")

# Metrics that depend on the clock or the process, not on the data and config.
TIMED = {"runtime_s", "frame_ms_median", "time_growth", "rss_mb_max"}

SMALL = """
datasets = ["synthetic-small"]
backends = ["deadreckon", "ekf", "isam2"]
seeds = [0, 1]
max_frames = 25
[grid]
"ekf.linearisation" = ["standard", "invariant"]
"""


def write_spec(folder: Path, text: str = SMALL) -> Path:
    path = folder / "spec.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes on loopback, shared by this module's cluster tests."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as c:
        yield c


def metrics_by_key(out: Path) -> dict[str, dict]:
    return {line["key"]: line for line in sweep.read_results(out / sweep.RESULTS)}


@pytest.mark.parametrize("text, message", [
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\nseed = [1]\n', "unknown key(s) seed"),
    ('datasets = []\nbackends = ["ekf"]\n', "'datasets' must be a non-empty list"),
    ('datasets = ["nowhere.npz"]\nbackends = ["ekf"]\n', "no such file or built-in dataset: nowhere.npz"),
    ('datasets = ["synthetic"]\nbackends = ["ekf", "kalman"]\n', "unknown backend(s) kalman"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\n[grid]\n"ekf.lineariastion" = ["fej"]\n',
     "unknown config key 'ekf.lineariastion'"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\n[grid]\n"noise.pixel_sigma" = []\n', "'noise.pixel_sigma' must be a non-empty list"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\n[grid]\n"noise.pixel_sigma" = ["one"]\n', "must be a number"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\nseeds = [0, 0]\n', "'seeds' lists a value twice"),
    ('datasets = ["synthetic"]\nbackends = ["ekf", "ekf"]\n', "'backends' lists a value twice"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\n[grid]\n"noise.pixel_sigma" = [1, 1.0]\n', "'noise.pixel_sigma' lists a value twice"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\n[grid]\npixel_sigma = [1.0]\n', "must be section.key"),
    ('datasets = "synthetic"\n', "'datasets' must be a non-empty list"),
    ('datasets = ["synthetic"]\nbackends = ["ekf"]\nrepair_repeats = 1\n', "'repair_repeats' must be true or false"),
    ('datasets = [\n', "not valid TOML"),
])
def test_a_bad_spec_is_one_line_exit_2_and_nothing_runs(tmp_path, capsys, text, message):
    out = tmp_path / "out"
    code = main(["sweep", str(write_spec(tmp_path, text)), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_tasks_are_the_product_each_backend_over_the_keys_it_reads(tmp_path):
    spec = sweep.load_spec(write_spec(tmp_path, SMALL.replace('"synthetic-small"]', '"synthetic-small", "kitti00-vo"]')
                                      + '"noise.pixel_sigma" = [1.0, 2.0]\n'))
    tasks = sweep.tasks(spec)
    count = {}
    for t in tasks:
        count[(t["dataset"], t["backend"])] = count.get((t["dataset"], t["backend"]), 0) + 1
    # isam2 reads noise.pixel_sigma, not [ekf]: 2 points; the EKF both keys: 4; dead reckoning neither: 1;
    # x 2 seeds (a file: its one run)
    assert count == {("synthetic-small", "deadreckon"): 2, ("synthetic-small", "ekf"): 8, ("synthetic-small", "isam2"): 4,
                     ("kitti00-vo", "deadreckon"): 1, ("kitti00-vo", "ekf"): 4, ("kitti00-vo", "isam2"): 2}
    assert len({t["key"] for t in tasks}) == len(tasks)
    assert all(t["seed"] is None for t in tasks if t["dataset"] == "kitti00-vo")
    assert {t["config"]["noise"]["pixel_sigma"] for t in tasks} == {1.0, 2.0}
    json.dumps(tasks)  # plain data only: nothing but JSON crosses to a worker
    again = sweep.tasks(sweep.load_spec(tmp_path / "spec.toml"))
    assert [t["key"] for t in again] == [t["key"] for t in tasks]


def test_relative_paths_are_the_specs_and_a_base_config_changes_the_keys(tmp_path):
    folder = tmp_path / "specs"
    folder.mkdir()
    assert main(["synth", str(folder / "drive.npz"), "--size", "small", "--frames", "20"]) == 0
    (folder / "base.toml").write_text("[noise]\npixel_sigma = 1.5\n")
    plain = sweep.load_spec(write_spec(folder, 'datasets = ["drive.npz"]\nbackends = ["ekf"]\n'))
    based = sweep.load_spec(write_spec(folder, 'datasets = ["drive.npz"]\nbackends = ["ekf"]\nconfig = "base.toml"\n'))
    assert plain.paths == (str((folder / "drive.npz").resolve()),)
    (a,), (b,) = sweep.tasks(plain), sweep.tasks(based)
    assert b["config"]["noise"]["pixel_sigma"] == 1.5 and a["key"] != b["key"]


def test_grid_keys_may_be_tables_or_dotted_and_the_check_does_not_vary_what_it_sets(tmp_path):
    quoted = sweep.load_spec(write_spec(tmp_path, SMALL))
    for text in (SMALL.replace('"ekf.linearisation"', "ekf.linearisation"),
                 SMALL.replace('[grid]\n"ekf.linearisation"', "[grid.ekf]\nlinearisation")):
        assert [t["key"] for t in sweep.tasks(sweep.load_spec(write_spec(tmp_path, text)))] == \
            [t["key"] for t in sweep.tasks(quoted)]
    spec = sweep.load_spec(write_spec(tmp_path, 'datasets = ["synthetic-small"]\nbackends = ["consistency"]\n'
                                      '[grid]\n"isam2.robust_k" = [1.0, 5.0]\n"ekf.linearisation" = ["standard", "fej"]\n'))
    shared = sweep.tasks(sweep.load_spec(write_spec(tmp_path, 'datasets = ["synthetic-small"]\nbackends = ["consistency"]\n'
                                                    '[grid]\n"ekf.chi2_probability" = [0.99, 0.999]\n')))
    assert len(shared) == 2  # the gate both backends share in the check is the EKF's
    tasks = sweep.tasks(spec)
    assert [t["params"] for t in tasks] == [{"ekf.linearisation": "standard"}, {"ekf.linearisation": "fej"}]


def test_the_checks_matched_configuration_sets_the_keys_it_claims():
    from vislam.bench import config, consistency

    base = config.resolve()
    changed = {"ekf.mode": "mapping", "ekf.posterior_gate": True, "ekf.end_failed_tracks": False, "ekf.max_landmarks": 7, "isam2.robust_k": 9.0, "isam2.robust_kernel": "geman-mcclure",
               "isam2.reprojection_probability": 0.5,
               "isam2.reprojection_floor_px": 3.0, "isam2.right_sigma_ratio": 30.0, "isam2.max_track_sightings": 12, "isam2.relinearize_skip": 7, "isam2.relinearize_threshold": 0.7,
               "isam2.online_covariance_every": 3, "isam2.fixed_lag": 30}
    assert set(changed) == set(consistency.MATCHED_KEYS)
    for key, value in changed.items():
        assert consistency.matched(sweep.configure(base, {key: value}), 100) == consistency.matched(base, 100), key
    assert consistency.matched(sweep.configure(base, {"isam2.robust_k": 9.0}), 100) != sweep.configure(base, {"isam2.robust_k": 9.0})
    assert base.ekf.posterior_gate and not consistency.matched(base, 100).ekf.posterior_gate
    assert base.ekf.end_failed_tracks and not consistency.matched(base, 100).ekf.end_failed_tracks


def test_a_rewritten_data_file_gives_new_keys(tmp_path):
    assert main(["synth", str(tmp_path / "d.npz"), "--size", "small", "--frames", "10"]) == 0
    spec = write_spec(tmp_path, 'datasets = ["d.npz"]\nbackends = ["deadreckon"]\n')
    (before,) = sweep.tasks(sweep.load_spec(spec))
    os.utime(tmp_path / "d.npz", ns=(0, 10**9))
    (after,) = sweep.tasks(sweep.load_spec(spec))
    assert before["key"] != after["key"]


def test_repairing_repeated_frames_is_part_of_a_tasks_key_and_reaches_the_loader(tmp_path, monkeypatch):
    assert main(["synth", str(tmp_path / "d.npz"), "--size", "small", "--frames", "10"]) == 0
    plain = write_spec(tmp_path, 'datasets = ["d.npz"]\nbackends = ["deadreckon"]\n')
    (recorded,) = sweep.tasks(sweep.load_spec(plain))
    (repaired,) = sweep.tasks(sweep.load_spec(write_spec(tmp_path, plain.read_text() + "repair_repeats = true\n")))
    assert not recorded["repair_repeats"] and repaired["repair_repeats"] and recorded["key"] != repaired["key"]
    seen = []
    load = sweep.datasets.load
    monkeypatch.setattr(sweep.datasets, "load", lambda *a, **kw: seen.append(kw["repair_repeats"]) or load(*a, **kw))
    assert sweep.run_task(repaired)["status"] == "ok" and seen == [True]


def test_results_reused_by_a_new_spec_are_reported_under_its_labels(tmp_path):
    out = tmp_path / "out"
    base = 'datasets = ["synthetic-small"]\nbackends = ["ekf"]\nseeds = [0]\nmax_frames = 8\n'
    assert sweep.sweep(sweep.load_spec(write_spec(tmp_path, base)), out, progress=False)["ran"] == 1
    wider = base + '[grid]\n"noise.pixel_sigma" = [1.0, 2.0]\n'  # 1.0 is the default: the task above
    assert sweep.sweep(sweep.load_spec(write_spec(tmp_path, wider)), out, progress=False) == \
        {"tasks": 2, "skipped": 1, "ran": 1, "failed": 0}
    with open(out / "summary.csv") as f:
        assert [r["noise.pixel_sigma"] for r in csv.DictReader(f)] == ["1.0", "2.0"]


def test_one_sweep_at_a_time_in_a_folder_and_its_files_are_readable(tmp_path):
    import fcntl
    import stat

    spec = sweep.load_spec(write_spec(tmp_path, 'datasets = ["synthetic-small"]\nbackends = ["deadreckon"]\nmax_frames = 3\n'))
    out = tmp_path / "out"
    sweep.sweep(spec, out, progress=False)
    mask = os.umask(0)
    os.umask(mask)
    for name in ("summary.csv", "report.md", "report.html", "box_ate_m.png"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o666 & ~mask, name
    with open(out / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ConfigError, match="another vislam sweep is writing"):
            sweep.sweep(spec, out, progress=False)


@pytest.mark.slow
@needs_dask
def test_a_local_cluster_gives_the_metrics_of_a_run_here(tmp_path):
    spec = sweep.load_spec(write_spec(tmp_path))
    here = sweep.sweep(spec, tmp_path / "here", jobs=1, progress=False)
    there = sweep.sweep(spec, tmp_path / "there", jobs=2, progress=False)
    assert here == there == {"tasks": 8, "skipped": 0, "ran": 8, "failed": 0}
    a, b = metrics_by_key(tmp_path / "here"), metrics_by_key(tmp_path / "there")
    assert a.keys() == b.keys()
    workers = {line["worker"] for line in b.values()}
    assert len(workers) == 2 and f"{os.uname().nodename}:{os.getpid()}" not in workers
    for key, line in a.items():
        deterministic = {k: v for k, v in line["metrics"].items() if k not in TIMED}
        assert deterministic.keys() == {k for k in b[key]["metrics"] if k not in TIMED}
        for k, v in deterministic.items():
            assert b[key]["metrics"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), (line["backend"], k)
    by_seed = {line["seed"]: line["metrics"]["ate_m"] for line in a.values() if line["backend"] == "deadreckon"}
    assert by_seed[0] != by_seed[1]  # the seed redraws the drive


def test_the_same_sweep_again_runs_nothing_and_rewrites_the_report(tmp_path):
    spec = sweep.load_spec(write_spec(tmp_path, SMALL.replace('["deadreckon", "ekf", "isam2"]', '["deadreckon"]')))
    assert sweep.sweep(spec, tmp_path / "out", progress=False)["ran"] == 2
    (tmp_path / "out" / "report.md").unlink()
    assert sweep.sweep(spec, tmp_path / "out", progress=False) == {"tasks": 2, "skipped": 2, "ran": 0, "failed": 0}
    assert (tmp_path / "out" / "report.md").exists()


@pytest.mark.slow
def test_a_killed_sweep_resumes_without_redoing_finished_tasks(tmp_path):
    """`vislam sweep` killed (SIGKILL) after its first lines; the same command again runs only the rest."""
    spec = write_spec(tmp_path, SMALL.replace("max_frames = 25", "max_frames = 60"))
    out = tmp_path / "out"
    results = out / sweep.RESULTS
    cmd = [sys.executable, "-m", "vislam.bench.cli", "sweep", str(spec), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and (not results.exists() or len(results.read_text().splitlines()) < 2):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = results.read_text().splitlines()
    assert 2 <= len(before) < 8, "the sweep must be killed mid-way"
    code = subprocess.run(cmd, capture_output=True, text=True)
    assert code.returncode == 0, code.stderr
    assert f"{8 - len(before)} ran, {len(before)} finished before" in code.stdout
    after = results.read_text().splitlines()
    assert after[:len(before)] == before and len(after) == 8
    assert len({json.loads(line)["key"] for line in after}) == 8


def test_a_torn_last_line_is_dropped_so_that_appends_start_a_line(tmp_path):
    path = tmp_path / sweep.RESULTS
    path.write_text('{"key": "a", "status": "ok"}\n{"key": "b", "sta')
    assert [line["key"] for line in sweep.read_results(path)] == ["a"]
    assert path.read_text() == '{"key": "a", "status": "ok"}\n'


@pytest.mark.slow
@needs_dask
def test_a_worker_killed_mid_sweep_still_leaves_complete_results(tmp_path):
    """SIGKILL of a worker while it runs a task: Dask reruns the task elsewhere; every task has its line."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as c, distributed.Client(c) as client:
        spec = sweep.load_spec(write_spec(tmp_path, SMALL.replace("max_frames = 25", "max_frames = 80")))
        counts = {}
        thread = threading.Thread(target=lambda: counts.update(
            sweep.sweep(spec, tmp_path / "out", scheduler=c.scheduler_address, progress=False)))
        thread.start()
        killed = None
        deadline = time.time() + 120
        while killed is None and time.time() < deadline:
            busy = [w for w, keys in client.processing().items() if keys]
            if busy and (tmp_path / "out" / sweep.RESULTS).exists():
                pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed = pid
            time.sleep(0.05)
        thread.join(300)
    assert killed is not None and not thread.is_alive()
    lines = metrics_by_key(tmp_path / "out")
    assert counts == {"tasks": 8, "skipped": 0, "ran": 8, "failed": 0}
    assert len(lines) == 8 and all(line["status"] == "ok" for line in lines.values())
    assert all(f":{killed}" not in line["worker"] for line in lines.values())


def test_summary_groups_by_every_varied_parameter(tmp_path):
    spec = sweep.load_spec(write_spec(tmp_path, SMALL.replace('["deadreckon", "ekf", "isam2"]', '["deadreckon", "ekf"]')))
    sweep.sweep(spec, tmp_path / "out", progress=False)
    lines = list(metrics_by_key(tmp_path / "out").values())
    with open(tmp_path / "out" / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["backend"], r["ekf.linearisation"]) for r in rows] == [
        ("deadreckon", "—"), ("ekf", "standard"), ("ekf", "invariant")]
    for row in rows:
        ate = [line["metrics"]["ate_m"] for line in lines if line["backend"] == row["backend"]
               and line["params"].get("ekf.linearisation", "—") == row["ekf.linearisation"]]
        assert int(row["runs"]) == len(ate) == 2 and row["failed"] == "0"
        for stat, value in (("mean", np.mean(ate)), ("median", np.median(ate)), ("min", min(ate)), ("max", max(ate))):
            assert float(row[f"ate_m_{stat}"]) == pytest.approx(value, rel=1e-12)
    html = (tmp_path / "out" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == sum(1 for p in (tmp_path / "out").glob("box_*.png"))
    assert "src='box_" not in html and "ATE 4-DoF" in html


def test_a_failed_task_is_recorded_and_the_sweep_goes_on(tmp_path):
    """A file that vanishes after the SPEC was checked: its task fails with the dataset's one line, the
    others finish, and the exit code says so."""
    assert main(["synth", str(tmp_path / "gone.npz"), "--size", "small", "--frames", "10"]) == 0
    spec = write_spec(tmp_path, 'datasets = ["gone.npz", "synthetic-small"]\nbackends = ["deadreckon"]\nmax_frames = 10\n')
    checked = sweep.load_spec(spec)
    (tmp_path / "gone.npz").unlink()
    counts = sweep.sweep(checked, tmp_path / "out", progress=False)
    assert counts == {"tasks": 2, "skipped": 0, "ran": 2, "failed": 1}
    failed = [line for line in metrics_by_key(tmp_path / "out").values() if line["status"] == "failed"]
    assert len(failed) == 1 and "DatasetError: no such file" in failed[0]["error"]
    assert "Failed tasks" in (tmp_path / "out" / "report.md").read_text()


@pytest.mark.slow
@needs_dask
def test_the_monte_carlo_on_a_cluster_equals_the_one_here(cluster):
    from vislam.bench import config, consistency

    cfg = config.resolve()
    here = consistency.monte_carlo(cfg, 2, frames=15)
    there = consistency.monte_carlo(cfg, 2, frames=15, scheduler=cluster.scheduler_address)
    for name in consistency.VARIANTS:
        np.testing.assert_allclose(there["anees"][name], here["anees"][name], rtol=1e-9)


def test_without_dask_parallel_runs_say_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(ClusterError, match=r"pip install 'vislam\[dask\]'"), parallel.Pool(jobs=2):
        pass
    with parallel.Pool() as pool:  # one job here needs no Dask
        assert [r for _, r in pool.as_completed(abs, [-1, 2])] == [1, 2]


@needs_dask
def test_an_unreachable_scheduler_is_one_line_exit_2_before_anything_is_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 1)
    out = tmp_path / "out"
    code = main(["sweep", str(write_spec(tmp_path)), "--out", str(out), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_jobs_and_scheduler_exclude_each_other(tmp_path, capsys):
    assert main(["sweep", str(write_spec(tmp_path)), "--out", str(tmp_path / "o"), "--jobs", "2",
                 "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_a_data_file_of_no_known_layout_stops_the_sweep_before_it_starts(tmp_path, capsys):
    np.savez(tmp_path / "odd.npz", stuff=np.zeros(3))
    out = tmp_path / "out"
    code = main(["sweep", str(write_spec(tmp_path, 'datasets = ["odd.npz"]\nbackends = ["ekf"]\n')), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "odd.npz: not a known layout" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_missing_spec_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError):
        sweep.load_spec(tmp_path / "missing.toml")


@needs_dask
def test_local_workers_keep_glibcs_malloc_defaults(monkeypatch):
    """Dask's nanny would give its workers MALLOC_TRIM_THRESHOLD_=65536 (the EKF 1.4x slower: page faults).
    A nanny also sets it in its own process, so a cluster started earlier in the same pytest run leaves it
    here: removed first, as in a fresh shell."""
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with parallel.Pool(jobs=2) as pool:
        seen = dict(pool.as_completed(os.environ.get, ["MALLOC_TRIM_THRESHOLD_", "OPENBLAS_NUM_THREADS"]))
    assert seen == {0: None, 1: "1"}


def test_scheduler_is_a_monte_carlo_flag_of_consistency(capsys):
    assert main(["consistency", "synthetic", "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "--scheduler: only with --runs" in capsys.readouterr().err


def test_the_readmes_spec_is_a_valid_sweep(tmp_path):
    """The README's SPEC, its course file named by where this checkout's ../shared/data is."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (block,) = re.findall(r"```toml\n(datasets = .*?)```", readme, flags=re.S)
    data = real_file("0027.npz")
    spec = sweep.load_spec(write_spec(tmp_path, block.replace('"../shared/data/0027.npz"', json.dumps(str(data)))))
    assert spec.backends == ("deadreckon", "ekf", "isam2", "consistency")
    counts = {}
    for t in sweep.tasks(spec):
        counts[t["backend"]] = counts.get(t["backend"], 0) + 1
    # 3 seeds of synthetic, one run of each file; dead reckoning reads neither grid key, iSAM2 the pixel
    # sigma, the EKF and the check both (2 x 2)
    assert counts == {"deadreckon": 3 + 1 + 1, "isam2": 6 + 2 + 2, "ekf": 12 + 4 + 4, "consistency": 12 + 4 + 4}
