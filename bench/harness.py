"""`vislam bench`: dead reckoning, the EKF and iSAM2 on each dataset; metrics, figures and a report.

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
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vislam.bench import config as config_mod  # noqa: E402
from vislam.bench import calibrate, files, metrics, plots, provenance, report, runner  # noqa: E402
from vislam.core import chi2, datasets  # noqa: E402
from vislam.core.datasets import Dataset  # noqa: E402
from vislam.core.errors import ConfigError  # noqa: E402

# The built-in default, with a feature stride each: kitti00-vo keeps ~1,300 landmarks in view, where
# the EKF's joint covariance costs ~1 s per frame (113 s in all); every 3rd id keeps it to seconds.
DEFAULT_DATA = {"synthetic": 1, "kitti00-vo": 3}
D2_DOF = 6


def bench_runs(cfg: config_mod.RunConfig) -> dict[str, tuple[str, config_mod.RunConfig]]:
    """Label -> (backend, config) of a bench: dead reckoning, the EKF as configured (the one compared with
    iSAM2), iSAM2, and beside them the invariant EKF (``ekf_invariant``), or the standard one
    (``ekf_standard``) when the configured EKF is the invariant one."""
    cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode="slam"))
    other = "standard" if cfg.ekf.linearisation == "invariant" else "invariant"
    return {"deadreckon": ("deadreckon", cfg), "ekf": ("ekf", cfg),
            f"ekf_{other}": ("ekf", dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, linearisation=other))),
            "isam2": ("isam2", cfg)}


def run_all(loaded: dict[str, Dataset], configs: dict[str, config_mod.RunConfig], jobs: int) -> dict[str, dict[str, runner.RunResult]]:
    """Each (dataset, backend) in its own spawned process, ``jobs`` at a time, with that dataset's
    config (the EKF in SLAM mode)."""
    ctx = multiprocessing.get_context("spawn")
    results: dict[str, dict[str, runner.RunResult]] = {s: dict.fromkeys(bench_runs(configs[s])) for s in loaded}
    with futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool:
        todo = {pool.submit(runner.run, ds, backend, run_cfg, label=label): (s, label)
                for s, ds in loaded.items() for label, (backend, run_cfg) in bench_runs(configs[s]).items()}
        for fut in futures.as_completed(todo):
            spec, label = todo[fut]
            results[spec][label] = fut.result()
    return results


def comparison(ekf: runner.RunResult, sm: runner.RunResult) -> tuple[dict, metrics.Differences]:
    """EKF against the smoother's online estimate: trajectory, per-pose d2, map on common ids."""
    e, s = ekf.estimate, sm.estimate
    diff = metrics.ekf_vs_smoother(e, s)
    smoothed = s.smoothed_world_T_imu if s.smoothed_world_T_imu is not None else s.world_T_imu
    lm_d2, dist = diff.landmark_d2, diff.landmark_distance
    out = {
        "traj_rmse_m": float(np.sqrt(np.mean(diff.position**2))),
        "traj_max_m": float(diff.position.max()),
        "traj_rmse_vs_smoothed_m": float(np.sqrt(np.mean(np.sum((e.world_T_imu[:, :3, 3] - smoothed[:, :3, 3]) ** 2, 1)))),
        "landmark_median_m": float(np.median(dist)) if dist.size else None,
        "landmark_within_3sigma": float(np.mean(lm_d2 <= 9.0)) if lm_d2.size else None,
        "landmark_d2_median": float(np.median(lm_d2)) if lm_d2.size else None,
        "common_landmarks": int(diff.landmark_ids.size),
        "d2_median": float(np.median(diff.pose_d2)),
        "d2_p95": float(np.percentile(diff.pose_d2, 95)),
    }
    return out, diff


def backend_metrics(dataset: Dataset, result: runner.RunResult) -> dict:
    est = result.estimate
    out = {
        "runtime_s": result.runtime_s,
        "frame_ms": runner.frame_ms(result.frame_seconds),
        "scaling": runner.scaling(result.frame_seconds, result.frame_rss_mb),
        "real_time_factor": dataset.duration / result.runtime_s if result.runtime_s > 0 else None,
        "peak_rss_mb": result.peak_rss_mb,
        "ate_m": None, "ate_se3_m": None, "armse_m": None, "armse_frames": None, "rpe_m": None,
        "landmarks": int(len(est.landmark_ids)),
        "frame_failures": result.frame_failures,
        "stats": est.stats,
    }
    if "nis" in est.per_frame and est.per_frame["nis_dof"].sum():
        # NIS per degree of freedom over the drive: 1 for a filter whose innovations match its covariance
        out["nis_per_dof"] = float(est.per_frame["nis"].sum() / est.per_frame["nis_dof"].sum())
    if dataset.gt_world_T_imu is not None:
        out.update(metrics.truth_metrics(dataset, est))
    return out


