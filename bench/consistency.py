"""Consistency of the EKF with the smoother, and Monte Carlo NEES against ground truth.

`compare` checks one run of the EKF (or of a user's `vislam.Estimator`: "the EKF" below is whichever
estimate is checked) against the smoother's online estimate on the same data; each limit below is
derived and is the default of `Limits`, and a check that cannot run (no covariances, no marginals)
is a failure.

The d2 limits. Two estimates from the same data are not independent: with an efficient smoother
and a consistent EKF, ``e = x_ekf - x_sm`` has covariance ``P_ekf - P_sm`` (Hausman 1978), so
``P_ekf^-1/2 e`` has a covariance ``I - P_ekf^-1/2 P_sm P_ekf^-1/2 <= I`` and ``d2 = e^T P_ekf^-1 e``
is stochastically below chi2(6) (chi2(3) for a landmark). Its quantiles bound those of d2 from
above: the median of the per-pose d2 at most chi2(6)'s median, its 95th percentile at most chi2(6)'s.
A landmark has ``d2 <= 9`` with probability at least ``F_chi2(3)(9) = 0.971``, so of n common
landmarks at least the 1% binomial quantile of n draws at 0.971 do (`landmark_fraction_min`).

The trajectory check. The position part of ``e`` has ``E|e_p|^2 <= tr P_pp`` (the EKF's position
covariance), so ``|e_p|^2`` is a weighted sum of chi2(1) terms whose weights add up to at most
``tr P_pp``. For a threshold beyond 1.54 times the total weight, such a sum exceeds it at most as
often as one chi2(1) term carrying all the weight does (Szekely and Bakirov 2003), and the mean over
frames is no wider than one frame: the RMS position difference over the run stays below
``sqrt(chi2_1^-1(0.99)) = 2.58`` times the EKF's RMS position sigma ``sqrt(mean_k tr P_pp,k)``.

The covariance check. On the same data the filtering posterior of pose k is one distribution; the
EKF approximates it, the smoother (relinearising) computes it, so a consistent EKF has
``P_ekf ~ P_sm`` and an overconfident one ``P_ekf < P_sm`` along some direction. The generalised
eigenvalues ``lambda`` of ``(P_ekf, P_sm)`` say by how much in each direction (``lambda = 1``: the
same; ``0.5``: half the variance). The check asks the smallest of them, at every sampled frame, to
be at least ``1/sqrt(2)``: the geometric midpoint between a consistent filter (1) and one 2x
overconfident (0.5), so that a filter 2x overconfident at any sampled frame fails it. The same holds
for the landmarks seen in the last frame, whose filtered and smoothed posteriors are one and the same
(the 3x3 blocks against the smoother's final marginals, `landmark_covariance_ratios`); there the
median over those landmarks is checked, since the EKF linearises a far landmark's triangulation once
where the smoother relinearises it, so that one landmark at 60 m may differ by more than a 2x
overconfident map does on the whole (measured: 0.698 for one of 20, the invariant EKF on seed 2 of
the small drive).

`monte_carlo` runs seeds of the synthetic generator and returns the ANEES over time of each EKF
linearisation (`VARIANTS`), or of a user's estimator, with the two-sided 95% chi-square bounds of one
instant, and tests the mean over time of the ANEES (`time_mean_bounds`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from vislam.bench import metrics
from vislam.core import chi2
from vislam.core.estimation import Estimate

D2_MEDIAN_MAX = round(chi2.quantile(0.5, 6), 2)  # 5.35: d2 is stochastically below chi2(6) (module docstring)
D2_P95_MAX = round(chi2.quantile(0.95, 6), 2)  # 12.59
LANDMARK_D2 = 9.0  # a landmark's d2 <= 9 with probability >= chi2(3)'s 0.971 (module docstring)
LANDMARK_ALPHA = 0.01  # the binomial quantile of the common landmarks' fraction (`landmark_fraction_min`)
TRAJ_SIGMA_MAX = float(np.sqrt(chi2.quantile(0.99, 1)))  # 2.58: RMS position difference / the EKF's RMS position sigma
COVARIANCE_RATIO_MIN = 2.0**-0.5  # smallest generalised eigenvalue of (P_ekf, P_sm): every frame, the median landmark
FINAL_LANDMARKS = 20  # landmarks of the last frame whose smoother marginals the check computes
VARIANTS = ("standard", "fej", "invariant")  # the EKF linearisations of the Monte Carlo (EKFConfig.linearisation)


@dataclass(frozen=True)
class Limits:
    """The limits of `compare`; the defaults are those derived in the module docstring."""

    d2_median_max: float = D2_MEDIAN_MAX
    d2_p95_max: float = D2_P95_MAX
    landmark_alpha: float = LANDMARK_ALPHA  # the binomial quantile of `landmark_fraction_min`
    traj_sigma_max: float = TRAJ_SIGMA_MAX
    covariance_ratio_min: float = COVARIANCE_RATIO_MIN


@dataclass
class ConsistencyReport:
    d2_median: float  # NaN (as the d2 figures) without pose covariances
    d2_p95: float
    landmark_fraction: float  # NaN without landmark covariances
    traj_rmse_m: float
    position_sigma_m: float  # the EKF's RMS position sigma, sqrt(mean_k tr P_pp,k)
    travelled_m: float
    landmarks_compared: int = 0
    covariance_ratio: float | None = None  # the smallest eigenvalue of (P_ekf, P_sm) over the sampled frames
    landmark_covariance_ratio: float | None = None  # the median over the last frame's landmarks of the same
    limits: Limits = Limits()
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def __str__(self) -> str:
        head = (f"pose d2 median {self.d2_median:.3g}, p95 {self.d2_p95:.3g}; landmarks d2<=9 "
                f"{100 * self.landmark_fraction:.1f}%; traj RMSE {self.traj_rmse_m:.3g} m ({self.traj_rmse_m / self.position_sigma_m:.3g} "
                f"sigma) over {self.travelled_m:.0f} m; "
                f"covariance ratio poses {_g(self.covariance_ratio)}, landmarks {_g(self.landmark_covariance_ratio)}")
        return head if self.passed else head + "\n  " + "\n  ".join(self.failures)


def landmark_fraction_min(n: int, alpha: float = LANDMARK_ALPHA) -> float:
    """The least fraction of ``n`` common landmarks with ``d2 <= 9`` that a consistent EKF shows: the
    ``alpha`` quantile of Binomial(n, F_chi2(3)(9)) over n (module docstring)."""
    return float(stats.binom.ppf(alpha, n, chi2.cdf(LANDMARK_D2, 3)) / n) if n else 1.0


def position_sigma(ekf: Estimate) -> float:
    """The EKF's RMS position sigma over the run, ``sqrt(mean_k tr P_pp,k)`` (m); NaN without pose covariances."""
    if ekf.pose_cov is None:
        return float("nan")
    return float(np.sqrt(np.mean(np.trace(ekf.pose_cov[:, :3, :3], axis1=1, axis2=2))))


