"""Packaging: one import name (`vislam`), and the README's Python example runs exactly as written."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_outside_the_repository(code: str, tmp_path) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter from a directory with nothing importable in it."""
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)


def test_only_vislam_is_importable(tmp_path):
    code = ("import importlib.util as u, vislam\n"
            "print([n for n in ('core', 'filters', 'smoothers', 'bench') if u.find_spec(n)])\n"
            "print(sorted(n for n in vislam.__all__))")
    proc = run_outside_the_repository(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    generic, public = proc.stdout.splitlines()
    assert generic == "[]"
    for name in ("load", "EKF", "ISAM2Smoother", "NoiseModel", "frames", "metrics"):
        assert repr(name) in public


def test_readme_python_example_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1, "the README has one Python example"
    proc = run_outside_the_repository(blocks[0], tmp_path)
    assert proc.returncode == 0, proc.stderr
    printed = float(proc.stdout.split()[-1])
    # The same EKF run here gives the same figure, and the example shows vision helping: below the
    # 4-DoF ATE of dead reckoning on that drive.
    import vislam

    ds = vislam.load("synthetic")
    ekf = vislam.EKF(ds.camera, ds.initial_world_T_imu, vislam.NoiseModel(), vislam.EKFConfig(mode="slam"))
    dead = vislam.EKF(ds.camera, ds.initial_world_T_imu, vislam.NoiseModel(), vislam.EKFConfig(mode="deadreckon"))
    for frame in vislam.frames(ds):
        ekf.process(frame)
        dead.process(frame)
    ate = vislam.metrics.ate(ekf.result().world_T_imu, ds.gt_world_T_imu, "4dof")
    assert printed == pytest.approx(ate, rel=1e-6)
    assert ate < vislam.metrics.ate(dead.result().world_T_imu, ds.gt_world_T_imu, "4dof")
