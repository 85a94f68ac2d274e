"""Result files: TUM trajectories, landmark CSVs, JSON; staged so no half-written output is left.

TUM: one row per frame, ``t tx ty tz qx qy qz qw`` of ``world_T_imu`` (the input's timestamps).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from vislam.core import se3
from vislam.core.datasets import DatasetError


def write_tum(path: Path, timestamps: np.ndarray, world_T_imu: np.ndarray) -> None:
    q = se3.quat_wxyz_from_matrix(world_T_imu[:, :3, :3])
    rows = np.column_stack([timestamps, world_T_imu[:, :3, 3], q[:, 1:], q[:, :1]])
    np.savetxt(path, rows, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (T,) and ``world_T_imu`` (T, 4, 4) of a TUM file."""
    rows = np.atleast_2d(np.loadtxt(path, comments="#"))
    if rows.shape[1] != 8:
        raise DatasetError(f"{path}: a TUM file has 8 columns, found {rows.shape[1]}")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = se3.matrix_from_quat_wxyz(rows[:, [7, 4, 5, 6]])
    T[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], T


def write_landmarks(path: Path, ids: np.ndarray, points: np.ndarray, cov: np.ndarray | None) -> None:
    """``id,x,y,z`` and, where the backend has covariances, the upper triangle ``cxx,cxy,cxz,cyy,cyz,czz``
    (empty fields for landmarks without one, e.g. iSAM2 marginals that were not asked for)."""
    with_cov = cov is not None and bool(np.isfinite(cov).any())
    columns = ["id", "x", "y", "z"] + (["cxx", "cxy", "cxz", "cyy", "cyz", "czz"] if with_cov else [])
    iu = np.triu_indices(3)
    with open(path, "w") as fh:
        fh.write(",".join(columns) + "\n")
        for k, lid in enumerate(ids):
            row = [str(int(lid))] + [f"{v:.9g}" for v in points[k]]
            if with_cov:
                c = cov[k][iu]
                row += [f"{v:.9g}" for v in c] if np.all(np.isfinite(c)) else [""] * 6
            fh.write(",".join(row) + "\n")


def read_landmarks(path: Path) -> tuple[np.ndarray, np.ndarray]:
    table = np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1))
    return table[:, 0].astype(np.int64), table[:, 1:4]


def write_json(path: Path, data: dict) -> None:
    """Strict JSON: numpy values converted, NaN and inf written as null."""
    path.write_text(json.dumps(_plain(data), indent=2, allow_nan=False) + "\n")


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def staged_file(path: Path):
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it owner-only; a file written in place would not be
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class StagedDir:
    """Write into a hidden staging folder beside ``out``; move the files into ``out`` only on success."""

    def __init__(self, out: Path):
        self.out = Path(out)

    def __enter__(self) -> Path:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.stage = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=self.out.parent))
        return self.stage

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.out.mkdir(parents=True, exist_ok=True)
            for item in self.stage.iterdir():
                target = self.out / item.name
                if target.is_dir() and not target.is_symlink():
                    shutil.rmtree(target)
                os.replace(item, target)
        shutil.rmtree(self.stage, ignore_errors=True)
        return False
