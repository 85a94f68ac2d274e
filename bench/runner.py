"""Runs one backend over a dataset: builds the estimator, times every frame, writes its files.

Backends are chosen from `BACKENDS` (name -> factory), or ``"plugin"``: a user's `vislam.Estimator`
(`vislam.bench.plugin`); estimators never see files or clocks.
"""

from __future__ import annotations

import logging
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vislam.bench import files, plugin
from vislam.bench.config import RunConfig, as_dict, to_toml
from vislam.core import datasets
from vislam.core.datasets import Dataset
from vislam.core.estimation import Estimate, frames
from vislam.filters.ekf import EKF
from vislam.filters.prediction import DeadReckoning
from vislam.smoothers.batch import BatchSmoother
from vislam.smoothers.isam2 import ISAM2Smoother

log = logging.getLogger("vislam")


BACKENDS = {
    "deadreckon": lambda ds, cfg: DeadReckoning(ds.initial_world_T_imu, cfg.noise),
    # cfg.ekf.mode picks the mode; a dataset knows each landmark's last sighting (no re-initialisations)
    "ekf": lambda ds, cfg: EKF(ds.camera, ds.initial_world_T_imu, cfg.noise, cfg.ekf, ds.last_sightings()),
    "isam2": lambda ds, cfg: ISAM2Smoother(ds.camera, ds.initial_world_T_imu, cfg.noise, cfg.isam2),
    "batch": lambda ds, cfg: BatchSmoother(ds.camera, ds.initial_world_T_imu, cfg.noise, cfg.isam2, cfg.batch),
}


@dataclass
class RunResult:
    backend: str
    estimate: Estimate
    frame_seconds: np.ndarray
    runtime_s: float
    peak_rss_mb: float
    frame_failures: int = 0
    label: str = ""  # names the run's files; the backend unless a bench runs one backend twice
    frame_rss_mb: np.ndarray | None = None  # resident set size after each frame
    # a plugin that raised in process(): {"frame": k, "error": "ValueError: boom"}; the estimate and the
    # per-frame arrays then hold frames 0..k-1
    failed: dict | None = None


@dataclass(frozen=True)
class Selection:
    """What of a dataset to use: every ``feature_stride``-th landmark id, at most ``max_frames`` frames of
    ``frame_range`` (start, stop), the truth file to score with (``None``: the one beside the file), and
    whether the tracker's repeated frames are repaired (`vislam.core.datasets.repeats`)."""

    feature_stride: int = 1
    max_frames: int | None = None
    frame_range: tuple[int, int] | None = None
    truth: Path | None = None
    repair_repeats: bool = False