def _g(value) -> str:
    return "—" if value is None else f"{value:.3g}"


def generalised_eigenvalues(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues (..., n) of ``(P, Q)``: those of ``L^-1 P L^-T`` with ``Q = L L^T``."""
    L_inv = np.linalg.inv(np.linalg.cholesky(Q))
    return np.linalg.eigvalsh(L_inv @ P @ np.swapaxes(L_inv, -1, -2))


def final_landmarks(dataset, limit: int = FINAL_LANDMARKS) -> np.ndarray:
    """Up to ``limit`` ids (evenly spread) of the landmarks observed in the last frame."""
    ids = np.unique(dataset.observations.frame(dataset.num_frames - 1)[0])
    return ids[np.linspace(0, ids.size - 1, min(limit, ids.size)).astype(int)] if ids.size else ids


def landmark_covariance_ratios(ekf: Estimate, smoother: Estimate) -> tuple[np.ndarray, np.ndarray]:
    """Ids (n,) where both have a 3x3 covariance and the generalised eigenvalues (n, 3) of (P_ekf, P_sm)."""
    common, ie, js = metrics.common_landmarks(ekf.landmark_ids, smoother.landmark_ids)
    if smoother.landmark_cov is None or ekf.landmark_cov is None or not common.size:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    ok = np.all(np.isfinite(smoother.landmark_cov[js]), axis=(1, 2)) & np.all(np.isfinite(ekf.landmark_cov[ie]), axis=(1, 2))
    return common[ok], generalised_eigenvalues(ekf.landmark_cov[ie[ok]], smoother.landmark_cov[js[ok]])


def covariance_ratios(ekf: Estimate, smoother: Estimate) -> tuple[np.ndarray, np.ndarray]:
    """Frames (n,) where the smoother has its online pose covariance (not frame 0, the shared prior)
    and the generalised eigenvalues (n, 6) of ``(P_ekf, P_sm)`` there, ascending: the eigenvalues of
    ``L^-1 P_ekf L^-T`` with ``P_sm = L L^T``."""
    if smoother.pose_cov is None or ekf.pose_cov is None:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 6))
    frames = np.flatnonzero(np.all(np.isfinite(smoother.pose_cov), axis=(1, 2)))
    frames = frames[frames > 0]
    return frames, generalised_eigenvalues(ekf.pose_cov[frames], smoother.pose_cov[frames])


def compare(ekf: Estimate, smoother: Estimate, limits: Limits = Limits(), name: str = "the EKF") -> ConsistencyReport:
    """The EKF (or any estimate) against the smoother's online estimate: every check of the module
    docstring, at ``limits``. A check the estimate cannot feed (no pose or landmark covariances) fails
    and says that it did not run. ``name`` names the estimate in the failures ("the EKF", a class name)."""
    diff = metrics.ekf_vs_smoother(ekf, smoother)
    d2, lm_d2, common = diff.pose_d2, diff.landmark_d2, diff.landmark_ids
    report = ConsistencyReport(
        d2_median=float(np.median(d2)), d2_p95=float(np.percentile(d2, 95)),
        landmark_fraction=(float("nan") if ekf.landmark_cov is None else float(np.mean(lm_d2 <= LANDMARK_D2))
                           if common.size else 0.0),
        traj_rmse_m=float(np.sqrt(np.mean(diff.position**2))), position_sigma_m=position_sigma(ekf),
        travelled_m=float(metrics.travelled(smoother.world_T_imu)[-1]), landmarks_compared=int(common.size),
        limits=limits,
    )
    frames, ratios = covariance_ratios(ekf, smoother)
    if frames.size:
        report.covariance_ratio = float(ratios[:, 0].min())
    lm_ids, lm_ratios = landmark_covariance_ratios(ekf, smoother)
    if lm_ids.size:
        report.landmark_covariance_ratio = float(np.median(lm_ratios[:, 0]))
    fail = report.failures.append
    no_pose_cov = "the estimate has no pose covariances (Estimate.pose_cov)"
    no_landmark_cov = "the estimate has no landmark covariances (Estimate.landmark_cov)"
    lm_min = landmark_fraction_min(common.size, limits.landmark_alpha)
    ratio_min = limits.covariance_ratio_min
    if ekf.pose_cov is None:
        fail(f"the pose d2 checks did not run: {no_pose_cov}")
    else:
        worst = int(np.argmax(d2))
        if not report.d2_median <= limits.d2_median_max:
            fail(f"pose d2 median {report.d2_median:.3g} > {limits.d2_median_max}: {name}'s poses drifted from "
                 f"the smoother relative to its own covariance (worst frame {worst}, d2 {d2[worst]:.3g})")
        if not report.d2_p95 <= limits.d2_p95_max:
            fail(f"pose d2 95th percentile {report.d2_p95:.3g} > {limits.d2_p95_max}: {name} is overconfident "
                 f"or off on some frames (worst frame {worst}, d2 {d2[worst]:.3g})")
    if not common.size:
        fail(f"no landmark in common between {name} and the smoother: the map check did not run")
    elif ekf.landmark_cov is None:
        fail(f"the map check did not run: {no_landmark_cov}")
    elif report.landmark_fraction < lm_min:
        bad = common[np.argsort(lm_d2)[-3:]]
        fail(f"only {100 * report.landmark_fraction:.1f}% of {common.size} common landmarks have d2 <= 9 "
             f"(< {100 * lm_min:.1f}%): {name}'s map drifted (worst ids {bad.tolist()})")
    if not frames.size:
        fail("the pose covariance check did not run: " + (no_pose_cov if ekf.pose_cov is None else
             "the smoother has no online pose covariances (ISAM2Config.online_covariance_every)"))
    elif report.covariance_ratio < ratio_min:
        worst_k = int(frames[np.argmin(ratios[:, 0])])
        low = int(np.count_nonzero(ratios[:, 0] < ratio_min))
        fail(f"{name}'s pose covariance is below the smoother's by more than {1 / ratio_min:.3g} in some "
             f"direction at {low} of {frames.size} sampled frames (smallest generalised eigenvalue "
             f"{report.covariance_ratio:.3g} < {ratio_min:.3g} at frame {worst_k}): overconfident")
    if not lm_ids.size:
        fail("the landmark covariance check did not run: " + (no_landmark_cov if ekf.landmark_cov is None else
             "no landmark of the last frame has a covariance in both (smoother marginals missing)"))
    elif report.landmark_covariance_ratio < ratio_min:
        worst_id = int(lm_ids[np.argmin(lm_ratios[:, 0])])
        low = int(np.count_nonzero(lm_ratios[:, 0] < ratio_min))
        fail(f"{name}'s landmark covariances are below the smoother's by more than {1 / ratio_min:.3g} "
             f"in some direction (median smallest generalised eigenvalue {report.landmark_covariance_ratio:.3g} < "
             f"{ratio_min:.3g} over {lm_ids.size} landmarks of the last frame, {low} below; worst id {worst_id})")
    if ekf.pose_cov is None:
        fail(f"the trajectory check did not run: {no_pose_cov} to scale the difference by")
    elif not report.traj_rmse_m <= limits.traj_sigma_max * report.position_sigma_m:
        fail(f"trajectory difference RMSE {report.traj_rmse_m:.3g} m is {report.traj_rmse_m / report.position_sigma_m:.3g} "
             f"times {name}'s RMS position sigma {report.position_sigma_m:.3g} m (> {limits.traj_sigma_max:.2f})")
    return report


def matched_drive(noise, seed: int, frames: int | None = None, landmark_range: float | None = None, outliers: float = 0.0):
    """A synthetic drive whose simulated noise is exactly the noise model (no bias): NEES should be chi2(6).
    ``landmark_range``: the generator's ``max_depth`` (landmarks are seen up to that depth; default 60 m)."""
    from vislam.core.datasets import synthetic

    overrides = dict(pixel_sigma=noise.pixel_sigma, velocity_noise_density=tuple(np.sqrt(noise.process_noise)),
                     velocity_bias=(0.0,) * 6, outlier_fraction=outliers)
    if frames is not None:
        overrides["frames"] = frames
    if landmark_range is not None:
        overrides["max_depth"] = landmark_range
    return synthetic.generate(synthetic.preset("default", seed=seed, **overrides), name=f"mc-{seed}")


def nees_run(args) -> np.ndarray:
    """One Monte Carlo task: the pose NEES over time of one EKF linearisation (``estimator`` None) or of
    the user's estimator of the spec ``estimator`` on one seed's drive, the drive simulated with
    ``drive_noise`` and the estimator run with ``cfg.noise``."""
    from vislam.bench import plugin, runner

    seed, variant, cfg, frames, landmark_range, drive_noise, estimator = args
    dataset = matched_drive(drive_noise, seed, frames, landmark_range)
    if estimator is None:
        run_cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode="slam", linearisation=variant))
        est = runner.run(dataset, "ekf", run_cfg, progress=False).estimate
    else:
        est = _finished(runner.run(dataset, "plugin", cfg, progress=False, estimator=estimator))
        if est.pose_cov is None:
            raise plugin.EstimatorError(f"estimator {variant}: result() has no pose_cov, which the Monte Carlo NEES needs")
    return metrics.pose_d2(est.world_T_imu, est.pose_cov, dataset.gt_world_T_imu)


