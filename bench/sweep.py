"""A sweep: every combination of datasets, backends, seeds and config values, run as independent tasks.

A SPEC (TOML) names ``datasets`` (files or built-ins), ``backends`` (those of `runner.BACKENDS`, and
``consistency``: the EKF-vs-iSAM2 check of `vislam.bench.consistency.check`), ``seeds`` (redraws of a
generated built-in; a file has its one run) and a ``[grid]`` of config keys (``"section.key" = [values]``);
optionally a base ``config`` TOML and ``preset``, ``max_frames`` / ``feature_stride`` and
``repair_repeats`` (`vislam.core.datasets.repeats`, for every data file). Relative
paths are relative to the SPEC's folder. The sweep is the product.

A task is plain data (the dataset spec, the resolved config as a dict, the seed) with a key that hashes
all of it; it returns plain metrics (`run_task`). Each finished task is appended to
``DIR/results.jsonl`` at once, by this process only (workers never write), so a worker killed
mid-sweep leaves the file whole and Dask reruns its task elsewhere. A sweep run again skips the keys
already there with status ``ok`` (resume); a changed SPEC or config gives new keys.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import itertools
import json
import os
import socket
import time
import tomllib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vislam.bench import config as config_mod, files, parallel
from vislam.core import datasets
from vislam.core.errors import ConfigError, VislamError

RESULTS = "results.jsonl"
SPEC_KEYS = ("datasets", "backends", "seeds", "grid", "config", "preset", "max_frames", "feature_stride",
             "repair_repeats")
CHECK = "consistency"  # the EKF-vs-iSAM2 check, a backend of its own in a sweep
# The config sections (or single keys) each backend reads: a grid key it does not read does not multiply its tasks.
READS = {"deadreckon": {"noise.process_noise", "noise.prior_sigma", "noise.velocity_bias"}, "ekf": {"noise", "ekf"},
         "isam2": {"noise", "isam2"}, "batch": {"noise", "isam2", "batch"}, CHECK: {"noise", "ekf", "isam2"}}


def reads(backend: str, key: str) -> bool:
    """Whether ``backend`` reads the config key ``section.name`` (the check sets some keys itself)."""
    from vislam.bench.consistency import MATCHED_KEYS

    if backend == CHECK and key in MATCHED_KEYS:
        return False
    return key in READS[backend] or key.partition(".")[0] in READS[backend]


def backends() -> tuple[str, ...]:
    from vislam.bench import runner

    return (*runner.BACKENDS, CHECK)


@dataclass(frozen=True)
class Spec:
    datasets: tuple[str, ...]  # as written in the SPEC
    paths: tuple[str, ...]  # what each loads: a built-in name or an absolute path
    backends: tuple[str, ...]
    seeds: tuple[int, ...]
    grid: dict[str, list] = field(default_factory=dict)  # "section.key" -> values
    config: config_mod.RunConfig = field(default_factory=config_mod.RunConfig)  # the base, before the grid
    max_frames: int | None = None
    feature_stride: int = 1
    repair_repeats: bool = False


def _list(values: dict, key: str, kind, default=None) -> list:
    value = values.get(key, default)
    if not isinstance(value, list) or not value:
        raise ConfigError(f"sweep spec: '{key}' must be a non-empty list")
    if kind is not None:  # (grid values are compared as the config reads them, in load_spec)
        if not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"sweep spec: every entry of '{key}' must be a {kind.__name__}")
        if len(set(value)) != len(value):
            raise ConfigError(f"sweep spec: '{key}' lists a value twice")
    return value


def flat(grid: dict, prefix: str = "") -> dict:
    """``{"ekf": {"linearisation": [...]}}`` (a ``[grid.ekf]`` table, or unquoted dotted keys) and
    ``{"ekf.linearisation": [...]}`` alike -> the latter."""
    out = {}
    for key, value in grid.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def nested(key: str, value) -> dict:
    """``"ekf.linearisation", "fej"`` -> ``{"ekf": {"linearisation": "fej"}}``."""
    section, _, name = key.partition(".")
    if not section or not name or "." in name:
        raise ConfigError(f"sweep spec: grid key '{key}' must be section.key (e.g. \"noise.pixel_sigma\")")
    return {section: {name: value}}


def combinations(grid: dict[str, list]) -> list[dict]:
    """Every point of the grid's product, in the SPEC's order."""
    keys = list(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]


def configure(base: config_mod.RunConfig, point: dict) -> config_mod.RunConfig:
    cfg = base
    for key, value in point.items():
        cfg = config_mod.override(cfg, nested(key, value))
    return cfg


def load_spec(path: Path) -> Spec:
    """The SPEC at ``path``, checked whole before anything runs: one `ConfigError` line otherwise."""
    path = Path(path)
    try:
        values = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"sweep spec not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(values) - set(SPEC_KEYS))
    if unknown:
        raise ConfigError(f"sweep spec: unknown key(s) {', '.join(unknown)} (keys: {', '.join(SPEC_KEYS)})")
    names = _list(values, "datasets", str)
    paths = []
    for name in names:
        if name in datasets.BUILTINS:
            paths.append(name)
            continue
        file = Path(name) if Path(name).is_absolute() else path.parent / name
        if not file.is_file():
            raise ConfigError(f"sweep spec: no such file or built-in dataset: {name} (looked for {file})")
        datasets.check_layout(file)  # a file of no known layout stops the sweep before it starts
        paths.append(str(file.resolve()))
    chosen = _list(values, "backends", str)
    bad = [b for b in chosen if b not in backends()]
    if bad:
        raise ConfigError(f"sweep spec: unknown backend(s) {', '.join(bad)} (backends: {', '.join(backends())})")
    seeds = _list(values, "seeds", int, default=[0])
    grid = values.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("sweep spec: [grid] must be a table of \"section.key\" = [values]")
    grid = flat(grid)
    grid = {key: _list(grid, key, None) for key in grid}
    base_path = values.get("config")
    if base_path is not None and not Path(base_path).is_absolute():
        base_path = path.parent / base_path
    base = config_mod.load(base_path, values.get("preset", "default"))
    for key, options in grid.items():  # as the config reads them: 1 and 1.0 are one value
        if len({configure(base, {key: v}) for v in options}) != len(options):
            raise ConfigError(f"sweep spec: '{key}' lists a value twice")
    for point in combinations(grid):  # every combination is a valid config, or nothing runs
        configure(base, point)
    stride, frames = values.get("feature_stride", 1), values.get("max_frames")
    for key, v in (("feature_stride", stride), ("max_frames", frames)):
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise ConfigError(f"sweep spec: '{key}' must be a whole number >= 1")
    repair = values.get("repair_repeats", False)
    if not isinstance(repair, bool):
        raise ConfigError("sweep spec: 'repair_repeats' must be true or false")
    return Spec(tuple(names), tuple(paths), tuple(chosen), tuple(seeds), grid, base, frames, stride, repair)


LABELS = ("dataset", "backend", "seed", "params")  # what a result line is reported under


def stamp(path: str) -> list | None:
    """A data file's size and modification time (a rewritten file gives new task keys); None for a built-in."""
    if path in datasets.BUILTINS:
        return None
    try:
        info = os.stat(path)
    except FileNotFoundError:  # gone since the SPEC was checked: its task fails
        return None
    return [info.st_size, info.st_mtime_ns]


