"""`vislam bench`: dead reckoning, the EKF and iSAM2 on each dataset; metrics, figures and a report.

Beside them, a user's `vislam.Estimator` (``--estimator``), compared with iSAM2 in place of vislam's
EKF, and trajectories of other programs read from TUM files (``--compare``), scored as the backends.
Every backend runs in a fresh process (spawned), so its peak RSS is its own; ``--jobs N`` runs N
of them at once. The parent computes the metrics from the estimates it gets back, writes each
backend's files, the figures, ``metrics.json``, ``report.md`` and ``report.html``, all staged so that
a failed bench leaves nothing half-written.
"""

from __future__ import annotations

import concurrent.futures as futures
import dataclasses
import datetime as dt
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vislam.bench import config as config_mod  # noqa: E402
from vislam.bench import calibrate, files, metrics, plots, plugin, provenance, report, runner  # noqa: E402
from vislam.core import chi2, datasets  # noqa: E402
from vislam.core.datasets import Dataset, truth  # noqa: E402
from vislam.core.errors import ConfigError  # noqa: E402
from vislam.core.estimation import Estimate  # noqa: E402

# The built-in default, with a feature stride each: kitti00-vo keeps ~1,300 landmarks in view, where
# the EKF's joint covariance costs ~1 s per frame (113 s in all); every 3rd id keeps it to seconds.
DEFAULT_DATA = {"synthetic": 1, "kitti00-vo": 3}
D2_DOF = 6
BUILTIN_LABELS = ("deadreckon", "ekf", "ekf_invariant", "ekf_standard", "isam2")  # what `bench_runs` may name its runs
# every key of a backend's row, None where it has no value (a failed estimator, a --compare trajectory)
ROW_KEYS = ("runtime_s", "frame_ms", "scaling", "real_time_factor", "peak_rss_mb", "ate_m", "ate_se3_m", "armse_m",
            "armse_frames", "rpe_m", "landmarks", "frame_failures", "stats")


@dataclass(frozen=True)
class Trajectory:
    """A trajectory of another program, read with ``--compare``: its file, the frames it covers (n,) and
    its poses there (n, 4, 4), anchored as `vislam.core.datasets.truth.trajectory` says."""

    file: Path
    frames: np.ndarray
    poses: np.ndarray


def bench_runs(cfg: config_mod.RunConfig, estimator: str | None = None) -> dict[str, tuple[str, config_mod.RunConfig]]:
    """Label -> (backend, config) of a bench: dead reckoning, the EKF as configured (the one compared with
    iSAM2 unless there is a user's estimator), iSAM2, beside them the invariant EKF (``ekf_invariant``),
    or the standard one (``ekf_standard``) when the configured EKF is the invariant one, and the
    ``MODULE:CLASS`` spec ``estimator`` (backend ``"plugin"``) under its class name."""
    cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode="slam"))
    other = "standard" if cfg.ekf.linearisation == "invariant" else "invariant"
    runs = {"deadreckon": ("deadreckon", cfg), "ekf": ("ekf", cfg),
            f"ekf_{other}": ("ekf", dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, linearisation=other))),
            "isam2": ("isam2", cfg)}
    if estimator is not None:
        label = plugin.label(plugin.load(estimator))
        if label in BUILTIN_LABELS:
            raise plugin.EstimatorError(f"estimator {estimator}: its class name {label!r} is the label of one of vislam's "
                                        f"runs ({', '.join(BUILTIN_LABELS)}): rename the class")
        runs[label] = ("plugin", cfg)
    return runs


def run_all(loaded: dict[str, Dataset], runs: dict[str, dict[str, tuple[str, config_mod.RunConfig]]], jobs: int,
            estimator: str | None = None) -> dict[str, dict[str, runner.RunResult | plugin.EstimatorFailed]]:
    """Each run of ``runs`` (per dataset, `bench_runs`: label -> backend and config) in its own spawned
    process, ``jobs`` at a time; the user's estimator, named by its spec, is loaded in its own process
    too. A user's estimator that gave nothing to keep is its `plugin.EstimatorFailed`."""
    ctx = multiprocessing.get_context("spawn")
    results: dict[str, dict] = {s: dict.fromkeys(runs[s]) for s in loaded}
    with futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool:
        todo = {pool.submit(runner.run, ds, backend, run_cfg, label=label,
                            estimator=estimator if backend == "plugin" else None): (s, label)
                for s, ds in loaded.items() for label, (backend, run_cfg) in runs[s].items()}
        for fut in futures.as_completed(todo):
            spec, label = todo[fut]
            try:
                results[spec][label] = fut.result()
            except plugin.EstimatorFailed as exc:
                results[spec][label] = exc
    return results


