"""Consistency of the EKF with the smoother, and Monte Carlo NEES against ground truth.

`compare` checks one run: per-pose ``d2`` of the EKF against the smoother's online estimate
(median <= 1, 95th percentile <= chi2(6) 95% = 12.59), the fraction of common landmarks with
``d2 <= 9`` (>= 90%), and the trajectory difference small against the travelled distance. Each
failed check says what drifted. `monte_carlo` runs seeds of the synthetic generator and returns the
ANEES over time of each EKF linearisation (`VARIANTS`) with its two-sided 95% chi-square bounds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from bench import metrics
from core import chi2
from core.estimation import Estimate

D2_MEDIAN_MAX = 1.0
D2_P95_MAX = 12.59  # chi2(6) 95%
LANDMARK_FRACTION_MIN = 0.90
TRAJ_RMSE_FRACTION_MAX = 0.01  # of the travelled distance
VARIANTS = ("standard", "fej", "invariant")  # the EKF linearisations of the Monte Carlo (EKFConfig.linearisation)


@dataclass
class ConsistencyReport:
    d2_median: float
    d2_p95: float
    landmark_fraction: float
    traj_rmse_m: float
    travelled_m: float
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def __str__(self) -> str:
        head = (f"pose d2 median {self.d2_median:.3g}, p95 {self.d2_p95:.3g}; landmarks d2<=9 "
                f"{100 * self.landmark_fraction:.1f}%; traj RMSE {self.traj_rmse_m:.3g} m over {self.travelled_m:.0f} m")
        return head if self.passed else head + "\n  " + "\n  ".join(self.failures)


def compare(ekf: Estimate, smoother: Estimate) -> ConsistencyReport:
    """EKF (with covariances) against the smoother's online estimate."""
    diff = metrics.ekf_vs_smoother(ekf, smoother)
    d2, lm_d2, common = diff.pose_d2, diff.landmark_d2, diff.landmark_ids
    report = ConsistencyReport(
        d2_median=float(np.median(d2)), d2_p95=float(np.percentile(d2, 95)),
        landmark_fraction=float(np.mean(lm_d2 <= 9.0)) if common.size else 0.0,
        traj_rmse_m=float(np.sqrt(np.mean(diff.position**2))),
        travelled_m=float(metrics.travelled(smoother.world_T_imu)[-1]),
    )
    worst = int(np.argmax(d2))
    if report.d2_median > D2_MEDIAN_MAX:
        report.failures.append(f"pose d2 median {report.d2_median:.3g} > {D2_MEDIAN_MAX}: the EKF's poses drifted from "
                               f"the smoother relative to its own covariance (worst frame {worst}, d2 {d2[worst]:.3g})")
    if report.d2_p95 > D2_P95_MAX:
        report.failures.append(f"pose d2 95th percentile {report.d2_p95:.3g} > {D2_P95_MAX}: the EKF is overconfident "
                               f"or off on some frames (worst frame {worst}, d2 {d2[worst]:.3g})")
    if not common.size:
        report.failures.append("no landmark in common between the EKF and the smoother")
    elif report.landmark_fraction < LANDMARK_FRACTION_MIN:
        bad = common[np.argsort(lm_d2)[-3:]]
        report.failures.append(f"only {100 * report.landmark_fraction:.1f}% of {common.size} common landmarks have "
                               f"d2 <= 9 (< {100 * LANDMARK_FRACTION_MIN:.0f}%): the EKF's map drifted (worst ids {bad.tolist()})")
    if report.traj_rmse_m > TRAJ_RMSE_FRACTION_MAX * max(report.travelled_m, 1.0):
        report.failures.append(f"trajectory difference RMSE {report.traj_rmse_m:.3g} m exceeds "
                               f"{100 * TRAJ_RMSE_FRACTION_MAX:.0f}% of the {report.travelled_m:.0f} m travelled")
    return report


def matched_drive(noise, seed: int, frames: int | None = None, landmark_range: float | None = None, outliers: float = 0.0):
    """A synthetic drive whose simulated noise is exactly the noise model (no bias): NEES should be chi2(6).
    ``landmark_range``: the generator's ``max_depth`` (landmarks are seen up to that depth; default 60 m)."""
    from core.datasets import synthetic

    overrides = dict(pixel_sigma=noise.pixel_sigma, velocity_noise_density=tuple(np.sqrt(noise.process_noise)),
                     velocity_bias=(0.0,) * 6, outlier_fraction=outliers)
    if frames is not None:
        overrides["frames"] = frames
    if landmark_range is not None:
        overrides["max_depth"] = landmark_range
    return synthetic.generate(synthetic.preset("default", seed=seed, **overrides), name=f"mc-{seed}")