def load_selected(spec, selection: Selection = Selection(), find_truth: bool = True) -> Dataset:
    """A dataset (file or built-in name) with ``selection`` applied (its truth: `vislam.core.datasets.load`);
    a warning when it has repeated frames left as recorded."""
    dataset = datasets.load(spec, feature_stride=selection.feature_stride, max_frames=selection.max_frames,
                            frame_range=selection.frame_range, truth=selection.truth, find_truth=find_truth,
                            repair_repeats=selection.repair_repeats)
    if dataset.repair is None and dataset.repeated_frames:
        log.warning("%s: the feature tracker repeated %d frames and the tracks through them go on at other points "
                    "(used as recorded; --repair-repeated-frames repairs them)", dataset.name, dataset.repeated_frames)
    return dataset


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(dataset: Dataset, backend: str, config: RunConfig, progress: bool | None = None,
        marginal_ids: np.ndarray | None = None, label: str | None = None, estimator=None) -> RunResult:
    """Feed every frame to a fresh estimator, timing each ``process`` call with ``perf_counter``.
    ``label`` names the run's files (default: the backend, or the plugin's class name). Backend
    ``"plugin"`` runs ``estimator`` (a `vislam.Estimator` class or its ``MODULE:CLASS`` spec), built
    with the dataset's camera and first pose and ``config.noise``; an exception it raises at frame k
    stops the run, which comes back ``failed`` with the k poses of its ``result()``
    (`plugin.EstimatorFailed` when it has none to give)."""
    if backend == "plugin":
        cls = plugin.load(estimator) if isinstance(estimator, str) else plugin.check(estimator)
        label = label or plugin.label(cls)
        instance = plugin.build(cls, dataset.camera, dataset.initial_world_T_imu, config.noise)
    else:
        label = label or backend
        instance = BACKENDS[backend](dataset, config)
    show = sys.stderr.isatty() if progress is None else progress
    seconds = np.zeros(dataset.num_frames)
    rss = np.zeros(dataset.num_frames)
    failures, failed = 0, None
    start = time.perf_counter()
    with tqdm(frames(dataset), total=dataset.num_frames, desc=f"{dataset.name} {label}", unit="frame",
              disable=not show, leave=False) as stream:
        for frame in stream:
            t0 = time.perf_counter()
            try:
                instance.process(frame)
            except Exception as exc:
                if backend == "plugin":  # a user's estimator: its failure is not ours to hide
                    failed = {"frame": frame.k, "error": plugin.describe(exc)}
                    break
                if not isinstance(exc, (np.linalg.LinAlgError, FloatingPointError, RuntimeError)):
                    raise
                # vislam's estimators handle their own numerical failures; this is the last line of defence.
                failures += 1
                log.warning("%s %s: frame %d failed (%s); continuing", dataset.name, label, frame.k, exc)
            seconds[frame.k] = time.perf_counter() - t0
            rss[frame.k] = rss_mb()
    if failed is not None:
        return _failed_run(instance, failed, label, seconds, rss, time.perf_counter() - start)
    if backend in ("isam2", "batch") and marginal_ids is not None:
        estimate = instance.result(marginal_ids=marginal_ids)
    elif backend == "plugin":
        estimate = plugin.checked_result(instance, dataset.num_frames, label)
    else:
        estimate = instance.result()
    runtime = time.perf_counter() - start
    if len(estimate.world_T_imu) != dataset.num_frames:  # a failed frame left no pose: the outputs would not line up
        raise RuntimeError(f"{dataset.name} {backend}: {failures} frame(s) failed and {len(estimate.world_T_imu)} poses "
                           f"came back for {dataset.num_frames} frames")
    warn_if_gated(dataset.name, label, estimate.stats)
    return RunResult(backend, estimate, seconds, runtime, peak_rss_mb(), failures, label=label, frame_rss_mb=rss)


def _failed_run(instance, failed: dict, label: str, seconds: np.ndarray, rss: np.ndarray, runtime: float) -> RunResult:
    """The run of a plugin that raised at frame ``k = failed["frame"]``: what its ``result()`` gives for
    frames 0..k-1, or `plugin.EstimatorFailed` when it gives nothing usable."""
    k = failed["frame"]
    try:
        estimate = plugin.checked_result(instance, k, label) if k else None
    except (plugin.EstimatorError, plugin.EstimatorFailed):
        estimate = None
    if estimate is None:
        raise plugin.EstimatorFailed(label, k, failed["error"])
    return RunResult("plugin", estimate, seconds[:k], runtime, peak_rss_mb(), label=label, frame_rss_mb=rss[:k], failed=failed)


GATED_WARNING = 0.2  # fraction of observations rejected by an outlier gate that suggests a wrong noise model


def warn_if_gated(name: str, backend: str, stats: dict) -> None:
    """One warning when an outlier gate rejects a large share of the observations it sees (a too-tight
    noise model); the EKF's gates do not see the sightings of the tracks they ended (`EKFConfig.end_failed_tracks`)."""
    gated = stats.get("gated_chi2", 0) + stats.get("gated_posterior", 0) + stats.get("gated_reprojection", 0)
    total = stats.get("observations", 0) - stats.get("ignored_ended_tracks", 0)
    if total and gated / total > GATED_WARNING:
        log.warning("%s %s: the outlier gate rejected %.0f%% of the observations it tested; the noise model looks too tight "
                    "for this data (fit one with vislam calibrate)", name, backend, 100 * gated / total)


