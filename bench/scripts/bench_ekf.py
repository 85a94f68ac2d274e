"""Benchmarks of the SE(3) EKF (not tests): a real file's wall time and peak RSS, synthetic accuracy.

    python bench/scripts/bench_ekf.py real ../shared/data/03.npz [--noise course] [--threads 1] [--linearisation invariant]
    python bench/scripts/bench_ekf.py synthetic [--seeds 0 1 2 3] [--linearisation fej]

``real`` runs full SLAM on every feature (with the dataset's last sightings, as the bench does; e.g.
the 10.npz-sized drive of ``vislam synth large.npz --size large``) and prints one JSON line: load and filter wall time, peak
RSS (``getrusage``, the whole process) and the filter's counters. ``synthetic`` runs dead reckoning,
mapping and SLAM on seeded drives with and without 3% outliers and prints ATE (translation RMSE in
the truth's world frame) and the mapping-only landmark error.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["real", "synthetic"])
    parser.add_argument("path", nargs="?", default=str(Path(__file__).resolve().parents[3] / "shared/data/03.npz"))
    parser.add_argument("--noise", choices=["default", "course"], default="default")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--linearisation", choices=["standard", "fej", "invariant"], default="standard",
                        help="EKFConfig.linearisation")
    parser.add_argument("--threads", default="1", help="BLAS threads (the matrices are small: threads only contend)")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = args.threads  # before numpy loads
    (real if args.what == "real" else synthetic_runs)(args)


def noise_model(name: str, linearisation: str = "standard"):
    from vislam.core.estimation import NoiseModel
    from vislam.filters.ekf import EKFConfig

    if name == "course":  # write-up values: per step at 10 Hz -> per second x10; pixel variance 100
        return (NoiseModel(process_noise=(1.0, 0.1, 0.1, 1e-4, 1e-4, 1e-3), pixel_sigma=10.0, prior_sigma=(1e-3**0.5,) * 6),
                EKFConfig(landmark_init="constant", landmark_init_var=5e-3, linearisation=linearisation))
    return NoiseModel(), EKFConfig(linearisation=linearisation)


def run(dataset, noise, config):
    from vislam.core.estimation import frames
    from vislam.filters.ekf import EKF

    ekf = EKF(dataset.camera, dataset.initial_world_T_imu, noise, config, dataset.last_sightings())  # as the bench runs it
    for frame in frames(dataset):
        ekf.process(frame)
    return ekf.result()


def real(args) -> None:
    import resource

    import numpy as np

    from vislam.core import datasets

    t0 = time.perf_counter()
    dataset = datasets.load(args.path)
    t1 = time.perf_counter()
    noise, config = noise_model(args.noise, args.linearisation)
    est = run(dataset, noise, config)
    t2 = time.perf_counter()
    print(json.dumps({
        "data": Path(args.path).name, "noise": args.noise, "linearisation": args.linearisation, "frames": dataset.num_frames,
        "landmarks_in_file": dataset.num_landmarks, "load_s": round(t1 - t0, 3), "filter_s": round(t2 - t1, 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "max_state_dim": int(est.per_frame["state_dim"].max()),
        "anis": float(est.per_frame["nis"].sum() / max(1, est.per_frame["nis_dof"].sum())),
        "all_finite": bool(np.all(np.isfinite(est.world_T_imu)) and np.all(np.isfinite(est.pose_cov))),
        **est.stats}))


def synthetic_runs(args) -> None:
    import numpy as np

    from vislam.core.datasets import synthetic
    from vislam.filters.ekf import EKFConfig

    noise, config = noise_model(args.noise, args.linearisation)
    for outliers in (0.0, 0.03):
        for seed in args.seeds:
            data = synthetic.generate(synthetic.preset("default", seed=seed, frames=args.frames, outlier_fraction=outliers))
            row = {"seed": seed, "outliers": outliers}
            for mode in ("deadreckon", "mapping", "slam"):
                t = time.perf_counter()
                est = run(data, noise, EKFConfig(**{**vars(config), "mode": mode}))
                err = est.world_T_imu[:, :3, 3] - data.gt_world_T_imu[:, :3, 3]
                row[f"{mode}_ate_m"] = round(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), 4)
                row[f"{mode}_s"] = round(time.perf_counter() - t, 2)
                if mode != "deadreckon":
                    lm = np.linalg.norm(est.landmarks - data.gt_landmarks[est.landmark_ids], axis=1)
                    row[f"{mode}_landmark_median_m"] = round(float(np.median(lm)), 4)
                    row[f"{mode}_landmark_rmse_m"] = round(float(np.sqrt(np.mean(lm**2))), 4)
            row["slam_over_deadreckon"] = round(row["slam_ate_m"] / row["deadreckon_ate_m"], 3)
            print(json.dumps(row))


if __name__ == "__main__":
    main()
