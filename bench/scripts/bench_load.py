"""Benchmark: loading a course-layout file the size of 10.npz (T=3026, M~13.3k, ~70 observations/frame).

Writes the synthetic `large` preset once (a dense (4, M, T) float64 features member of ~1 GB,
streamed), then loads it in a fresh process and reports wall time and peak RSS of that process, beside the\nbaseline of reading the dense array with ``np.load`` (also in a fresh process).
Targets: under 10 s and under 1.5 GB. Run: ``python bench/scripts/bench_load.py [--keep FILE]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from vislam.core import datasets
ds = datasets.load(sys.argv[1])
print(json.dumps({"load_s": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  **ds.statistics()}))
"""
# Baseline: what the course's own loader does, np.load(...)["features"] as one dense array.
BASELINE = """
import json, resource, sys, time
import numpy as np
t0 = time.perf_counter()
features = np.load(sys.argv[1])["features"]
print(json.dumps({"load_s": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def measure(code: str, path: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    return json.loads(out.stdout)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, default=None, help="write/reuse the file here instead of a temp dir")
    args = parser.parse_args()
    from vislam.core.datasets import synthetic

    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "large.npz"
        if not path.exists():
            t0 = time.perf_counter()
            synthetic.save(synthetic.generate(synthetic.preset("large"), name="large"), path)
            print(f"wrote {path} ({path.stat().st_size / 1e6:.0f} MB compressed) in {time.perf_counter() - t0:.1f} s")
        result = measure(CHILD, path)
        baseline = measure(BASELINE, path)
    M, T = result["landmarks"], result["frames"]
    print(f"dense features: 4 x {M} x {T} float64 = {4 * M * T * 8 / 1e9:.2f} GB")
    print(f"load: {result['load_s']:.2f} s, peak RSS {result['peak_rss_mb']:.0f} MB "
          f"(targets 10 s, 1500 MB), {result['observations']} observations")
    print(f"baseline np.load(...)['features']: {baseline['load_s']:.2f} s, peak RSS {baseline['peak_rss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