def fit_all(loaded: dict[str, Dataset], cfg: config_mod.RunConfig, jobs: int) -> dict[str, calibrate.Calibration]:
    """Each dataset's noise fitted from its own data (as `vislam calibrate`), here when ``jobs`` is 1, else
    in spawned processes, ``jobs`` at a time (the fits are independent)."""
    settings = calibrate.settings(cfg)
    if jobs == 1 or len(loaded) == 1:
        return {name: calibrate.fit([ds], cfg.noise, settings) for name, ds in loaded.items()}
    ctx = multiprocessing.get_context("spawn")
    with futures.ProcessPoolExecutor(max_workers=min(jobs, len(loaded)), mp_context=ctx) as pool:
        todo = {name: pool.submit(calibrate.fit, [ds], cfg.noise, settings, False) for name, ds in loaded.items()}
        return {name: fut.result() for name, fut in todo.items()}


def finished(results: dict) -> dict[str, runner.RunResult]:
    """The runs that went to the end (not a user's estimator that failed)."""
    return {b: r for b, r in results.items() if isinstance(r, runner.RunResult) and not r.failed}


def compared_label(results: dict) -> str:
    """The run compared with iSAM2: the user's estimator when it went to the end, else vislam's EKF."""
    return next((b for b, r in finished(results).items() if r.backend == "plugin"), "ekf")


def comparison(ekf: runner.RunResult, sm: runner.RunResult) -> tuple[dict, metrics.Differences]:
    """EKF (or the user's estimator) against the smoother's online estimate: trajectory, per-pose d2,
    map on common ids; the d2 figures are None without its covariances."""
    e, s = ekf.estimate, sm.estimate
    diff = metrics.ekf_vs_smoother(e, s)
    smoothed = s.smoothed_world_T_imu if s.smoothed_world_T_imu is not None else s.world_T_imu
    lm_d2, dist = diff.landmark_d2, diff.landmark_distance
    has_pose, has_map = e.pose_cov is not None, e.landmark_cov is not None and lm_d2.size
    out = {
        "estimator": ekf.label,
        "traj_rmse_m": float(np.sqrt(np.mean(diff.position**2))),
        "traj_max_m": float(diff.position.max()),
        "traj_rmse_vs_smoothed_m": float(np.sqrt(np.mean(np.sum((e.world_T_imu[:, :3, 3] - smoothed[:, :3, 3]) ** 2, 1)))),
        "landmark_median_m": float(np.median(dist)) if dist.size else None,
        "landmark_within_3sigma": float(np.mean(lm_d2 <= 9.0)) if has_map else None,
        "landmark_d2_median": float(np.median(lm_d2)) if has_map else None,
        "common_landmarks": int(diff.landmark_ids.size),
        "d2_median": float(np.median(diff.pose_d2)) if has_pose else None,
        "d2_p95": float(np.percentile(diff.pose_d2, 95)) if has_pose else None,
    }
    return out, diff


def backend_metrics(dataset: Dataset, result: runner.RunResult | plugin.EstimatorFailed) -> dict:
    """A run's row of ``backends``. A user's estimator that failed has ``"failed"`` and no scores (its
    poses are not the drive's): its times up to the failure, or nothing when it kept nothing."""
    if isinstance(result, plugin.EstimatorFailed):
        return {**dict.fromkeys(ROW_KEYS), "failed": {"frame": result.frame, "error": result.error}}
    est = result.estimate
    out = {**dict.fromkeys(ROW_KEYS), **runner.timing(dataset, result)}
    if result.failed:
        return {**out, "failed": result.failed}
    if "nis" in est.per_frame and est.per_frame["nis_dof"].sum():
        # NIS per degree of freedom over the drive: 1 for a filter whose innovations match its covariance
        out["nis_per_dof"] = float(est.per_frame["nis"].sum() / est.per_frame["nis_dof"].sum())
    if dataset.gt_world_T_imu is not None:
        out.update(metrics.truth_metrics(dataset, est))
    return out


def trajectory_metrics(dataset: Dataset, trajectory: Trajectory) -> dict:
    """The row of a ``--compare`` trajectory: the truth metrics of the backends on the frames it and the
    truth cover (``armse_frames``); no runtime."""
    row = {**dict.fromkeys(ROW_KEYS), "file": str(trajectory.file)}
    if dataset.gt_world_T_imu is None:
        return row
    covered = np.isin(dataset.gt_frames, trajectory.frames)
    if covered.any():
        full = np.full((dataset.num_frames, 4, 4), np.nan)  # truth_metrics reads the poses of the truth's frames
        full[trajectory.frames] = trajectory.poses
        scored = dataclasses.replace(dataset, gt_world_T_imu=dataset.gt_world_T_imu[covered], gt_frames=dataset.gt_frames[covered])
        row.update(metrics.truth_metrics(scored, Estimate(full, np.zeros(0, dtype=np.int64), np.zeros((0, 3)))))
    return row


