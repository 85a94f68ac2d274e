"""A user's estimator, named on the command line as ``MODULE:CLASS`` or ``path/to/file.py:CLASS``.

The class follows `vislam.Estimator`: built as ``Class(camera, world_T_imu0, noise)``, fed
``process(frame)`` for every frame in order, then asked once for ``result()``, a `vislam.Estimate`. A
name that does not lead to such a class is a user error (`EstimatorError`, exit 2); an exception the
class raises while it runs is the estimator's failure (`EstimatorFailed`, exit 1), naming the frame.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import re
import sys
from pathlib import Path

import numpy as np

from vislam.core.errors import VislamError
from vislam.core.estimation import Estimate


class EstimatorError(VislamError):
    """The named estimator cannot be used: not found, not importable, or not a `vislam.Estimator`."""


class EstimatorFailed(Exception):
    """The estimator raised while it ran: at ``frame``, or -1 in its constructor, None in ``result()``;
    ``error`` as `describe` gives it (plain data, so that it crosses a process boundary)."""

    def __init__(self, label: str, frame: int | None, error: str):
        super().__init__(label, frame, error)
        self.label, self.frame, self.error = label, frame, error

    @property
    def where(self) -> str:
        return "while it was built" if self.frame == -1 else "in result()" if self.frame is None else f"at frame {self.frame}"

    def __str__(self) -> str:
        kind, _, text = self.error.partition(": ")
        return f"estimator {self.label} raised {kind} {self.where}: {text}"


def describe(error: BaseException) -> str:
    """``"ValueError: boom"``."""
    return f"{type(error).__name__}: {error}"


def _module(name: str):
    if name.endswith(".py") or "/" in name or "\\" in name:
        path = Path(name).expanduser().resolve()
        if not path.is_file():
            raise EstimatorError(f"--estimator {name}: no such file")
        # a module name of its own per file, so that two files named alike do not collide
        stem = re.sub(r"\W", "_", path.stem)
        key = f"vislam_user_{stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"
        if key in sys.modules:
            return sys.modules[key]
        spec = importlib.util.spec_from_file_location(key, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        try:
            spec.loader.exec_module(module)
        except BaseException as exc:
            del sys.modules[key]
            raise EstimatorError(f"--estimator {name}: importing it raised {type(exc).__name__}: {exc}") from None
        return module
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        raise EstimatorError(f"--estimator {name}: no module named {exc.name!r} (is it installed, or on PYTHONPATH?)") from None
    except BaseException as exc:
        raise EstimatorError(f"--estimator {name}: importing it raised {type(exc).__name__}: {exc}") from None


def load(spec: str) -> type:
    """The class ``spec`` names, checked against the protocol (its constructor takes ``(camera,
    world_T_imu0, noise)``, it has ``process`` and ``result``)."""
    module_name, sep, class_name = spec.rpartition(":")
    if not sep or not module_name or not class_name:
        raise EstimatorError(f"--estimator {spec}: expected MODULE:CLASS or path/to/file.py:CLASS")
    cls = getattr(_module(module_name), class_name, None)
    if cls is None:
        raise EstimatorError(f"--estimator {spec}: {module_name} has no {class_name!r}")
    return check(cls, spec)


def check(cls, name: str | None = None) -> type:
    """``cls`` if it follows `vislam.Estimator`, else `EstimatorError` saying what it lacks."""
    name = name or getattr(cls, "__qualname__", repr(cls))
    if not inspect.isclass(cls):
        raise EstimatorError(f"estimator {name}: not a class")
    missing = [m for m in ("process", "result") if not callable(getattr(cls, m, None))]
    if missing:
        raise EstimatorError(f"estimator {name}: not a vislam.Estimator, it has no {' or '.join(m + '()' for m in missing)} method")
    try:
        inspect.signature(cls).bind(None, None, None)
    except TypeError:
        raise EstimatorError(f"estimator {name}: not a vislam.Estimator, its constructor does not take "
                             f"(camera, world_T_imu0, noise)") from None
    except ValueError:  # no signature to read (a builtin): trust it
        pass
    return cls


def label(cls) -> str:
    """The name of the estimator's files and rows: its class name."""
    return cls.__name__


def build(cls, camera, world_T_imu0: np.ndarray, noise):
    """``cls(camera, world_T_imu0, noise)`` (a copy of the pose), or `EstimatorFailed` at frame -1."""
    try:
        return cls(camera, np.array(world_T_imu0, dtype=float), noise)
    except Exception as exc:
        raise EstimatorFailed(label(cls), -1, describe(exc)) from exc


def checked_result(estimator, num_frames: int, name: str) -> Estimate:
    """``estimator.result()``, checked: an `Estimate` with a pose per frame."""
    try:
        est = estimator.result()
    except Exception as exc:
        raise EstimatorFailed(name, None, describe(exc)) from exc
    if not isinstance(est, Estimate):
        raise EstimatorError(f"estimator {name}: result() returned {type(est).__name__}, not a vislam.Estimate")
    shape = np.shape(est.world_T_imu)
    if shape != (num_frames, 4, 4):
        raise EstimatorError(f"estimator {name}: result().world_T_imu has shape {shape}, expected ({num_frames}, 4, 4)")
    if est.pose_cov is not None and np.shape(est.pose_cov) != (num_frames, 6, 6):
        raise EstimatorError(f"estimator {name}: result().pose_cov has shape {np.shape(est.pose_cov)}, "
                             f"expected ({num_frames}, 6, 6)")
    return est
