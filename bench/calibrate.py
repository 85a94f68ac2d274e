"""`vislam calibrate`: the `[noise]` section fitted from the data (`smoothers.calibration`), as TOML for ``--config``."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

from tqdm import tqdm

from vislam.bench.config import RunConfig, toml_value
from vislam.core.errors import ConfigError
from vislam.bench.files import staged_file
from vislam.core.datasets import Dataset
from vislam.core.estimation import NoiseModel
from vislam.smoothers.calibration import COMPONENTS, GAUSSIAN_TAIL, TAIL, Calibration, CalibrationConfig, calibrate


def settings(cfg: RunConfig, window: int | None = None, velocity_bias: bool = True) -> CalibrationConfig:
    """The fit's settings for a run of ``cfg``: the kernel choice looks inside its reprojection floor, at its
    robust threshold (the windows' Huber too)."""
    floor = cfg.isam2.reprojection_floor_px if cfg.isam2.reprojection_probability is not None else math.inf
    changes = {"fit_velocity_bias": velocity_bias, "gate_px": floor}  # right_sigma_ratio: chosen by the fit
    if cfg.isam2.robust_k is not None:
        changes["huber_k"] = cfg.isam2.robust_k
    if window is not None:
        changes["window"] = window
    try:
        return dataclasses.replace(CalibrationConfig(), **changes)
    except ValueError as exc:
        raise ConfigError(f"calibrate: {exc}") from None


def fit(loaded: list[Dataset], noise: NoiseModel, config: CalibrationConfig, progress: bool | None = None) -> Calibration:
    """The fit with a progress bar (window solves) on a terminal."""
    show = sys.stderr.isatty() if progress is None else progress
    with tqdm(desc="calibrate", unit="window", disable=not show, leave=False) as bar:
        def solved(per_iteration: int) -> None:
            if bar.total is None:
                bar.total = per_iteration * config.max_iterations
            bar.update(1)

        return calibrate(loaded, noise, config, progress=solved)


def describe(result: Calibration) -> str:
    """What was fitted, and whether the fit converged and every value was identifiable."""
    n = result.noise
    scales = f"; q_px apart from a depth scale in each of {result.depth_scales} windows" if result.depth_scales else ""
    lines = [
        f"process_noise = {toml_value(tuple(float(f'{v:.4g}') for v in n.process_noise))}  # [dp; dtheta], m^2/s and rad^2/s{scales}",
        f"pixel_sigma   = {n.pixel_sigma:.4g}  # px",
    ]
    if any(n.velocity_bias):
        lines.append(f"velocity_bias = {toml_value(tuple(float(f'{v:.4g}') for v in n.velocity_bias))}  # [v; w], m/s and rad/s "
                     "(the forward speed's is not fitted: a stereo scale error imitates it)")
    state = "converged" if result.converged else "did NOT converge"
    lines.append(f"{state} after {result.iterations} iteration(s); {result.windows} windows "
                 f"({result.windows_failed} failed), {result.observations} stereo observations")
    tail = (f"{100 * result.outlier_fraction:.2f}% of {result.tail_components} pixel residual components within the "
            f"gate beyond {TAIL:g} sigma (a Gaussian: {100 * GAUSSIAN_TAIL:.2f}%)")
    if result.robust_kernel is None:
        lines.append(f"{tail}: too few to choose the smoother's kernel, left as configured")
    else:
        v = ", ".join(f"{name} {value:.3g}" for name, value in result.kernel_variance.items())
        lines.append(f"{tail}; asymptotic variance {v}: robust_kernel = \"{result.robust_kernel}\"")
    if result.right_sigma is not None:
        choice = result.right_sigma
        if choice.mean_square:
            table = ", ".join(f"{r:g}: {1e4 * m:.3g}" for r, m in choice.mean_square.items())
            lines.append(f"vision-only step error against the velocities (mean square, cm^2) by right_sigma_ratio {table}, "
                         f"over {choice.steps} steps: right_sigma_ratio = {choice.ratio:g}")
        else:
            lines.append(f"only {choice.steps} steps with enough landmarks to compare vision with the velocities: right_sigma_ratio = 1")
    if result.drift is not None:
        d = result.drift
        if d.detected:
            lines.append(f"each image's tracks wander by {d.rate:.3g} +- {d.standard_error:.2g} px^2 per sighting (vL - vR "
                         f"over ages 1-{d.ages}, {d.rows} sightings): after {result.max_track_sightings} sightings the "
                         f"drift passes the pixel variance, max_track_sightings = {result.max_track_sightings}")
        else:
            lines.append(f"no drift of the tracks detected ({d.rate:.2g} +- {d.standard_error:.2g} px^2 per sighting "
                         f"from vL - vR, {d.rows} sightings): tracks are not cut")
    weak = [c for c in COMPONENTS if not result.identifiable.get(c, False)]
    if weak:
        lines.append(f"not identifiable from this data (kept at the starting value): {', '.join(weak)}")
    return "\n".join(lines)


def toml_text(result: Calibration, names: list[str]) -> str:
    n = result.noise
    lines = [f"# vislam calibrate {' '.join(names)}", "# " + describe(result).replace("\n", "\n# "), "[noise]",
             f"process_noise = {toml_value(tuple(float(v) for v in n.process_noise))}",
             f"pixel_sigma = {toml_value(float(n.pixel_sigma))}"]
    if any(n.velocity_bias):
        lines.append(f"velocity_bias = {toml_value(tuple(float(v) for v in n.velocity_bias))}")
    isam2 = isam2_settings(result)
    if isam2:
        lines += ["", "[isam2]"] + [f"{key} = {toml_value(value)}" for key, value in isam2.items()]
    return "\n".join(lines) + "\n"


def isam2_settings(result: Calibration) -> dict:
    """The [isam2] settings the fit chose: the kernel's (`KERNEL_SETTINGS`), the right image's sigma ratio
    and where tracks are cut."""
    out = dict(KERNEL_SETTINGS[result.robust_kernel]) if result.robust_kernel is not None else {}
    if result.right_sigma is not None:
        out["right_sigma_ratio"] = result.right_sigma_ratio
    if result.drift is not None:  # (None: no cut)
        out["max_track_sightings"] = result.max_track_sightings
    return out


# The [isam2] settings that come with the chosen kernel. GTSAM weighs a robust factor when it linearises
# it, and a redescending weight changes fast with the estimate: with linearisations up to 10 updates
# old, Geman-McClure's iSAM2 result branches (4-DoF ATE under 1e-6 changes of the pixel sigma: 0020
# 4.75-5.69 m, 0027 5.86-9.73 m), relinearised at every update it does less (5.74-5.80 m, 5.65-7.08 m),
# and relinearised also once a variable moves 0.02 (m or rad) instead of iSAM2's 0.1 (5.7 degrees) it
# does not (0020 5.438 m three times, 0027 4.64-4.84 m four times, in 49-64 s instead of 151 s: fewer
# landmarks jump far enough to need the second update of then). 0.02 is the one value tried, not a fit.
KERNEL_SETTINGS = {"huber": {"robust_kernel": "huber"},
                   "geman-mcclure": {"robust_kernel": "geman-mcclure", "relinearize_skip": 1, "relinearize_threshold": 0.02}}


def apply(cfg: RunConfig, result: Calibration) -> RunConfig:
    """``cfg`` with the fitted noise and the [isam2] settings the fit chose (`isam2_settings`)."""
    return dataclasses.replace(cfg, noise=result.noise, isam2=dataclasses.replace(cfg.isam2, **isam2_settings(result)))


def write_toml(path: Path, result: Calibration, names: list[str]) -> None:
    with staged_file(Path(path)) as tmp:
        Path(tmp).write_text(toml_text(result, names))