def _finished(result) -> Estimate:
    """The estimate of a run that did not fail; `plugin.EstimatorFailed` for one that did."""
    from vislam.bench import plugin

    if result.failed:
        raise plugin.EstimatorFailed(result.label, **result.failed)
    return result.estimate


def time_mean_bounds(run_means: np.ndarray, dof: int = 6, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean over time of the ANEES, ``mean_i X_i`` with ``X_i`` run i's NEES
    averaged over its frames. The runs are independent and, for a consistent filter, each ``X_i`` has
    mean ``dof``; the frames of one run are not (its NEES wanders slowly), so the spread of ``X_i`` is
    taken from the runs: ``dof +- t_(N-1)((1 + level) / 2) s / sqrt(N)``, ``s`` their sample standard
    deviation (Student's t test of the mean)."""
    n = len(run_means)
    half = stats.t.ppf(0.5 + level / 2.0, n - 1) * np.std(run_means, ddof=1) / np.sqrt(n)
    return dof - half, dof + half


def monte_carlo(cfg, runs: int, jobs: int = 1, frames: int | None = None, variants=VARIANTS,
                landmark_range: float | None = None, scheduler: str | None = None, drive_noise=None,
                estimator: str | None = None) -> dict:
    """ANEES over time of each EKF linearisation of ``variants`` (or, given the ``MODULE:CLASS`` spec
    ``estimator``, of that `vislam.Estimator` alone, under its class name) over seeds ``0..runs-1``, with
    the 95% bounds of one instant (`chi2.mean_bounds`) and the test of its mean over time
    (`time_mean_bounds`). The drives are simulated with ``drive_noise`` (default: ``cfg.noise``, the
    matched case), the estimator runs with ``cfg.noise``. Each (seed, linearisation) is a task, run here,
    on ``jobs`` local Dask workers or on the cluster at ``scheduler`` (`vislam.bench.parallel`)."""
    from vislam.bench import parallel, plugin

    if estimator is not None:
        variants = (plugin.label(plugin.load(estimator)),)
    drive_noise = cfg.noise if drive_noise is None else drive_noise
    tasks = [(seed, variant, cfg, frames, landmark_range, drive_noise, estimator) for seed in range(runs) for variant in variants]
    d2 = {}
    with parallel.Pool(jobs, scheduler) as pool:
        for i, result in pool.as_completed(nees_run, tasks):
            if isinstance(result, BaseException):
                raise result
            d2[tasks[i][:2]] = result
    t = matched_drive(drive_noise, 0, frames, landmark_range).timestamps
    lo, hi = chi2.mean_bounds(6, runs)
    out = {"runs": runs, "bounds": (lo, hi), "t": t - t[0], "anees": {}, "summary": {},
           "landmark_range_m": float(_default_range() if landmark_range is None else landmark_range),
           "matched": drive_noise == cfg.noise, "init_max_depth_m": cfg.noise.init_max_depth, "init_sightings": cfg.noise.init_sightings,
           "estimator": variants[0] if estimator is not None else None}
    for name in variants:
        per_run = np.array([d2[seed, name] for seed in range(runs)])
        anees = per_run.mean(axis=0)
        mean_lo, mean_hi = time_mean_bounds(per_run.mean(axis=1))
        out["anees"][name] = anees
        out["summary"][name] = {"anees_mean": float(anees.mean()), "anees_final": float(anees[-1]),
                                "mean_bounds": [float(mean_lo), float(mean_hi)],
                                "passed": bool(mean_lo <= anees.mean() <= mean_hi),
                                "fraction_in_bounds": float(np.mean((anees >= lo) & (anees <= hi)))}
    return out


def _default_range() -> float:
    from vislam.core.datasets import synthetic

    return synthetic.PRESETS["default"].max_depth


def setup_text(mc: dict) -> str:
    """One sentence: what the Monte Carlo ran."""
    init = "" if mc["init_max_depth_m"] is None else f", landmarks initialised within {mc['init_max_depth_m']:g} m"
    if mc.get("init_sightings", 1) > 1:
        init += (f", each landmark initialised at its sighting {mc['init_sightings']}, at the Gauss-Newton point of its first "
                 f"{mc['init_sightings']}")
    noise = "matched to the noise model" if mc.get("matched", True) else "other than the EKF's noise model"
    return (f"Seeds 0-{mc['runs'] - 1} of the synthetic drive with noise {noise} (no bias), landmarks "
            f"seen up to {mc['landmark_range_m']:g} m{init}. Pose NEES (6 dof) averaged over runs, with the two-sided "
            f"95% bounds of one instant [{mc['bounds'][0]:.2f}, {mc['bounds'][1]:.2f}]; its mean over time is tested "
            f"against 6 with Student's t over the runs' own time means (95%, two-sided).")


def verdict(summary: dict) -> str:
    return "consistent" if summary["passed"] else ("overconfident" if summary["anees_mean"] > 6 else "underconfident")


def write_report(out, mc: dict, cfg) -> None:
    """``consistency.json``, ``anees.png``, ``report.md``/``report.html`` (figure embedded) and the resolved
    ``config.toml`` into ``out``."""
    import base64
    import html

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vislam.bench import config, files, plots

    lo, hi = mc["bounds"]
    fig, ax = plt.subplots(figsize=(7.5, 4))
    plots.anees(ax, mc["t"], mc["anees"], lo, hi, mc["runs"], mc["landmark_range_m"])
    fig.tight_layout()
    fig.savefig(out / "anees.png", dpi=110)
    plt.close(fig)
    files.write_json(out / "consistency.json", {"runs": mc["runs"], "bounds": [lo, hi], "summary": mc["summary"],
                                                "landmark_range_m": mc["landmark_range_m"],
                                                "init_max_depth_m": mc["init_max_depth_m"], "init_sightings": mc["init_sightings"],
                                                "estimator": mc["estimator"], "t": mc["t"], "anees": mc["anees"]})
    (out / "config.toml").write_text(config.to_toml(cfg))
    column = "estimator" if mc["estimator"] else "EKF linearisation"
    header = (f"| {column} | mean ANEES | its 95% bounds | verdict | final ANEES | time in bounds |\n"
              "|---|---|---|---|---|---|\n")
    rows = "".join(f"| {name} | {s['anees_mean']:.2f} | [{s['mean_bounds'][0]:.2f}, {s['mean_bounds'][1]:.2f}] | "
                   f"{verdict(s)} | {s['anees_final']:.2f} | {100 * s['fraction_in_bounds']:.0f}% |\n"
                   for name, s in mc["summary"].items())
    text = f"# vislam consistency: Monte Carlo NEES\n\n{setup_text(mc)}\n\n{header}{rows}\n![ANEES over time](anees.png)\n"
    (out / "report.md").write_text(text)
    img = base64.b64encode((out / "anees.png").read_bytes()).decode()
    html_rows = "".join(f"<tr><td>{n}</td><td>{s['anees_mean']:.2f}</td><td>[{s['mean_bounds'][0]:.2f}, "
                        f"{s['mean_bounds'][1]:.2f}]</td><td>{verdict(s)}</td><td>{s['anees_final']:.2f}</td>"
                        f"<td>{100 * s['fraction_in_bounds']:.0f}%</td></tr>" for n, s in mc["summary"].items())
    (out / "report.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>vislam consistency</title></head><body "
        "style='font-family:sans-serif;max-width:900px;margin:2em auto'><h1>Monte Carlo NEES</h1>"
        f"<p>{html.escape(setup_text(mc))}</p>"
        f"<table border=1 cellpadding=4><tr><th>{column}</th><th>mean ANEES</th><th>its 95% bounds</th>"
        "<th>verdict</th><th>final ANEES</th><th>time in bounds</th></tr>"
        f"{html_rows}</table><img style='max-width:100%' src='data:image/png;base64,{img}'></body></html>")


# The keys `matched` sets whatever the configuration says (so a sweep does not vary them for the check).
MATCHED_KEYS = ("ekf.mode", "ekf.posterior_gate", "ekf.end_failed_tracks", "ekf.max_landmarks", "isam2.robust_k", "isam2.robust_kernel", "isam2.reprojection_probability", "isam2.reprojection_floor_px", "isam2.right_sigma_ratio",
                "isam2.max_track_sightings", "isam2.relinearize_skip", "isam2.relinearize_threshold", "isam2.online_covariance_every", "isam2.fixed_lag")


def matched(cfg, num_frames: int):
    """The configuration of the EKF-vs-smoother check. Both backends share the noise models, priors,
    disparity/depth gates and one outlier test: an observation of a known landmark whose 4-dof
    residual fails the chi2(4) quantile of ``cfg.ekf.chi2_probability`` is rejected (the EKF's
    innovation test; iSAM2's test of the reprojection at the predicted pose, without its pixel floor;
    None: neither tests; the EKF's posterior test is off, as the smoother has none, and a failed test
    ends no track, as the smoother's does not; the EKF keeps each
    landmark to its last sighting, as full smoothing does). The tests differ in their covariance: the EKF's holds the joint pose and
    landmark covariance, iSAM2's the landmark's triangulation covariance and one step of process
    noise, so the EKF rejects more (its counts are in the report). Without any test the EKF diverges on
    drives with landmarks to 60 m (one-frame triangulations far from Gaussian) where the smoother does
    not, so the check would compare a diverged filter. Neither has a robust kernel nor down-weights the right image of tracked sightings nor cuts
    tracks (all weigh what the EKF cannot), and the smoother keeps every frame (full smoothing), relinearises every update and
    samples ~20 online pose covariances, so that its online estimate is the reference the EKF should match."""
    p = cfg.ekf.chi2_probability
    return dataclasses.replace(
        cfg,
        ekf=dataclasses.replace(cfg.ekf, mode="slam", posterior_gate=False, end_failed_tracks=False, max_landmarks=None),
        isam2=dataclasses.replace(cfg.isam2, robust_k=None, robust_kernel="huber", reprojection_probability=p,
                                  reprojection_floor_px=0.0,
                                  right_sigma_ratio=1.0, max_track_sightings=None, relinearize_skip=1, relinearize_threshold=0.01, fixed_lag=0,
                                  online_covariance_every=max(1, num_frames // 20)),
    )


def check(dataset, cfg, estimator=None, limits: Limits = Limits()) -> tuple[ConsistencyReport, Estimate, Estimate]:
    """The EKF of ``cfg.ekf.linearisation`` against iSAM2 on ``dataset``, in the `matched` configuration,
    at ``limits``. ``estimator`` in place of that EKF: a `vislam.Estimator` class or its ``MODULE:CLASS``
    spec (run with ``cfg.noise``; `plugin.EstimatorFailed` when it raises), or an `Estimate` it already made
    of ``dataset``'s frames."""
    from vislam.bench import runner

    run_cfg = matched(cfg, dataset.num_frames)
    if isinstance(estimator, Estimate):
        if len(estimator.world_T_imu) != dataset.num_frames:
            raise ValueError(f"the estimate has {len(estimator.world_T_imu)} poses for {dataset.num_frames} frames")
        est, name = estimator, "the estimate"
    elif estimator is None:
        est, name = runner.run(dataset, "ekf", run_cfg).estimate, "the EKF"
    else:
        run = runner.run(dataset, "plugin", run_cfg, estimator=estimator)
        est, name = _finished(run), run.label
    smoother = runner.run(dataset, "isam2", run_cfg, marginal_ids=final_landmarks(dataset)).estimate
    return compare(est, smoother, limits, name), est, smoother


def write_check(out, name: str, report: ConsistencyReport, ekf: Estimate, smoother: Estimate, cfg,
                label: str | None = None) -> None:
    """``consistency.json``, the two figures (pose d2 and covariance ratio over time, with their limits),
    ``report.md``/``report.html`` and the resolved ``config.toml`` into ``out``. ``label``: the class name
    of the user's estimator that was checked in place of the EKF of ``cfg.ekf.linearisation``."""
    import base64
    import html

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vislam.bench import config, files

    limits, linearisation = report.limits, cfg.ekf.linearisation
    who = label or "EKF"  # in the figures and tables
    diff = metrics.ekf_vs_smoother(ekf, smoother)
    frames, ratios = covariance_ratios(ekf, smoother)
    figs = []
    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    ax.semilogy(np.maximum(diff.pose_d2, 1e-6), lw=1, color="tab:blue", label=f"pose d² ({who} vs iSAM2 online)")
    ax.axhline(limits.d2_median_max, color="tab:green", ls="--", label=f"median limit {limits.d2_median_max}")
    ax.axhline(limits.d2_p95_max, color="tab:red", ls="--", label=f"95th percentile limit {limits.d2_p95_max}")
    ax.set_xlabel("frame"), ax.set_ylabel("d²"), ax.legend(fontsize=7)
    figs.append(("pose_d2.png", f"Per-pose d² of the {who} against iSAM2's online estimate, with the median and tail limits."))
    fig.tight_layout(), fig.savefig(out / figs[-1][0], dpi=110), plt.close(fig)
    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    if frames.size:
        ax.semilogy(frames, ratios[:, 0], "o-", ms=3, color="tab:blue", label="smallest eigenvalue of (P_ekf, P_sm)")
        ax.semilogy(frames, ratios[:, -1], "o-", ms=3, color="tab:gray", label="largest")
    ax.axhline(1.0, color="black", lw=0.8)
    ax.axhline(limits.covariance_ratio_min, color="tab:red", ls="--", label=f"limit {limits.covariance_ratio_min:.3g} (every frame)")
    ax.set_xlabel("frame"), ax.set_ylabel("variance ratio"), ax.legend(fontsize=7)
    figs.append(("covariance_ratio.png", f"Generalised eigenvalues of the {who}'s pose covariance against the smoother's "
                                         f"online marginal at the sampled frames: below 1, the {who} is more confident."))
    fig.tight_layout(), fig.savefig(out / figs[-1][0], dpi=110), plt.close(fig)
    lm_min = landmark_fraction_min(report.landmarks_compared, limits.landmark_alpha)
    summary = {"dataset": name, "linearisation": None if label else linearisation, "estimator": label,
               "passed": report.passed, "failures": report.failures,
               "d2_median": report.d2_median, "d2_p95": report.d2_p95, "landmark_fraction": report.landmark_fraction,
               "landmarks_compared": report.landmarks_compared, "traj_rmse_m": report.traj_rmse_m,
               "position_sigma_m": report.position_sigma_m, "travelled_m": report.travelled_m,
               "covariance_ratio": report.covariance_ratio, "landmark_covariance_ratio": report.landmark_covariance_ratio,
               "limits": {"d2_median_max": limits.d2_median_max, "d2_p95_max": limits.d2_p95_max,
                          "landmark_fraction_min": lm_min, "traj_rmse_sigma_max": limits.traj_sigma_max,
                          "covariance_ratio_min": limits.covariance_ratio_min}}
    files.write_json(out / "consistency.json", summary)
    (out / "config.toml").write_text(config.to_toml(matched(cfg, len(ekf.world_T_imu))))
    ratio_limit = ("≥ 1/√2 = " if limits.covariance_ratio_min == COVARIANCE_RATIO_MIN else "≥ ") + f"{limits.covariance_ratio_min:.3f}"
    rows = [("pose d² median", f"{report.d2_median:.3g}", f"≤ {limits.d2_median_max}"),
            ("pose d² 95th percentile", f"{report.d2_p95:.3g}", f"≤ {limits.d2_p95_max}"),
            (f"landmarks with d² ≤ 9 (of {report.landmarks_compared})", f"{100 * report.landmark_fraction:.1f}%",
             f"≥ {100 * lm_min:.1f}%"),
            ("trajectory difference RMSE", f"{report.traj_rmse_m:.3g} m",
             f"≤ {limits.traj_sigma_max:.2f} × the {who}'s RMS position sigma {report.position_sigma_m:.3g} m"),
            ("covariance ratio (smallest eigenvalue, every sampled frame)", _g(report.covariance_ratio), ratio_limit),
            ("landmark covariance ratio (smallest eigenvalue, median over the last frame's landmarks)",
             _g(report.landmark_covariance_ratio), ratio_limit)]
    verdict = "all checks pass" if report.passed else "FAILED: " + "; ".join(report.failures)
    title = f"vislam consistency: {label or f'the {linearisation} EKF'} against iSAM2 on {name}"
    md = [f"# {title}", "", __doc__.split("The covariance check.")[1].split("`monte_carlo`")[0].strip().replace("\n", " "), "", verdict, "",
          "| check | value | limit |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in rows] + [""]
    md += [f"![{c}]({f})\n\n*{c}*\n" for f, c in figs]
    (out / "report.md").write_text("\n".join(md))
    imgs = "".join(f"<figure><img style='max-width:100%' alt='{html.escape(c)}' src='data:image/png;base64,"
                   f"{base64.b64encode((out / f).read_bytes()).decode()}'><figcaption>{html.escape(c)}</figcaption></figure>"
                   for f, c in figs)
    table = "".join(f"<tr><td>{html.escape(a)}</td><td>{html.escape(b)}</td><td>{html.escape(c)}</td></tr>" for a, b, c in rows)
    (out / "report.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title></head><body "
        f"style='font-family:sans-serif;max-width:900px;margin:2em auto'><h1>{html.escape(title)}</h1>"
        f"<p>{html.escape(verdict)}</p><table border=1 cellpadding=4><tr><th>check</th><th>value</th><th>limit</th></tr>"
        f"{table}</table>{imgs}</body></html>")