def figures(stage: Path, dataset: Dataset, results: dict[str, runner.RunResult], series: metrics.Differences) -> list[tuple[str, str]]:
    """The PNGs of one dataset; returns (file name, caption) pairs."""
    name, t = dataset.name, dataset.timestamps - dataset.timestamps[0]
    ekf, sm = results["ekf"].estimate, results["isam2"].estimate
    poses = {b: r.estimate.world_T_imu for b, r in results.items()}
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
    traj = dict(poses)
    if dataset.gt_world_T_imu is not None:
        traj = {dataset.gt_kind: dataset.gt_world_T_imu, **traj}
    plots.trajectories_top_down(ax, traj, {"ekf": ekf.landmarks, "isam2": sm.landmarks})
    save(fig, "trajectories", "Top-down trajectories of every backend with the EKF's and iSAM2's landmarks"
         + (f", and the {dataset.gt_kind} (dashed)." if dataset.gt_world_T_imu is not None else "."))

    if dataset.gt_world_T_imu is not None:
        fig, ax = plt.subplots(figsize=(7.5, 4))
        plots.error_vs_distance(ax, dataset.gt_world_T_imu, {b: T[dataset.gt_frames] for b, T in poses.items()}, dataset.gt_kind)
        save(fig, "error_vs_distance", f"Position error against travelled distance, vs the {dataset.truth}.")

    fig, axes = plt.subplots(4, 1, figsize=(7.5, 7), sharex=True)
    plots.envelope(axes, t, ekf.world_T_imu, ekf.pose_cov, sm.world_T_imu)
    save(fig, "envelope", "EKF 3σ envelope against the EKF − iSAM2 (online) difference, per component.")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    plots.runtime(a1, a2, t, {b: r.frame_seconds for b, r in results.items()})
    save(fig, "runtime", "Per-frame processing time (log scale) and cumulative time against real time.")

    fig, ax = plt.subplots(figsize=(7.5, 4))
    plots.landmark_histogram(ax, series.landmark_distance)
    save(fig, "landmarks", "Histogram of the EKF − iSAM2 landmark distance on common ids.")

    fig, ax = plt.subplots(figsize=(7.5, 4))
    lo, hi = chi2.quantile(0.025, D2_DOF), chi2.quantile(0.975, D2_DOF)
    plots.d2_over_time(ax, t, series.pose_d2, lo, hi, D2_DOF)
    save(fig, "d2", "Per-pose d² of the EKF against iSAM2's online estimate with the χ²(6) 95% band.")
    return out


def dataset_metrics(dataset: Dataset, results: dict[str, runner.RunResult]) -> tuple[dict, metrics.Differences]:
    stats = dataset.statistics()
    comp, series = comparison(results["ekf"], results["isam2"])
    return {
        "frames": stats["frames"], "landmarks": stats["landmarks"], "observations": stats["observations"],
        "duration_s": stats["duration_s"], "release": stats["release"], "ground_truth": dataset.truth,
        "repeated_frames": stats["repeated_frames"], "repeats_repaired": stats["repeats_repaired"],
        "landmarks_split_off": stats["landmarks_split_off"],
        "backends": {b: backend_metrics(dataset, r) for b, r in results.items()},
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
          preset: str = "default", argv: list[str] | None = None) -> dict:
    """Every run of `bench_runs` on each dataset, ``jobs`` processes at a time; writes ``metrics.json``, the
    figures, ``report.md``/``report.html`` and each run's files into ``out`` (staged: all or nothing) and
    returns the summary that ``metrics.json`` holds. ``calibrate_noise``: fit each dataset's ``[noise]``
    from its own data first (as `vislam calibrate`); ``preset`` names the config's base in the report; ``argv``
    is the command line after ``vislam`` (recorded with the version in ``"provenance"``)."""
    if jobs < 1:
        raise ConfigError(f"jobs must be >= 1, got {jobs}")
    names = [d.name for d in loaded]
    if not loaded or len(set(names)) != len(names):
        raise datasets.DatasetError(f"the bench needs datasets with distinct names, got {', '.join(names) or 'none'}")
    by_name = {d.name: d for d in loaded}
    made = provenance.describe(argv)  # the code as it is when the runs start
    configs, fits = {name: cfg for name in by_name}, {}
    if calibrate_noise:
        for name, dataset in by_name.items():  # the noise of each dataset fitted from its own data
            fits[name] = calibrate.fit([dataset], cfg.noise, calibrate.settings(cfg))
            configs[name] = calibrate.apply(cfg, fits[name])
            print(f"{name}: " + calibrate.describe(fits[name]).replace("\n", "\n  "))
    results = run_all(by_name, configs, jobs)
    summary = {"datasets": {}, "provenance": made, "preset": preset, "calibrated": bool(calibrate_noise),
               "config": config_mod.as_dict(cfg), "machine": {"cpus": os.cpu_count()}}
    figs = {}
    with files.StagedDir(out) as stage:
        for name, dataset in by_name.items():
            res = results[name]
            summary["datasets"][name], series = dataset_metrics(dataset, res)
            summary["datasets"][name]["feature_stride"] = dataset.feature_stride
            if name in fits:
                summary["datasets"][name]["calibration"] = fits[name].summary()
                (stage / name).mkdir(parents=True, exist_ok=True)
                (stage / name / "noise.toml").write_text(calibrate.toml_text(fits[name], [name]))
            runs = bench_runs(configs[name])
            for label, r in res.items():
                runner.write_files(stage / name, dataset, r, runs[label][1])
            figs[name] = figures(stage, dataset, res, series)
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
