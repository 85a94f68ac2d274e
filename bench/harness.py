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

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bench import config as config_mod  # noqa: E402
from bench import files, metrics, plots, report, runner  # noqa: E402
from core import chi2, datasets  # noqa: E402
from core.datasets import Dataset  # noqa: E402

# The built-in default, with a feature stride each: kitti00-vo keeps ~1,300 landmarks in view, where
# the EKF's joint covariance costs ~1 s per frame (113 s in all); every 3rd id keeps it to seconds.
DEFAULT_DATA = {"synthetic": 1, "kitti00-vo": 3}
BENCH_BACKENDS = ("deadreckon", "ekf", "isam2")
D2_DOF = 6


def run_all(loaded: dict[str, Dataset], cfg, jobs: int) -> dict[str, dict[str, runner.RunResult]]:
    """Each (dataset, backend) in its own spawned process, ``jobs`` at a time (the EKF in SLAM mode)."""
    ctx = multiprocessing.get_context("spawn")
    cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode="slam"))
    results: dict[str, dict[str, runner.RunResult]] = {s: {} for s in loaded}
    with futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool:
        todo = {pool.submit(runner.run, ds, b, cfg): (s, b) for s, ds in loaded.items() for b in BENCH_BACKENDS}
        for fut in futures.as_completed(todo):
            spec, backend = todo[fut]
            results[spec][backend] = fut.result()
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
        "real_time_factor": dataset.duration / result.runtime_s if result.runtime_s > 0 else None,
        "peak_rss_mb": result.peak_rss_mb,
        "ate_m": None, "ate_se3_m": None, "rpe_m": None,
        "landmarks": int(len(est.landmark_ids)),
        "frame_failures": result.frame_failures,
        "stats": est.stats,
    }
    if dataset.gt_world_T_imu is not None:
        ref = dataset.gt_world_T_imu
        out["ate_m"] = metrics.ate(est.world_T_imu, ref, "4dof")
        out["ate_se3_m"] = metrics.ate(est.world_T_imu, ref, "se3")
        out["rpe_m"] = metrics.rpe(est.world_T_imu, ref, metrics.rpe_delta(ref))
        out["rotation_error_deg_median"] = float(np.degrees(np.median(metrics.rotation_errors(est.world_T_imu[:, :3, :3], ref[:, :3, :3]))))
        if est.smoothed_world_T_imu is not None:
            out["ate_smoothed_m"] = metrics.ate(est.smoothed_world_T_imu, ref, "4dof")
        if est.pose_cov is not None and dataset.gt_kind == "ground truth":
            out["nees_mean"] = float(np.mean(metrics.pose_d2(est.world_T_imu, est.pose_cov, ref)))
        if dataset.gt_landmarks is not None and len(est.landmark_ids):
            err = np.linalg.norm(est.landmarks - dataset.gt_landmarks[est.landmark_ids], axis=1)
            out["landmark_error_median_m"] = float(np.median(err))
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
    save(fig, "trajectories", "Top-down trajectories of every backend with the EKF's and iSAM2's landmarks.")

    if dataset.gt_world_T_imu is not None:
        fig, ax = plt.subplots(figsize=(7.5, 4))
        plots.error_vs_distance(ax, dataset.gt_world_T_imu, poses, dataset.gt_kind)
        save(fig, "error_vs_distance", f"Position error against travelled distance, vs the {dataset.gt_kind}.")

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
        "duration_s": stats["duration_s"], "release": stats["release"], "ground_truth": dataset.gt_kind,
        "backends": {b: backend_metrics(dataset, results[b]) for b in BENCH_BACKENDS},
        "comparison": comp,
    }, series


def default_out() -> Path:
    return Path("results") / dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def main(args) -> int:
    cfg = config_mod.from_args(args)
    if args.data:
        strides = {s: args.feature_stride for s in args.data}
    else:
        strides = {s: k if args.feature_stride == 1 else args.feature_stride for s, k in DEFAULT_DATA.items()}
    if args.jobs < 1:
        raise datasets.DatasetError(f"--jobs must be >= 1, got {args.jobs}")
    loaded = {s: runner.load_selected(s, args, feature_stride=k) for s, k in strides.items()}
    names = [d.name for d in loaded.values()]
    if len(set(names)) != len(names):
        raise datasets.DatasetError(f"two datasets share a name ({', '.join(names)}): rename one")
    results = run_all(loaded, cfg, args.jobs)
    out = args.out or default_out()
    summary = {"datasets": {}, "preset": args.preset, "config": config_mod.as_dict(cfg), "machine": {"cpus": os.cpu_count()}}
    figs = {}
    with files.StagedDir(out) as stage:
        for spec, dataset in loaded.items():
            res = results[spec]
            summary["datasets"][dataset.name], series = dataset_metrics(dataset, res)
            summary["datasets"][dataset.name]["feature_stride"] = strides[spec]
            for r in res.values():
                runner.write_files(stage / dataset.name, dataset, r, cfg)
            figs[dataset.name] = figures(stage, dataset, res, series)
        files.write_json(stage / "metrics.json", summary)
        (stage / "config.toml").write_text(config_mod.to_toml(cfg))
        report.write(stage, summary, figs)
    if args.out is None:
        latest = out.parent / "latest"
        if latest.is_symlink() or not latest.exists():
            latest.unlink(missing_ok=True)
            latest.symlink_to(out.name)
    print(report.console_table(summary))
    print(f"report: {out / 'report.html'}")
    return 0