def nees_run(args) -> dict[str, np.ndarray]:
    """One Monte Carlo run: pose NEES over time for each EKF linearisation (a process-pool task)."""
    from bench import runner

    seed, cfg, frames, variants, landmark_range = args
    dataset = matched_drive(cfg.noise, seed, frames, landmark_range)
    out = {}
    for name in variants:
        run_cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode="slam", linearisation=name))
        est = runner.run(dataset, "ekf", run_cfg, progress=False).estimate
        out[name] = metrics.pose_d2(est.world_T_imu, est.pose_cov, dataset.gt_world_T_imu)
    out["t"] = dataset.timestamps - dataset.timestamps[0]
    return out


def monte_carlo(cfg, runs: int, jobs: int = 1, frames: int | None = None, variants=VARIANTS,
                landmark_range: float | None = None) -> dict:
    """ANEES over time of each EKF linearisation over ``runs`` seeds, with the 95% chi-square bounds."""
    import concurrent.futures as futures
    import multiprocessing

    tasks = [(seed, cfg, frames, tuple(variants), landmark_range) for seed in range(runs)]
    if jobs > 1:
        with futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(nees_run, tasks))
    else:
        results = [nees_run(t) for t in tasks]
    lo, hi = chi2.mean_bounds(6, runs)
    out = {"runs": runs, "bounds": (lo, hi), "t": results[0]["t"], "anees": {}, "summary": {},
           "landmark_range_m": float(_default_range() if landmark_range is None else landmark_range),
           "init_max_depth_m": cfg.noise.init_max_depth}
    for name in variants:
        anees = np.mean([r[name] for r in results], axis=0)
        out["anees"][name] = anees
        out["summary"][name] = {"anees_mean": float(anees.mean()), "anees_final": float(anees[-1]),
                                "fraction_in_bounds": float(np.mean((anees >= lo) & (anees <= hi)))}
    return out


def _default_range() -> float:
    from core.datasets import synthetic

    return synthetic.PRESETS["default"].max_depth


def setup_text(mc: dict) -> str:
    """One sentence: what the Monte Carlo ran."""
    init = "" if mc["init_max_depth_m"] is None else f", landmarks initialised within {mc['init_max_depth_m']:g} m"
    return (f"{mc['runs']} seeds of the synthetic drive with noise matched to the noise model (no bias), landmarks "
            f"seen up to {mc['landmark_range_m']:g} m{init}. Pose NEES (6 dof) averaged over runs; two-sided 95% "
            f"bounds [{mc['bounds'][0]:.2f}, {mc['bounds'][1]:.2f}].")


def write_report(out, mc: dict, cfg) -> None:
    """``consistency.json``, ``anees.png``, ``report.md``/``report.html`` (figure embedded) and the resolved
    ``config.toml`` into ``out``."""
    import base64
    import html

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench import config, files, plots

    lo, hi = mc["bounds"]
    fig, ax = plt.subplots(figsize=(7.5, 4))
    plots.anees(ax, mc["t"], mc["anees"], lo, hi, mc["runs"], mc["landmark_range_m"])
    fig.tight_layout()
    fig.savefig(out / "anees.png", dpi=110)
    plt.close(fig)
    files.write_json(out / "consistency.json", {"runs": mc["runs"], "bounds": [lo, hi], "summary": mc["summary"],
                                                "landmark_range_m": mc["landmark_range_m"],
                                                "init_max_depth_m": mc["init_max_depth_m"], "t": mc["t"], "anees": mc["anees"]})
    (out / "config.toml").write_text(config.to_toml(cfg))
    header = "| EKF linearisation | mean ANEES | final ANEES | time in bounds |\n|---|---|---|---|\n"
    rows = "".join(f"| {name} | {s['anees_mean']:.2f} | {s['anees_final']:.2f} | {100 * s['fraction_in_bounds']:.0f}% |\n"
                   for name, s in mc["summary"].items())
    text = f"# vislam consistency: Monte Carlo NEES\n\n{setup_text(mc)}\n\n{header}{rows}\n![ANEES over time](anees.png)\n"
    (out / "report.md").write_text(text)
    img = base64.b64encode((out / "anees.png").read_bytes()).decode()
    html_rows = "".join(f"<tr><td>{n}</td><td>{s['anees_mean']:.2f}</td><td>{s['anees_final']:.2f}</td>"
                        f"<td>{100 * s['fraction_in_bounds']:.0f}%</td></tr>" for n, s in mc["summary"].items())
    (out / "report.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>vislam consistency</title></head><body "
        "style='font-family:sans-serif;max-width:900px;margin:2em auto'><h1>Monte Carlo NEES</h1>"
        f"<p>{html.escape(setup_text(mc))}</p>"
        "<table border=1 cellpadding=4><tr><th>EKF linearisation</th><th>mean ANEES</th><th>final ANEES</th><th>time in bounds</th></tr>"
        f"{html_rows}</table><img style='max-width:100%' src='data:image/png;base64,{img}'></body></html>")
