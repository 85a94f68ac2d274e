"""`vislam calibrate`: the `[noise]` section fitted from the data (`smoothers.calibration`), as TOML for ``--config``."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from tqdm import tqdm

from vislam.bench.config import toml_value
from vislam.core.errors import ConfigError
from vislam.bench.files import staged_file
from vislam.core.datasets import Dataset
from vislam.core.estimation import NoiseModel
from vislam.smoothers.calibration import COMPONENTS, Calibration, CalibrationConfig, calibrate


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
                 f"({result.windows_failed} failed), {result.observations} stereo observations, "
                 f"{100 * result.outlier_fraction:.1f}% of pixel residuals beyond 3 sigma")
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
    return "\n".join(lines) + "\n"


def write_toml(path: Path, result: Calibration, names: list[str]) -> None:
    with staged_file(Path(path)) as tmp:
        Path(tmp).write_text(toml_text(result, names))