def rss_mb() -> float:
    """Resident set size of this process now (``/proc/self/statm``, pages in RAM; 0 where there is no /proc)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return 0.0


def scaling(seconds: np.ndarray, rss: np.ndarray | None) -> dict:
    """Growth over the drive, first tenth of the frames against the last: mean time per frame (ms) and
    their ratio (flat cost: ~1), and the mean resident memory (MB) with its growth."""
    n = max(1, len(seconds) // 10)
    first, last = 1e3 * float(np.mean(seconds[:n])), 1e3 * float(np.mean(seconds[-n:]))
    out = {"frame_ms_first_tenth": first, "frame_ms_last_tenth": last, "time_growth": last / first if first > 0 else None}
    if rss is not None and np.any(rss > 0):
        out.update(rss_mb_first_tenth=float(np.mean(rss[:n])), rss_mb_last_tenth=float(np.mean(rss[-n:])),
                   rss_growth_mb=float(np.mean(rss[-n:]) - np.mean(rss[:n])))
    return out


def frame_ms(seconds: np.ndarray) -> dict:
    ms = 1e3 * np.asarray(seconds)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def timing(dataset: Dataset, result: RunResult) -> dict:
    """What a run's record and its bench row share: its times, memory, landmarks and counters (a failed
    plugin's of the frames it processed, and no real-time factor)."""
    return {
        "runtime_s": result.runtime_s,
        "frame_ms": frame_ms(result.frame_seconds),
        "scaling": scaling(result.frame_seconds, result.frame_rss_mb),
        "real_time_factor": dataset.duration / result.runtime_s if result.runtime_s > 0 and not result.failed else None,
        "peak_rss_mb": result.peak_rss_mb,
        "frame_failures": result.frame_failures,
        "landmarks": int(len(result.estimate.landmark_ids)),
        "stats": result.estimate.stats,
    }


def run_summary(dataset: Dataset, result: RunResult, config: RunConfig) -> dict:
    """The run record, ``<label>_run.json``; a failed plugin's has ``"failed"`` and its times of the frames it processed."""
    out = {
        "dataset": dataset.statistics(),
        "backend": result.backend,
        "label": result.label,
        "mode": config.ekf.mode if result.backend == "ekf" else result.backend,
        **timing(dataset, result),
        "config": as_dict(config),
    }
    if result.failed:
        out["failed"] = result.failed
    return out


def write_files(folder: Path, dataset: Dataset, result: RunResult, config: RunConfig) -> None:
    """``<label>_trajectory.tum``, ``<label>_landmarks.csv``, ``<label>_run.json`` (+ covariances) in ``folder``;
    of a failed run, the frames it processed."""
    name, est = result.label or result.backend, result.estimate
    stamps = dataset.timestamps[: len(est.world_T_imu)]
    folder.mkdir(parents=True, exist_ok=True)
    files.write_tum(folder / f"{name}_trajectory.tum", stamps, est.world_T_imu)
    if est.smoothed_world_T_imu is not None:
        files.write_tum(folder / f"{name}_smoothed_trajectory.tum", stamps, est.smoothed_world_T_imu)
    files.write_landmarks(folder / f"{name}_landmarks.csv", est.landmark_ids, est.landmarks, est.landmark_cov)
    if est.pose_cov is not None:
        np.savez_compressed(folder / f"{name}_pose_cov.npz", timestamps=stamps, pose_cov=est.pose_cov,
                            **{k: np.asarray(v) for k, v in est.per_frame.items()})
    files.write_json(folder / f"{name}_run.json", run_summary(dataset, result, config))


def write(out: Path, dataset: Dataset, result: RunResult, config: RunConfig) -> None:
    """The files of one run and the resolved ``config.toml``, staged into ``out``."""
    with files.StagedDir(out) as stage:
        write_files(stage, dataset, result, config)
        (stage / "config.toml").write_text(to_toml(config))
