"""Benchmarks of the Dask paths (not tests): the Monte Carlo's speed-up on local workers, and the
scheduler path's overhead per task.

    python bench/scripts/bench_sweep.py montecarlo [--runs 25] [--workers 2]
    python bench/scripts/bench_sweep.py overhead [--tasks 60] [--workers 2]

``montecarlo`` runs `consistency.monte_carlo` (every EKF linearisation, the default drive) on 1 job
here, then on a LocalCluster of ``--workers``, in this process, and prints both walls and the ratio.
``overhead`` sweeps a trivial task (dead reckoning over 2 frames of the small drive, one task per
seed) through a LocalCluster's scheduler address and prints, per task, the wall time beyond the
tasks' own run time: ``(wall * workers - sum of task seconds) / tasks``, cluster start excluded.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def montecarlo(args) -> None:
    from vislam.bench import config, consistency

    cfg = config.resolve()
    walls = {}
    for jobs in (1, args.workers):
        t0 = time.perf_counter()
        mc = consistency.monte_carlo(cfg, args.runs, jobs)
        walls[jobs] = time.perf_counter() - t0
        print(json.dumps({"jobs": jobs, "wall_s": round(walls[jobs], 1),
                          "anees_mean": {k: round(v["anees_mean"], 3) for k, v in mc["summary"].items()}}), flush=True)
    print(json.dumps({"runs": args.runs, "speedup": round(walls[1] / walls[args.workers], 2)}))


def overhead(args) -> None:
    import distributed

    from vislam.bench import sweep

    with tempfile.TemporaryDirectory() as tmp, distributed.LocalCluster(
            n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        spec_path = Path(tmp) / "spec.toml"
        seeds = ", ".join(map(str, range(args.tasks)))
        spec_path.write_text(f'datasets = ["synthetic-small"]\nbackends = ["deadreckon"]\nseeds = [{seeds}]\nmax_frames = 2\n')
        spec = sweep.load_spec(spec_path)
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        counts = sweep.sweep(spec, out, scheduler=cluster.scheduler_address, progress=False)
        wall = time.perf_counter() - t0
        busy = sum(line["seconds"] for line in sweep.read_results(out / sweep.RESULTS))
    print(json.dumps({**counts, "workers": args.workers, "wall_s": round(wall, 2), "task_seconds": round(busy, 2),
                      "overhead_per_task_s": round((wall * args.workers - busy) / args.tasks, 3)}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["montecarlo", "overhead"])
    parser.add_argument("--runs", type=int, default=25)
    parser.add_argument("--tasks", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    (montecarlo if args.what == "montecarlo" else overhead)(args)


if __name__ == "__main__":
    main()
