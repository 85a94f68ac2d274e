"""Benchmarks of the iSAM2 backend (run by hand; the bench CLI is elsewhere).

    python bench/scripts/bench_isam2.py [--quick] [--large]

Each run is a fresh subprocess so that its peak RSS is its own. Prints one JSON line per run and a
summary table: wall time, per-frame update median/p95/max, peak RSS, RSS growth per frame, counters,
and ATE (translation RMSE in the truth's world frame, no alignment) against dead reckoning, and the
online estimate's SE(3)-aligned ATE. Each file and drive runs with the default fixed lag; 03.npz also
with full smoothing. ``--large`` adds the 10.npz-sized drive: the default, then full smoothing, stopped
after 30 minutes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"

_CHILD = r"""
import json, resource, sys, time
import numpy as np
from vislam.core.datasets import load, synthetic
from vislam.core.estimation import NoiseModel, frames
from vislam.filters.prediction import DeadReckoning
from vislam.smoothers.config import ISAM2Config
from vislam.smoothers.isam2 import ISAM2Smoother
from vislam.bench import metrics, runner

spec = json.loads({spec!r})
if spec["data"].startswith("synthetic:"):
    _, preset, seed, outliers = spec["data"].split(":")
    d = synthetic.generate(synthetic.preset(preset, seed=int(seed), outlier_fraction=float(outliers)))
else:
    d = load(spec["data"])
noise = NoiseModel(**{{k: tuple(v) if isinstance(v, list) else v for k, v in spec.get("noise", {{}}).items()}})
sm = ISAM2Smoother(d.camera, d.initial_world_T_imu, noise, ISAM2Config(**spec.get("config", {{}})))
ms, rss = [], []
t0 = time.perf_counter()
for fr in frames(d):
    t = time.perf_counter()
    sm.process(fr)
    ms.append(1e3 * (time.perf_counter() - t))
    if fr.k % 10 == 0:
        rss.append((fr.k, runner.rss_mb()))
t1 = time.perf_counter()
est = sm.result()
wall = time.perf_counter() - t0
ms = np.array(ms)
k_, r_ = np.array(rss).T
half = k_ >= k_.max() / 2
out = dict(data=spec["data"], config=spec.get("config", {{}}), frames=d.num_frames, wall_s=round(wall, 2),
           result_s=round(time.perf_counter() - t1, 3),
           frame_ms=dict(median=round(float(np.median(ms)), 2), p95=round(float(np.percentile(ms, 95)), 1), max=round(float(ms.max()), 1)),
           peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           rss_growth_kb_per_frame=round(float(np.polyfit(k_[half], r_[half], 1)[0]) * 1024, 1) if half.sum() > 2 else None,
           live_factors_end=int(est.per_frame["live_factors"][-1]),
           scaling=runner.scaling(ms / 1e3, None),  # first vs last tenth of the frames
           stats={{k: v for k, v in est.stats.items() if isinstance(v, int) and v}})
if d.gt_world_T_imu is not None:
    dr = DeadReckoning(d.initial_world_T_imu, noise)
    for fr in frames(d):
        dr.process(fr)
    ate = lambda P: float(np.sqrt(np.mean(np.sum((P[d.gt_frames, :3, 3] - d.gt_world_T_imu[:, :3, 3]) ** 2, 1))))
    a_dr = ate(dr.result().world_T_imu)
    out.update(ate_dr=round(a_dr, 4), ate_online=round(ate(est.world_T_imu), 4), ate_smoothed=round(ate(est.smoothed_world_T_imu), 4),
               ate_se3_online=round(metrics.ate(est.world_T_imu[d.gt_frames], d.gt_world_T_imu, "se3"), 4),
               ratio_online=round(ate(est.world_T_imu) / a_dr, 3), ratio_smoothed=round(ate(est.smoothed_world_T_imu) / a_dr, 3))
print(json.dumps(out))
"""


def run(spec: dict, timeout_s: float | None = None) -> dict:
    """One run in a fresh subprocess; one that takes longer than ``timeout_s`` is stopped and reported."""
    code = _CHILD.format(spec=json.dumps(spec))
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"data": spec["data"], "config": spec.get("config", {}), "error": f"did not finish in {timeout_s:.0f} s"}
    if proc.returncode != 0:
        return {"data": spec["data"], "config": spec.get("config", {}), "error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    quick = "--quick" in sys.argv
    specs = []
    for f in sorted(DATA.glob("*.npz")):
        specs.append({"data": str(f)})
    specs.append({"data": str(DATA / "03.npz"), "config": {"fixed_lag": 0}})
    seeds = range(2) if quick else range(5)
    inflated = [10 * x for x in (9e-4, 1e-4, 1e-4, 2.5e-7, 2.5e-7, 2.5e-7)]
    for outliers in ("0.0", "0.03"):
        for seed in seeds:
            specs.append({"data": f"synthetic:default:{seed}:{outliers}"})
            specs.append({"data": f"synthetic:default:{seed}:{outliers}", "noise": {"process_noise": inflated}})
    if "--large" in sys.argv:  # the size of 10.npz
        specs.append({"data": "synthetic:large:0:0.0"})  # ~2 min, flat per-frame time
        specs.append({"data": "synthetic:large:0:0.0", "config": {"fixed_lag": 0}, "timeout_s": 1800})  # stopped after 30 min
    for spec in specs:
        res = run({k: v for k, v in spec.items() if k != "timeout_s"}, spec.get("timeout_s"))
        res["noise"] = spec.get("noise", {})
        print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
