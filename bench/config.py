"""The resolved configuration of a run: frozen dataclasses, then a TOML file, then CLI flags.

Sections: ``[noise]`` (`vislam.core.estimation.NoiseModel`, shared by every backend), ``[ekf]``
(`vislam.filters.ekf.EKFConfig`), ``[isam2]`` (`vislam.smoothers.config.ISAM2Config`) and ``[batch]``
(`vislam.smoothers.config.BatchConfig`). Every run writes the
resolved config beside its results.
"""

from __future__ import annotations

import dataclasses
import typing
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from vislam.core.errors import ConfigError
from vislam.core.estimation import NoiseModel
from vislam.filters.ekf import EKFConfig
from vislam.smoothers.config import BatchConfig, ISAM2Config


@dataclass(frozen=True)
class RunConfig:
    noise: NoiseModel = field(default_factory=NoiseModel)
    ekf: EKFConfig = field(default_factory=EKFConfig)
    isam2: ISAM2Config = field(default_factory=ISAM2Config)
    batch: BatchConfig = field(default_factory=BatchConfig)


STEP_S = 0.1  # the course data's 10 Hz: course values are per step, ours per second
PRESETS = {
    # Tuned on the synthetic drives: the generator's own noise densities.
    "default": RunConfig(),
    # The course files: `vislam calibrate 0020.npz 0022.npz 0027.npz 03.npz` pooled (converged in 5
    # iterations). Its velocity bias is left out: a bias belongs to one drive (fit it per file, or bench --calibrate).
    # Each file's own fit chose Geman-McClure (asymptotic variance, Huber / Geman-McClure: 0020 1.36 / 0.79,
    # 0022 1.50 / 0.77, 0027 1.49 / 0.75, 03 1.44 / 0.77), with its settings (bench.calibrate.KERNEL_SETTINGS).
    "real": RunConfig(noise=NoiseModel(process_noise=(0.057, 0.0245, 0.0205, 1.35e-4, 1.15e-4, 1.07e-4), pixel_sigma=0.64),
                      isam2=ISAM2Config(robust_kernel="geman-mcclure", relinearize_skip=1, relinearize_threshold=0.02)),
    # The course write-ups' values: landmark prior 5e-3 I, pose prior 1e-3 I, pixel variance 100,
    # process noise diag(0.1, 0.01, 0.01, 1e-5, 1e-5, 1e-4) per 0.1 s step.
    "course": RunConfig(
        noise=NoiseModel(process_noise=tuple(v / STEP_S for v in (0.1, 0.01, 0.01, 1e-5, 1e-5, 1e-4)),
                         pixel_sigma=10.0, prior_sigma=(1e-3**0.5,) * 6),
        ekf=dataclasses.replace(EKFConfig(), landmark_init="constant", landmark_init_var=5e-3),
    ),
}


def _optional(cls) -> dict[str, type | None]:
    """The fields of the dataclass ``cls`` that may be None -> the number type they hold otherwise
    (``int | None`` -> int), or None when that is not a number."""
    out = {}
    for name, hint in typing.get_type_hints(cls).items():
        kinds = [kind for kind in typing.get_args(hint) if kind is not type(None)]
        if len(kinds) < len(typing.get_args(hint)):
            out[name] = kinds[0] if len(kinds) == 1 and kinds[0] in (int, float) else None
    return out


def _coerce(name: str, value, current, optional: bool = False):
    """``value`` from TOML checked against the type of the field's current value. TOML has no null: an
    optional field set to ``false`` is None (off)."""
    if optional and value is False:
        return None
    kind = type(current)
    if isinstance(current, tuple):
        if (not isinstance(value, list) or len(value) != len(current)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise ConfigError(f"config '{name}' must be a list of {len(current)} numbers")
        return tuple(float(v) for v in value)
    if current is None:  # optional fields (e.g. init_max_depth) take what TOML gives
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config '{name}' must be true or false")
        return value
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config '{name}' must be a number")
        if kind is int and not float(value).is_integer():
            raise ConfigError(f"config '{name}' must be a whole number")
        return kind(value)
    if kind is str and not isinstance(value, str):
        raise ConfigError(f"config '{name}' must be a string")
    return value


RENAMED = {"ekf.fej": "renamed: linearisation = \"fej\"", "isam2.batch_method": "moved: [batch] method",
           "isam2.batch_max_iterations": "moved: [batch] max_iterations"}  # keys of earlier releases -> what to write now


def override(obj, values: dict, prefix: str = ""):
    """A copy of the dataclass ``obj`` with ``values`` (nested dicts for nested dataclasses) applied."""
    fields = {f.name for f in dataclasses.fields(obj)}
    optional = _optional(type(obj))
    changes = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if key not in fields:
            hint = RENAMED.get(name)
            raise ConfigError(f"unknown config key '{name}'" + (f" ({hint})" if hint else ""))
        current = getattr(obj, key)
        if current is None and optional.get(key) is not None:  # off now: check against the type it takes when on
            current = optional[key]()
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config '{name}' must be a table")
            changes[key] = override(current, value, name + ".")
        else:
            changes[key] = _coerce(name, value, current, key in optional)
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config {prefix.rstrip('.') or 'file'}: {exc}") from None


def load(path: Path | None = None, preset: str = "default") -> RunConfig:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (presets: {', '.join(PRESETS)})")
    config = PRESETS[preset]
    if path is not None:
        try:
            values = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        config = override(config, values)
    return config


def resolve(path: Path | None = None, preset: str = "default", linearisation: str | None = None) -> RunConfig:
    """The config of a run: the ``preset``, then the TOML file at ``path``, then the EKF linearisation."""
    config = load(path, preset)
    if linearisation is not None:
        config = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, linearisation=linearisation))
    return config


def toml_value(v) -> str:
    """``v`` as TOML; None (an optional field off) as ``false``, TOML having no null, which `override`
    reads back as None."""
    if v is None:
        return "false"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(config: RunConfig) -> str:
    """TOML of the resolved config (a field that is None is written ``false``, `toml_value`)."""
    lines = []
    for section in dataclasses.fields(config):
        lines.append(f"[{section.name}]")
        for f in dataclasses.fields(getattr(config, section.name)):
            value = getattr(getattr(config, section.name), f.name)
            lines.append(f"{f.name} = {toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def as_dict(config: RunConfig) -> dict:
    return dataclasses.asdict(config)


def from_dict(values: dict) -> RunConfig:
    """The inverse of `as_dict` after a JSON round trip (lists back to tuples): a config that crossed a
    process boundary as plain data. Every section and field must be present."""
    sections = {}
    for f in dataclasses.fields(RunConfig):
        section = f.default_factory()
        sections[f.name] = type(section)(**{k: tuple(v) if isinstance(v, list) else v for k, v in values[f.name].items()})
    return RunConfig(**sections)