def version() -> str:
    try:
        return metadata.version("vislam")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def task_key(task: dict) -> str:
    """A hash of what a task's result depends on: the data (path and `stamp`), backend, seed, config,
    selection and the vislam version (a code change within a version is not seen: use a new DIR)."""
    plain = {k: task[k] for k in ("path", "backend", "seed", "config", "max_frames", "feature_stride", "repair_repeats")}
    plain.update(stamp=stamp(task["path"]), version=version())
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]


def tasks(spec: Spec) -> list[dict]:
    """The sweep's tasks: datasets x backends x seeds (generated built-ins only) x grid points, each
    backend over the grid keys it reads (`READS`) only."""
    out = {}
    for name, path in zip(spec.datasets, spec.paths):
        seeds = spec.seeds if path in datasets.GENERATED else (None,)
        for backend, seed, point in itertools.product(spec.backends, seeds, combinations(spec.grid)):
            point = {k: v for k, v in point.items() if reads(backend, k)}
            cfg = json.loads(json.dumps(config_mod.as_dict(configure(spec.config, point))))
            task = {"dataset": name, "path": path, "backend": backend, "seed": seed, "params": point, "config": cfg,
                    "max_frames": spec.max_frames, "feature_stride": spec.feature_stride,
                    "repair_repeats": spec.repair_repeats}
            task["key"] = task_key(task)
            out.setdefault(task["key"], task)
    return list(out.values())


