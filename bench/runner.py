"""Runs one backend over a dataset: builds the estimator, times every frame, writes its files.

Backends are chosen from `BACKENDS` (name -> factory); estimators never see files or clocks.
"""

from __future__ import annotations

import logging
import resource
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench import files
from bench.config import RunConfig, as_dict, to_toml
from core.datasets import Dataset
from core.estimation import Estimate, Estimator, frames
from filters.ekf import EKF
from filters.prediction import DeadReckoning
from smoothers.isam2 import BatchSmoother, ISAM2Smoother

log = logging.getLogger("vislam")
MODES = ("slam", "mapping", "deadreckon")


def _ekf(dataset: Dataset, config: RunConfig, mode: str) -> Estimator:
    return EKF(dataset.camera, dataset.initial_world_T_imu, config.noise, replace(config.ekf, mode=mode))


BACKENDS = {
    "deadreckon": lambda ds, cfg, mode: DeadReckoning(ds.initial_world_T_imu, cfg.noise),
    "ekf": _ekf,
    "isam2": lambda ds, cfg, mode: ISAM2Smoother(ds.camera, ds.initial_world_T_imu, cfg.noise, cfg.isam2),
    "batch": lambda ds, cfg, mode: BatchSmoother(ds.camera, ds.initial_world_T_imu, cfg.noise, cfg.isam2),
}


@dataclass
class RunResult:
    backend: str
    mode: str
    estimate: Estimate
    frame_seconds: np.ndarray
    runtime_s: float
    peak_rss_mb: float
    frame_failures: int = 0
    summary: dict = field(default_factory=dict)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(dataset: Dataset, backend: str, config: RunConfig, mode: str = "slam", progress: bool | None = None,
        marginal_ids: np.ndarray | None = None) -> RunResult:
    """Feed every frame to a fresh estimator, timing each ``process`` call with ``perf_counter``."""
    estimator = BACKENDS[backend](dataset, config, mode)
    show = sys.stderr.isatty() if progress is None else progress
    seconds = np.zeros(dataset.num_frames)
    failures = 0
    start = time.perf_counter()
    stream = tqdm(frames(dataset), total=dataset.num_frames, desc=f"{dataset.name} {backend}", unit="frame",
                  disable=not show, leave=False)
    for frame in stream:
        t0 = time.perf_counter()
        try:
            estimator.process(frame)
        except (np.linalg.LinAlgError, FloatingPointError, RuntimeError) as exc:
            # The estimators handle their own numerical failures; this is the last line of defence.
            failures += 1
            log.warning("%s %s: frame %d failed (%s); continuing", dataset.name, backend, frame.k, exc)
        seconds[frame.k] = time.perf_counter() - t0
    if backend in ("isam2", "batch") and marginal_ids is not None:
        estimate = estimator.result(marginal_ids=marginal_ids)
    else:
        estimate = estimator.result()
    runtime = time.perf_counter() - start
    return RunResult(backend, mode, estimate, seconds, runtime, peak_rss_mb(), failures)


def frame_ms(seconds: np.ndarray) -> dict:
    ms = 1e3 * np.asarray(seconds)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def run_summary(dataset: Dataset, result: RunResult, config: RunConfig) -> dict:
    est = result.estimate
    return {
        "dataset": dataset.statistics(),
        "backend": result.backend,
        "mode": result.mode,
        "runtime_s": result.runtime_s,
        "frame_ms": frame_ms(result.frame_seconds),
        "real_time_factor": dataset.duration / result.runtime_s if result.runtime_s > 0 else None,
        "peak_rss_mb": result.peak_rss_mb,
        "frame_failures": result.frame_failures,
        "landmarks": int(len(est.landmark_ids)),
        "stats": est.stats,
        "config": as_dict(config),
    }


def write(out: Path, dataset: Dataset, result: RunResult, config: RunConfig) -> None:
    """``<backend>_trajectory.tum``, ``<backend>_landmarks.csv``, ``<backend>_run.json`` (+ covariances)."""
    name, est = result.backend, result.estimate
    with files.StagedDir(out) as stage:
        files.write_tum(stage / f"{name}_trajectory.tum", dataset.timestamps, est.world_T_imu)
        if est.smoothed_world_T_imu is not None:
            files.write_tum(stage / f"{name}_smoothed_trajectory.tum", dataset.timestamps, est.smoothed_world_T_imu)
        files.write_landmarks(stage / f"{name}_landmarks.csv", est.landmark_ids, est.landmarks, est.landmark_cov)
        if est.pose_cov is not None:
            np.savez_compressed(stage / f"{name}_pose_cov.npz", timestamps=dataset.timestamps, pose_cov=est.pose_cov,
                                **{k: np.asarray(v) for k, v in est.per_frame.items()})
        files.write_json(stage / f"{name}_run.json", run_summary(dataset, result, config))
        (stage / "config.toml").write_text(to_toml(config))
