"""Benchmark: `vislam bench --calibrate` on the upstream drives (Clement et al., CRV 2015), its wall time
and each backend's ARMSE beside the paper's published figures.

Runs ``vislam bench FILES --calibrate --jobs 2`` in a fresh process (every backend, each drive's noise
fitted from its own data), then prints a row per drive: the paper's IMU-only and sliding-window filter
ARMSE (where it published the drive), dead reckoning on the raw velocities, and the bench's backends.
vislam's ARMSE is over every frame with truth; the paper's over frames 0..kEnd (the last 10 frames
left out), so ours is the stricter. The paper's figures are `vislam.core.datasets.utias.PUBLISHED_ARMSE`. Target: under 60 s for the three drives of ``../shared/data/utias``.
Run: ``python bench/scripts/bench_upstream.py ../shared/data/utias/*.mat``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

def raw_dead_reckoning(path: str) -> float:
    """ARMSE of dead reckoning on the measured velocities, no bias removed."""
    from vislam.bench import config, metrics, runner
    from vislam.core import datasets

    ds = datasets.load(path)
    est = runner.run(ds, "deadreckon", config.resolve(), progress=False).estimate
    return metrics.truth_metrics(ds, est)["armse_m"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    args = parser.parse_args()
    from vislam.core.datasets import utias
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "vislam.bench.cli", "bench", *args.files, "--calibrate", "--jobs", "2",
                        "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        summary = json.loads((out / "metrics.json").read_text())
    print(f"vislam bench --calibrate --jobs 2 on {len(args.files)} drives: {wall:.1f} s (target 60 s)")
    labels = ["deadreckon", "ekf", "ekf_invariant", "isam2"]
    print("| drive | frames | paper IMU only | paper SWF | dead reckoning (raw) | " + " | ".join(f"{b} (calibrated)" for b in labels) + " |")
    print("|---" * (5 + len(labels)) + "|")
    for path, (name, d) in zip(args.files, summary["datasets"].items()):
        published = utias.PUBLISHED_ARMSE.get(name, {})
        imu, swf = published.get("imu_only"), published.get("swf")
        cells = [f"{d['backends'][b]['armse_m']:.3f}" for b in labels]
        paper = [f"{v:.3f}" if v is not None else "—" for v in (imu, swf)]
        print(f"| {name} | {d['frames']} | {' | '.join(paper)} | {raw_dead_reckoning(path):.3f} | {' | '.join(cells)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