def figures(stage: Path, dataset: Dataset, results: dict, compared: str, series: metrics.Differences,
            trajectories: dict[str, Trajectory]) -> list[tuple[str, str]]:
    """The PNGs of one dataset; returns (file name, caption) pairs. ``compared``: the run compared with
    iSAM2 (``series``: its differences); the figures of pose covariances show it if it has them, else
    vislam's EKF. ``trajectories`` (the ``--compare`` files) are in the trajectory and error figures."""
    name, t = dataset.name, dataset.timestamps - dataset.timestamps[0]
    runs = finished(results)
    sm = runs["isam2"].estimate
    with_cov = compared if runs[compared].estimate.pose_cov is not None else "ekf"
    cov_series = series if with_cov == compared else metrics.ekf_vs_smoother(runs["ekf"].estimate, sm)
    who, who_cov = (("EKF" if b == "ekf" else b) for b in (compared, with_cov))
    poses = {b: r.estimate.world_T_imu for b, r in runs.items()}
    if sm.smoothed_world_T_imu is not None:
        poses["isam2 smoothed"] = sm.smoothed_world_T_imu
    out = []

    def save(fig, key, caption):
        fname = f"{name}_{key}.png"
        fig.tight_layout()
        fig.savefig(stage / fname, dpi=110)
        plt.close(fig)
        out.append((fname, caption))

    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    traj = {**poses, **{label: tr.poses for label, tr in trajectories.items()}}
    if dataset.gt_world_T_imu is not None:
        traj = {dataset.gt_kind: dataset.gt_world_T_imu, **traj}
    plots.trajectories_top_down(ax, traj, {compared: runs[compared].estimate.landmarks, "isam2": sm.landmarks})
    save(fig, "trajectories", f"Top-down trajectories of every backend with the {who}'s and iSAM2's landmarks"
         + (f", and the {dataset.gt_kind} (dashed)." if dataset.gt_world_T_imu is not None else "."))

    if dataset.gt_world_T_imu is not None:
        gt_frames = dataset.gt_frames
        curves = {b: (np.arange(len(gt_frames)), T[gt_frames]) for b, T in poses.items()}
        for label, tr in trajectories.items():
            rows = np.flatnonzero(np.isin(gt_frames, tr.frames))
            if rows.size:
                curves[label] = (rows, tr.poses[np.searchsorted(tr.frames, gt_frames[rows])])
        fig, ax = plt.subplots(figsize=(7.5, 4))
        plots.error_vs_distance(ax, dataset.gt_world_T_imu, curves, dataset.gt_kind)
        save(fig, "error_vs_distance", f"Position error against travelled distance, vs the {dataset.truth}.")

    fig, axes = plt.subplots(4, 1, figsize=(7.5, 7), sharex=True)
    cov_est = runs[with_cov].estimate
    plots.envelope(axes, t, cov_est.world_T_imu, cov_est.pose_cov, sm.world_T_imu, who_cov)
    save(fig, "envelope", f"{who_cov} 3σ envelope against the {who_cov} − iSAM2 (online) difference, per component.")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    plots.runtime(a1, a2, t, {b: r.frame_seconds for b, r in runs.items()})
    save(fig, "runtime", "Per-frame processing time (log scale) and cumulative time against real time.")

    fig, ax = plt.subplots(figsize=(7.5, 4))
    plots.landmark_histogram(ax, series.landmark_distance, who)
    save(fig, "landmarks", f"Histogram of the {who} − iSAM2 landmark distance on common ids.")

    fig, ax = plt.subplots(figsize=(7.5, 4))
    lo, hi = chi2.quantile(0.025, D2_DOF), chi2.quantile(0.975, D2_DOF)
    plots.d2_over_time(ax, t, cov_series.pose_d2, lo, hi, D2_DOF, who_cov)
    save(fig, "d2", f"Per-pose d² of the {who_cov} against iSAM2's online estimate with the χ²(6) 95% band.")
    return out


def dataset_metrics(dataset: Dataset, results: dict, compared: str,
                    trajectories: dict[str, Trajectory]) -> tuple[dict, metrics.Differences]:
    """One dataset's block of metrics.json: its statistics, a row per run and per ``--compare``
    trajectory, and the comparison of the ``compared`` run with iSAM2."""
    stats = dataset.statistics()
    comp, series = comparison(results[compared], results["isam2"])
    backends = {b: backend_metrics(dataset, r) for b, r in results.items()}
    backends.update({label: trajectory_metrics(dataset, tr) for label, tr in trajectories.items()})
    return {
        "frames": stats["frames"], "landmarks": stats["landmarks"], "observations": stats["observations"],
        "duration_s": stats["duration_s"], "release": stats["release"], "ground_truth": dataset.truth,
        "repeated_frames": stats["repeated_frames"], "repeats_repaired": stats["repeats_repaired"],
        "landmarks_split_off": stats["landmarks_split_off"],
        "backends": backends,
        "comparison": comp,
    }, series


