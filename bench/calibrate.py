"""`vislam calibrate`: the `[noise]` section fitted from the data (`smoothers.calibration`), as TOML for ``--config``."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from tqdm import tqdm

from vislam.bench.config import RunConfig, toml_value
from vislam.core.errors import ConfigError
from vislam.bench.files import staged_file
from vislam.core.datasets import Dataset
from vislam.core.estimation import NoiseModel
from vislam.smoothers.calibration import COMPONENTS, GAUSSIAN_TAIL, TAIL, Calibration, CalibrationConfig, calibrate


def settings(window: int | None = None, velocity_bias: bool = True) -> CalibrationConfig:
    changes = {"fit_velocity_bias": velocity_bias}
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
    lines = [
        f"process_noise = {toml_value(tuple(float(f'{v:.4g}') for v in n.process_noise))}  # [dp; dtheta], m^2/s and rad^2/s",
        f"pixel_sigma   = {n.pixel_sigma:.4g}  # px",
    ]
    if any(n.velocity_bias):
        lines.append(f"velocity_bias = {toml_value(tuple(float(f'{v:.4g}') for v in n.velocity_bias))}  # [v; w], m/s and rad/s")
    state = "converged" if result.converged else "did NOT converge"
    lines.append(f"{state} after {result.iterations} iteration(s); {result.windows} windows "
                 f"({result.windows_failed} failed), {result.observations} stereo observations")
    tail = (f"{100 * result.outlier_fraction:.2f}% of {result.tail_components} pixel residual components beyond "
            f"{TAIL:g} sigma (a Gaussian: {100 * GAUSSIAN_TAIL:.2f}%)")
    if result.heavy_tailed is None:
        lines.append(f"{tail}: too few to test the tail; the smoother's kernel is left as configured")
    else:
        verdict = "heavier than Gaussian" if result.heavy_tailed else "consistent with a Gaussian"
        lines.append(f"{tail}: {verdict}, robust_kernel = \"{result.robust_kernel}\"")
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
    if result.robust_kernel is not None:
        lines += ["", "[isam2]", f"robust_kernel = {toml_value(result.robust_kernel)}"]
    return "\n".join(lines) + "\n"


def apply(cfg: RunConfig, result: Calibration) -> RunConfig:
    """``cfg`` with the fitted noise and the kernel the tail test chose (when it could judge)."""
    isam2 = cfg.isam2 if result.robust_kernel is None else dataclasses.replace(cfg.isam2, robust_kernel=result.robust_kernel)
    return dataclasses.replace(cfg, noise=result.noise, isam2=isam2)


def write_toml(path: Path, result: Calibration, names: list[str]) -> None:
    with staged_file(Path(path)) as tmp:
        Path(tmp).write_text(toml_text(result, names))