def _metrics(dataset, backend: str, cfg) -> dict:
    """Plain numbers of one run (or of the consistency check)."""
    from vislam.bench import consistency, harness, runner

    if backend == CHECK:
        t0 = time.perf_counter()
        report, _, _ = consistency.check(dataset, cfg)
        return {"passed": float(report.passed), "d2_median": report.d2_median, "d2_p95": report.d2_p95,
                "landmark_fraction": report.landmark_fraction, "covariance_ratio": report.covariance_ratio,
                "landmark_covariance_ratio": report.landmark_covariance_ratio, "traj_rmse_m": report.traj_rmse_m,
                "runtime_s": time.perf_counter() - t0}
    result = runner.run(dataset, backend, cfg, progress=False)
    m = harness.backend_metrics(dataset, result)
    keep = ("ate_m", "ate_se3_m", "ate_smoothed_m", "rpe_m", "nees_mean", "nis_per_dof", "runtime_s",
            "frame_failures", "landmarks")
    out = {k: m[k] for k in keep if m.get(k) is not None}
    out["frame_ms_median"] = m["frame_ms"]["median"]
    out["time_growth"] = m["scaling"]["time_growth"]
    out["rss_mb_max"] = float(np.max(result.frame_rss_mb))
    return out


def run_task(task: dict) -> dict:
    """One task, anywhere: load, run, measure. Any failure is recorded in the result, never raised."""
    line = {k: task[k] for k in ("key", *LABELS)}
    line["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    t0 = time.perf_counter()
    try:
        dataset = datasets.load(task["path"], feature_stride=task["feature_stride"], max_frames=task["max_frames"],
                                seed=task["seed"], repair_repeats=task["repair_repeats"])
        line["metrics"] = _metrics(dataset, task["backend"], config_mod.from_dict(task["config"]))
        line["status"] = "ok"
    except (VislamError, ArithmeticError, RuntimeError, ValueError, MemoryError) as exc:
        line.update(status="failed", error=f"{type(exc).__name__}: {exc}")
    line["seconds"] = time.perf_counter() - t0
    return line


def read_results(path: Path) -> list[dict]:
    """The lines of ``results.jsonl``; a torn last line (a sweep killed mid-write) is dropped from the file."""
    if not path.exists():
        return []
    lines, text = [], path.read_text()
    for raw in text.splitlines():
        try:
            lines.append(json.loads(raw))
        except json.JSONDecodeError:
            continue
    if text and (not text.endswith("\n") or len(lines) != len(text.splitlines())):
        # rewritten without the torn line (atomically), so that appends start on a line of their own
        with files.staged_file(path) as tmp:
            tmp.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return lines


def latest(lines: list[dict]) -> dict[str, dict]:
    """The last line per task key."""
    return {line["key"]: line for line in lines}


def sweep(spec: Spec, out: Path, jobs: int = 1, scheduler: str | None = None, progress: bool | None = None) -> dict:
    """Run the tasks of ``spec`` not yet finished in ``out``, then write ``summary.csv`` and the report.
    Returns counts: tasks, skipped (finished before), ran, failed (of the latest lines)."""
    from vislam.bench import sweep_report

    out = Path(out)
    results = out / RESULTS
    todo = tasks(spec)

    def unfinished() -> list[dict]:
        done = {k for k, line in latest(read_results(results)).items() if line.get("status") == "ok"}
        return [t for t in todo if t["key"] not in done]

    pending = unfinished()
    show = progress if progress is not None else os.isatty(2)
    with parallel.Pool(jobs if pending else 1, scheduler if pending else None) as pool:
        out.mkdir(parents=True, exist_ok=True)
        with _locked(out):
            pending = unfinished()  # again, under the lock
            _run(pool, pending, results, tqdm(total=len(todo), initial=len(todo) - len(pending), desc="sweep",
                                              unit="task", disable=not show))
            lines = latest(read_results(results))
            # in the SPEC's order, under the SPEC's labels (a line reused from an earlier SPEC keeps its metrics)
            finished = [{**lines[t["key"]], **{k: t[k] for k in LABELS}} for t in todo if t["key"] in lines]
            sweep_report.write(out, spec, finished)
    return {"tasks": len(todo), "skipped": len(todo) - len(pending), "ran": len(pending),
            "failed": sum(line["status"] != "ok" for line in finished)}


@contextlib.contextmanager
def _locked(out: Path):
    """One sweep at a time in ``out``: an advisory lock on ``out/.lock`` while it runs."""
    with open(out / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"another vislam sweep is writing {out}") from None
        yield


def _run(pool: parallel.Pool, pending: list[dict], results: Path, bar) -> None:
    """Each finished task's line appended to ``results`` at once (flushed and synced)."""
    with open(results, "a") as f, bar:
        for i, line in pool.as_completed(run_task, pending):
            if isinstance(line, BaseException):  # the task's workers kept dying: Dask gave up on it
                task = pending[i]
                line = {**{k: task[k] for k in ("key", *LABELS)},
                        "status": "failed", "error": f"{type(line).__name__}: {line}"}
            f.write(json.dumps(line) + "\n")
            f.flush()
            os.fsync(f.fileno())
            bar.update()


def varied(spec: Spec) -> list[str]:
    """The parameters results are grouped by: dataset, backend and every grid key."""
    return ["dataset", "backend", *spec.grid]