def default_out() -> Path:
    return Path("results") / dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def default_datasets(selection: runner.Selection = runner.Selection()) -> list[Dataset]:
    """The built-in default (`DEFAULT_DATA`), each at its own feature stride unless ``selection`` sets one."""
    return [runner.load_selected(name, dataclasses.replace(selection, feature_stride=stride if selection.feature_stride == 1
                                                           else selection.feature_stride))
            for name, stride in DEFAULT_DATA.items()]


def bench(loaded: Sequence[Dataset], cfg: config_mod.RunConfig, out: Path, jobs: int = 1, calibrate_noise: bool = False,
          preset: str = "default", argv: list[str] | None = None, estimator: str | None = None,
          compare: dict[str, Path] | None = None) -> dict:
    """Every run of `bench_runs` on each dataset, ``jobs`` processes at a time; writes ``metrics.json``, the
    figures, ``report.md``/``report.html`` and each run's files into ``out`` (staged: all or nothing) and
    returns the summary that ``metrics.json`` holds. ``calibrate_noise``: fit each dataset's ``[noise]``
    from its own data first (as `vislam calibrate`); ``preset`` names the config's base in the report; ``argv``
    is the command line after ``vislam`` (recorded with the version in ``"provenance"``). ``estimator``: the
    ``MODULE:CLASS`` spec of a user's `vislam.Estimator`, run beside the backends and compared with iSAM2
    (a failure of it marks its row ``"failed"``; the bench is written all the same). ``compare``: label ->
    TUM file of another program's trajectory of the one dataset, scored as the backends."""
    if jobs < 1:
        raise ConfigError(f"jobs must be >= 1, got {jobs}")
    names = [d.name for d in loaded]
    if not loaded or len(set(names)) != len(names):
        raise datasets.DatasetError(f"the bench needs datasets with distinct names, got {', '.join(names) or 'none'}")
    labels = bench_runs(cfg, estimator)  # the estimator loads, under a label of its own, before anything runs
    compare = compare or {}
    if compare and len(loaded) != 1:
        raise ConfigError("compare: the trajectory files are of one dataset; bench exactly one with them")
    taken = {*labels, "isam2 smoothed", loaded[0].gt_kind}  # the runs' and the figures' curves (the truth's kind)
    for label in compare:
        if label in taken:
            raise ConfigError(f"compare: {label!r} names a run or a curve of the bench already; name the file otherwise")
    trajectories = {label: Trajectory(Path(path), *truth.trajectory(path, loaded[0])) for label, path in compare.items()}
    by_name = {d.name: d for d in loaded}
    made = provenance.describe(argv)  # the code as it is when the runs start
    configs, fits = {name: cfg for name in by_name}, {}
    if calibrate_noise:
        fits = fit_all(by_name, cfg, jobs)
        for name in by_name:
            configs[name] = calibrate.apply(cfg, fits[name])
            print(f"{name}: " + calibrate.describe(fits[name]).replace("\n", "\n  "))
    runs = {name: bench_runs(configs[name], estimator) for name in by_name}  # label -> (backend, config), per dataset
    results = run_all(by_name, runs, jobs, estimator)
    summary = {"datasets": {}, "provenance": made, "preset": preset, "calibrated": bool(calibrate_noise),
               "config": config_mod.as_dict(cfg), "machine": {"cpus": os.cpu_count()}}
    figs = {}
    with files.StagedDir(out) as stage:
        for name, dataset in by_name.items():
            res, compared = results[name], compared_label(results[name])
            summary["datasets"][name], series = dataset_metrics(dataset, res, compared, trajectories)
            summary["datasets"][name]["feature_stride"] = dataset.feature_stride
            if name in fits:
                summary["datasets"][name]["calibration"] = fits[name].summary()
                (stage / name).mkdir(parents=True, exist_ok=True)
                (stage / name / "noise.toml").write_text(calibrate.toml_text(fits[name], [name]))
            for label, r in res.items():
                if isinstance(r, runner.RunResult):  # a failed estimator's frames too, if it kept any
                    runner.write_files(stage / name, dataset, r, runs[name][label][1])
            figs[name] = figures(stage, dataset, res, compared, series, trajectories)
        files.write_json(stage / "metrics.json", summary)
        (stage / "config.toml").write_text(config_mod.to_toml(cfg))
        report.write(stage, summary, figs)
    return summary


def link_latest(out: Path) -> None:
    """``results/latest`` -> the newest timestamped bench (a real directory of that name is left alone)."""
    latest = out.parent / "latest"
    if latest.is_symlink() or not latest.exists():
        latest.unlink(missing_ok=True)
        latest.symlink_to(out.name)
